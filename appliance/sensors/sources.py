"""Sensor sources chosen by URL, all with one interface: open(), read(timeout), close().

    hid://057e:0306                    first Wii Remote with these ids (hid:// = any Wii Remote)
    hidraw:///dev/hidraw3              the remote at this hidraw node
    serial:///dev/ttyUSB0?baud=115200&protocol=witmotion|line&units=g|ms2|raw&axes=xyz
    replay://take.jsonl?speed=1.0      a recorded take through the same driver/parsers
    none                               no sensor: reads nothing (the dance runs at neutral)

Query options common to all: `axes` (a signed permutation such as `xyz`, `x-zy`: output axis i
is the named input axis) so a sensor strapped on sideways still reads "up" on Y if you like.
Serial: `baud` (115200), `protocol` (witmotion), `units` (g; line protocol only), `counts_per_g`
(16384, for units=raw), `rate` (Hz; sends the WitMotion rate command on open).
HID: `leds` (1-4, which LED to light). Replay: `speed` (1.0; 0 = as fast as possible).
An unknown option is an error naming the valid ones, so a typo never passes silently.
"""

from __future__ import annotations

import math
import os
import re
import select
import threading
import time
from typing import Callable
from urllib.parse import parse_qsl, urlsplit

import numpy as np

from appliance.errors import SensorError
from appliance.sensors import hid_transport, wiimote
from appliance.sensors.line_protocol import UNITS, LineParser
from appliance.sensors.recording import Take, TakeWriter, make_header, read_take
from appliance.sensors.replay import ReplayRemote, ReplaySerialLink
from appliance.sensors.samples import ButtonEvent, Sample
from appliance.sensors.witmotion import WitMotionParser, rate_command

SERIAL_PROTOCOLS = ("witmotion", "line")

AxisMap = tuple[tuple[int, float], tuple[int, float], tuple[int, float]]
IDENTITY_AXES: AxisMap = ((0, 1.0), (1, 1.0), (2, 1.0))


def parse_axes(spec: str) -> AxisMap:
    """`"xyz"`, `"x-zy"`, `"-y,x,z"`: for each output axis, the input axis and its sign."""
    m = re.fullmatch(r"(-?[xyz])(-?[xyz])(-?[xyz])", spec.replace(",", "").strip().lower())
    if not m or len({g[-1] for g in m.groups()}) != 3:
        raise SensorError(f"axes={spec!r}: expected each of x, y, z once, optionally with '-' "
                          "(e.g. xyz, x-zy)")
    return tuple(("xyz".index(g[-1]), -1.0 if g[0] == "-" else 1.0) for g in m.groups())


def map_axes(events: list, axes: AxisMap) -> list:
    if axes == IDENTITY_AXES:
        return events
    out = []
    for e in events:
        if isinstance(e, Sample):
            v = (e.ax, e.ay, e.az)
            e = Sample(e.t, *(sign * v[i] for i, sign in axes))
        out.append(e)
    return out


class SensorSource:
    """Base of every source. `open()` may be called again after `close()` (reconnection)."""

    recorder: TakeWriter | None = None

    def open(self) -> None:
        raise NotImplementedError

    def read(self, timeout: float) -> list[Sample | ButtonEvent]:
        raise NotImplementedError

    def close(self) -> None:
        pass

    def shutdown(self) -> None:
        """Close for good (a replay also stops its playback)."""
        self.close()

    def describe(self) -> str:
        raise NotImplementedError

    def take_header(self) -> dict:
        """Header for recording this source's traffic (`recorder` set before `open()`)."""
        raise SensorError(f"{self.describe()} cannot be recorded")

    @property
    def finished(self) -> bool:
        """True once a replay has played out; live devices never finish."""
        return False

    def __enter__(self):
        self.open()
        return self

    def __exit__(self, *exc):
        self.shutdown()


class NullSource(SensorSource):
    def __init__(self):
        self._wake = threading.Event()

    def open(self) -> None:
        pass

    def read(self, timeout: float) -> list:
        self._wake.wait(timeout)
        return []

    def shutdown(self) -> None:
        self._wake.set()

    def describe(self) -> str:
        return "no sensor"


class _MonotonicClock:
    """Seconds since the source was first opened; runs on across reconnections."""

    def __init__(self):
        self.origin: float | None = None

    def __call__(self) -> float:
        if self.origin is None:
            self.origin = time.monotonic()
        return time.monotonic() - self.origin


class _RecordingDevice:
    """Wraps a hidapi device and writes every report both ways into a take (like spy://)."""

    def __init__(self, device, recorder: TakeWriter, clock: Callable[[], float]):
        self.device, self.recorder, self.clock = device, recorder, clock

    def write(self, data) -> int:
        n = self.device.write(data)
        self.recorder.write(self.clock(), "out", bytes(data))
        return n

    def read(self, max_length: int, timeout_ms: int = 0):
        data = self.device.read(max_length, timeout_ms)
        if data:
            self.recorder.write(self.clock(), "in", bytes(data))
        return data

    def close(self) -> None:
        self.device.close()


class HidSource(SensorSource):
    """A Wii Remote through hidapi (or a replayed one: same driver, injected device opener)."""

    def __init__(self, open_device: Callable[[], object], description: str, *,
                 clock: Callable[[], float] | None = None, axes: AxisMap = IDENTITY_AXES,
                 leds: int = 0x01, header: dict | None = None):
        self._open_device = open_device
        self._description = description
        self.clock = clock or _MonotonicClock()
        self.axes = axes
        self.leds = leds
        self._header = header or {}
        self.driver: wiimote.WiimoteDriver | None = None
        self._was_gone = False

    def open(self) -> None:
        self.close()
        device = self._open_device()
        if self.recorder is not None:
            device = _RecordingDevice(device, self.recorder, self.clock)
            if self._was_gone:
                self.recorder.event(self.clock(), "back")
        driver = wiimote.WiimoteDriver(device, self.clock, leds=self.leds,
                                       name=self._description)
        try:
            driver.start()
        except SensorError:
            driver.close()
            self._gone()
            raise
        self.driver = driver
        self._was_gone = False

    def _gone(self) -> None:
        if self.recorder is not None and not self._was_gone:
            self.recorder.event(self.clock(), "gone")
        self._was_gone = True

    def read(self, timeout: float) -> list[Sample | ButtonEvent]:
        if self.driver is None:
            raise SensorError(f"{self._description} is not open")
        try:
            return map_axes(self.driver.read(timeout), self.axes)
        except SensorError:
            self.close()
            self._gone()
            raise

    def close(self) -> None:
        if self.driver is not None:
            self.driver.close()
            self.driver = None

    def describe(self) -> str:
        return self._description

    def take_header(self) -> dict:
        fields = {k: v for k, v in self._header.items()
                  if k not in ("format", "version", "transport", "created")}
        return make_header("hid", **fields)


class SerialSource(SensorSource):
    """A serial IMU (WitMotion binary or text lines) through pyserial."""

    def __init__(self, port: str, *, baud: int = 115200, protocol: str = "witmotion",
                 units: str = "g", counts_per_g: float = 16384.0, axes: AxisMap = IDENTITY_AXES,
                 commands: tuple[bytes, ...] = (), clock: Callable[[], float] | None = None,
                 on_open: Callable[[], None] | None = None,
                 on_read: Callable[[int], None] | None = None, description: str | None = None):
        if protocol not in SERIAL_PROTOCOLS:
            raise SensorError(f"serial protocol must be one of {SERIAL_PROTOCOLS}, "
                              f"not {protocol!r}")
        self.port, self.baud, self.protocol = port, baud, protocol
        self.units, self.counts_per_g, self.axes = units, counts_per_g, axes
        self.commands = commands
        self.clock = clock or _MonotonicClock()
        self._on_open = on_open
        self._on_read = on_read
        self._description = description or f"{protocol} IMU on {port} at {baud} baud"
        self._make_parser()  # validates units now, not at first open
        self._serial = None
        self._was_gone = False

    def _make_parser(self):
        if self.protocol == "witmotion":
            self.parser = WitMotionParser()
        else:
            self.parser = LineParser(self.units, self.counts_per_g)

    def open(self) -> None:
        import serial  # lazily: the box starts without pyserial when no serial sensor is used

        self.close()
        try:
            self._serial = serial.Serial(self.port, self.baud, timeout=0)
        except (serial.SerialException, OSError, ValueError) as exc:
            self._gone()
            raise SensorError(
                f"cannot open serial port {self.port} at {self.baud} baud ({exc}): is the "
                "adapter plugged in (ls /dev/ttyUSB* /dev/ttyACM*) and may this user open it "
                "(group dialout)?") from exc
        # A fresh parser: half a packet from before an unplug must not join the first bytes after.
        self._make_parser()
        if self.recorder is not None and self._was_gone:
            self.recorder.event(self.clock(), "back")
        self._was_gone = False
        try:
            for command in self.commands:
                self._serial.write(command)
                if self.recorder is not None:
                    self.recorder.write(self.clock(), "out", command)
        except (serial.SerialException, OSError) as exc:
            self._fail(exc)
        if self._on_open is not None:
            self._on_open()

    def _gone(self) -> None:
        if self.recorder is not None and not self._was_gone:
            self.recorder.event(self.clock(), "gone")
        self._was_gone = True

    def _fail(self, exc: Exception):
        self.close()
        self._gone()
        raise SensorError(f"{self._description} stopped delivering ({exc}): the adapter was "
                          "unplugged or the sensor lost power; waiting for it") from exc

    def read(self, timeout: float) -> list[Sample | ButtonEvent]:
        import serial

        if self._serial is None:
            raise SensorError(f"{self._description} is not open")
        try:
            ready, _, _ = select.select([self._serial.fileno()], [], [], max(0.0, timeout))
            if not ready:
                return []
            data = self._serial.read(max(1, self._serial.in_waiting))
        except (serial.SerialException, OSError, ValueError) as exc:
            self._fail(exc)
        t = self.clock()  # before on_read: a lock-stepped replay moves on to the next chunk then
        if self._on_read is not None:
            self._on_read(len(data))
        if self.recorder is not None and data:
            self.recorder.write(t, "in", data)
        return map_axes(self.parser.feed(data, t), self.axes)

    def close(self) -> None:
        if self._serial is not None:
            try:
                self._serial.close()
            except OSError:
                pass
            self._serial = None

    def describe(self) -> str:
        return self._description

    def take_header(self) -> dict:
        return make_header("serial", device=self._description, port=self.port, baud=self.baud,
                           protocol=self.protocol, units=self.units,
                           counts_per_g=self.counts_per_g if self.units == "raw" else None)


class ReplayHidSource(HidSource):
    """A recorded Wii Remote session, through the real driver."""

    def __init__(self, take: Take, speed: float, axes: AxisMap = IDENTITY_AXES):
        self.remote = ReplayRemote(take, speed=speed)
        super().__init__(lambda: hid_transport.open_hid(self.remote.vendor_id,
                                                        self.remote.product_id,
                                                        device_factory=self.remote.device),
                         f"replayed Wii Remote ({take.path})", clock=lambda: self.remote.last_time,
                         axes=axes, header=dict(take.header, replayed_from=take.path))

    @property
    def finished(self) -> bool:
        return self.remote.finished

    def shutdown(self) -> None:
        self.remote.stop()
        self.close()


class ReplaySerialSource(SerialSource):
    """A recorded serial take, played into a real pseudo-terminal and read with pyserial."""

    def __init__(self, take: Take, speed: float, axes: AxisMap | None = None):
        h = take.header
        self.link = ReplaySerialLink(take, speed=speed)
        super().__init__(self.link.path, baud=int(h.get("baud", 115200)),
                         protocol=h.get("protocol", "witmotion"), units=h.get("units", "g"),
                         counts_per_g=float(h.get("counts_per_g", 16384.0)),
                         axes=axes or parse_axes(h.get("axes", "xyz")),
                         clock=lambda: self.link.last_time, on_open=self.link.notify_opened,
                         on_read=self.link.notify_read,
                         description=f"replayed {h.get('protocol', 'witmotion')} IMU "
                                     f"({take.path})")
        self._started = False

    def open(self) -> None:
        if not self._started:
            self.link.start()
            self._started = True
        super().open()

    @property
    def finished(self) -> bool:
        if not self.link.finished.is_set():
            return False
        try:
            return self._serial is None or self._serial.in_waiting == 0
        except OSError:
            return True

    def shutdown(self) -> None:
        self.close()
        self.link.close()


_OPTIONS = {
    "hid": {"axes", "leds"},
    "hidraw": {"axes", "leds"},
    "serial": {"axes", "baud", "protocol", "units", "counts_per_g", "rate"},
    "replay": {"axes", "speed"},
}


def _options(url: str, scheme: str, query: str) -> dict[str, str]:
    opts = dict(parse_qsl(query, keep_blank_values=True))
    unknown = sorted(set(opts) - _OPTIONS[scheme])
    if unknown:
        raise SensorError(f"sensor URL {url!r}: unknown option(s) {', '.join(unknown)}; "
                          f"valid for {scheme}: {', '.join(sorted(_OPTIONS[scheme]))}")
    return opts


def _number(url: str, opts: dict, key: str, default, kind=float, low=None, high=None):
    text = opts.get(key)
    if text is None:
        return default
    try:
        value = kind(text)
    except ValueError:
        raise SensorError(f"sensor URL {url!r}: {key}={text!r} is not a number") from None
    if (low is not None and value < low) or (high is not None and value > high) or (
            isinstance(value, float) and math.isnan(value)):
        raise SensorError(f"sensor URL {url!r}: {key}={text!r} is out of range [{low}, {high}]")
    return value


def _parse_ids(url: str, text: str) -> list[tuple[int, int]]:
    if not text:
        return [(wiimote.NINTENDO_VENDOR_ID, pid) for pid in wiimote.WIIMOTE_PRODUCT_IDS]
    m = re.fullmatch(r"([0-9a-fA-F]{4}):([0-9a-fA-F]{4})", text)
    if not m:
        raise SensorError(f"sensor URL {url!r}: expected hid://VVVV:PPPP in hex, "
                          "e.g. hid://057e:0306")
    return [(int(m.group(1), 16), int(m.group(2), 16))]


def _open_first(ids: list[tuple[int, int]]):
    problems = []
    for vid, pid in ids:
        try:
            return hid_transport.open_hid(vid, pid)
        except SensorError as exc:
            problems.append(exc)
    raise problems[-1] if len(problems) == 1 else SensorError(
        f"no Wii Remote ({', '.join(f'{v:04x}:{p:04x}' for v, p in ids)}) is connected.\n"
        + hid_transport.PAIRING_HELP)


def replay_path(url_or_path: str) -> tuple[str, dict[str, str]]:
    """The take path (and options) of `replay://PATH?...` or a plain path."""
    if not url_or_path.startswith("replay:"):
        return url_or_path, {}
    parts = urlsplit(url_or_path)
    path = parts.netloc + parts.path
    if not path:
        raise SensorError(f"sensor URL {url_or_path!r}: expected replay://path/to/take.jsonl")
    return path, _options(url_or_path, "replay", parts.query)


def check_url(url: str) -> None:
    """Raise SensorError when ``url`` is malformed (unknown kind, option or value), as
    :func:`open_source` would, but open no device and read no take: the config is checked when it
    is read, and a device or a take may appear later."""
    if url.strip().startswith("replay:"):
        _, opts = replay_path(url.strip())
        _number(url, opts, "speed", 1.0, low=0.0)
        if "axes" in opts:
            parse_axes(opts["axes"])
        return
    open_source(url)  # builds the source without opening it


def open_source(url: str) -> SensorSource:
    """The source for a sensor URL (see module docstring); not opened yet. Raises SensorError
    for a malformed URL or options, before touching any device."""
    url = url.strip()
    if url in ("", "none", "none://", "null"):
        return NullSource()
    parts = urlsplit(url)
    scheme = parts.scheme
    if scheme not in _OPTIONS:
        raise SensorError(f"sensor URL {url!r}: unknown kind {scheme!r}; expected hid://, "
                          "hidraw://, serial://, replay:// or none")
    if scheme == "replay":
        path, opts = replay_path(url)
        speed = _number(url, opts, "speed", 1.0, low=0.0)
        take = read_take(path)
        axes = parse_axes(opts["axes"]) if "axes" in opts else None
        if take.header["transport"] == "hid":
            return ReplayHidSource(take, speed, axes or IDENTITY_AXES)
        return ReplaySerialSource(take, speed, axes)
    opts = _options(url, scheme, parts.query)
    axes = parse_axes(opts.get("axes", "xyz"))
    if scheme in ("hid", "hidraw"):
        leds = 1 << (_number(url, opts, "leds", 1, int, 1, 4) - 1)
        if scheme == "hid":
            ids = _parse_ids(url, parts.netloc)
            header = {"device": "Nintendo Wii Remote", "vendor_id": f"{ids[0][0]:04x}",
                      "product_id": f"{ids[0][1]:04x}", "source": url}
            return HidSource(lambda: _open_first(ids), f"Wii Remote {parts.netloc or 'any'}",
                             axes=axes, leds=leds, header=header)
        path = parts.path
        if not path:
            raise SensorError(f"sensor URL {url!r}: expected hidraw:///dev/hidrawN")
        header = {"device": "Nintendo Wii Remote", "path": path, "source": url}
        return HidSource(lambda: hid_transport.open_hidraw_path(path), f"Wii Remote at {path}",
                         axes=axes, leds=leds, header=header)
    port = parts.path or parts.netloc
    if not port:
        raise SensorError(f"sensor URL {url!r}: expected serial:///dev/ttyUSB0?baud=...")
    protocol = opts.get("protocol", "witmotion")
    units = opts.get("units", "g")
    if units not in UNITS:
        raise SensorError(f"sensor URL {url!r}: units={units!r}; expected one of {UNITS}")
    commands = ()
    if "rate" in opts:
        commands = (rate_command(_number(url, opts, "rate", 10.0)),)
    return SerialSource(port, baud=_number(url, opts, "baud", 115200, int, 300, 4_000_000),
                        protocol=protocol, units=units,
                        counts_per_g=_number(url, opts, "counts_per_g", 16384.0, low=1e-9),
                        axes=axes, commands=commands)


def take_samples(url_or_path: str | os.PathLike) -> np.ndarray:
    """Decode a whole recorded take as fast as possible, through the same driver/parsers.

    Parameters
    ----------
    url_or_path : str
        `replay://take.jsonl[?axes=...]` or a path to a take.

    Returns
    -------
    np.ndarray [shape=(N, 4), dtype=float64]
        Columns t (seconds from the take's start, as recorded), ax, ay, az (g).
    """
    path, opts = replay_path(os.fspath(url_or_path))
    take = read_take(path)
    axes = parse_axes(opts.get("axes", take.header.get("axes", "xyz")))
    if take.header["transport"] == "serial":
        rows = _serial_take_samples(take, axes)
    else:
        rows = _hid_take_samples(take, axes)
    return np.asarray(rows, dtype=np.float64).reshape(-1, 4)


def _serial_take_samples(take: Take, axes: AxisMap) -> list:
    h = take.header
    source = SerialSource("<take>", protocol=h.get("protocol", "witmotion"),
                          units=h.get("units", "g"),
                          counts_per_g=float(h.get("counts_per_g", 16384.0)), axes=axes)
    rows = []
    for r in take.records:
        if r.event:  # unplugged: a fresh parser, as the live source makes on reopening
            source._make_parser()
        elif r.dir == "in":
            rows.extend(s for s in map_axes(source.parser.feed(r.data, r.t), axes)
                        if isinstance(s, Sample))
    return rows


def _hid_take_samples(take: Take, axes: AxisMap) -> list:
    source = ReplayHidSource(take, speed=0.0, axes=axes)
    rows, stalls, last_pos = [], 0, -1
    while not source.finished and stalls < 50:
        try:
            if source.driver is None:
                source.open()
            events = source.read(0.05)
        except SensorError:
            if source.remote.present is False and not any(
                    r.event == "back" for r in take.records[source.remote.pos:]):
                break
            continue
        rows.extend(e for e in events if isinstance(e, Sample))
        stalls = stalls + 1 if source.remote.pos == last_pos else 0
        last_pos = source.remote.pos
    source.shutdown()
    return rows
