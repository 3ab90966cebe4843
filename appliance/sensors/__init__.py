"""How a person's movement reaches the box: Wii Remote (HID), serial IMUs, recorded takes.

Public API::

    Sample(t, ax, ay, az)            seconds, g
    ButtonEvent(t, button, pressed)  button names: wiimote.BUTTON_NAMES
    SensorState(t, state, detail)    posted by SensorReader on each change of its state
    open_source(url) -> SensorSource with .open(), .read(timeout), .close(), .describe()
    SensorReader(url, out_queue)     thread: .start(), .stop(), .state
    take_samples(url_or_path) -> np.ndarray (N, 4): t, ax, ay, az of a whole recorded take
    read_take(path) / TakeWriter      the recorded-stream format (docs/recording-format.md)
"""

from appliance.errors import SensorError
from appliance.sensors.reader import SensorReader
from appliance.sensors.recording import Take, TakeWriter, make_header, read_take, write_take
from appliance.sensors.samples import ButtonEvent, Sample, SensorState
from appliance.sensors.sources import SensorSource, open_source, parse_axes, take_samples

__all__ = [
    "ButtonEvent", "Sample", "SensorError", "SensorReader", "SensorSource", "SensorState",
    "Take", "TakeWriter", "make_header", "open_source", "parse_axes", "read_take",
    "take_samples", "write_take",
]
