"""The camera turning gently after the dancer's facing, so a turned dancer is seen from the front.

Used by the renderer when a :class:`~appliance.display.scene.Scene` carries the dancer's facing
(``dancebox render`` fills it in from :func:`appliance.engine.facing.facing_yaw`), and by
``bench/bench_facing.py`` to measure what the video shows.
"""

from __future__ import annotations

import math

CAMERA_TURN_S = 6.0                    # time constant of the camera turning after the dancer
CAMERA_MAX_SPEED = math.radians(15.0)  # radians per second, fastest the camera swings


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


class CameraFollow:
    """The display camera's azimuth turning gently after the dancer's facing.

    A first-order lag of ``CAMERA_TURN_S`` seconds, never faster than ``CAMERA_MAX_SPEED``: the
    dancer's lasting heading is followed, its sways and spins are not.
    """

    def __init__(self, azimuth: float = 0.0):
        self.azimuth = float(azimuth)

    def update(self, facing: float | None, dt: float) -> float:
        """Move towards ``facing`` (radians) over ``dt`` seconds; returns the azimuth."""
        if facing is None or not math.isfinite(facing) or dt <= 0.0:
            return self.azimuth
        error = float(_wrap(facing - self.azimuth))
        step = error * (1.0 - math.exp(-dt / CAMERA_TURN_S))
        bound = CAMERA_MAX_SPEED * dt
        self.azimuth = float(_wrap(self.azimuth + max(-bound, min(bound, step))))
        return self.azimuth
