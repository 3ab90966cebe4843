"""The records every sensor source produces: accelerometer samples, button events, link states."""

from __future__ import annotations

from typing import NamedTuple


class Sample(NamedTuple):
    """One accelerometer reading: time in seconds, specific force per axis in g (still = 1 g up)."""

    t: float
    ax: float
    ay: float
    az: float


class ButtonEvent(NamedTuple):
    """A button changed: name as in `BUTTON_NAMES` of the device module, pressed or released."""

    t: float
    button: str
    pressed: bool


class SensorState(NamedTuple):
    """The link to the sensor changed: `state` is one of `SensorReader.STATES`; detail says why."""

    t: float
    state: str
    detail: str
