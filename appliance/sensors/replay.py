"""Replayed devices: a recorded take played back through the real drivers (hardware in the loop).

- `ReplayRemote` is a recorded Wii Remote. `remote.device()` gives an object with hidapi's
  device interface (`open`, `open_path`, `write`, `read(n, timeout_ms)`, `close`, ...). Reports
  the remote sent are delivered at their recorded times (scaled by `speed`); reports that answered
  a host write (a status after 0x15, a read reply after 0x17, the stream after 0x12) wait for the
  driver to write that request, so a driver that forgets a step sees what a real remote would
  do: nothing. A "gone" line in the take makes reads fail and opening fail until its "back".
- `ReplaySerialLink` plays a serial take into the master side of a real pseudo-terminal; pyserial
  opens the slave side through a fixed symlink (`link.path`), like /dev/ttyUSB0. A "gone" line
  closes the pty (the adapter was unplugged: reads fail, opening fails), "back" opens a new one.

Speed 1.0 is real time; 0 (or inf) is as fast as the reader reads, with the take's own clock.
"""

from __future__ import annotations

import logging
import math
import os
import pty
import shutil
import tempfile
import threading
import time
import tty

from appliance.errors import SensorError
from appliance.sensors.recording import Take

log = logging.getLogger(__name__)


class ReplayClock:
    """The take's time. Real time x speed, or (fast) a virtual time that jumps to what is due."""

    def __init__(self, speed: float = 1.0):
        if speed < 0 or math.isnan(speed):
            raise SensorError(f"replay speed must be >= 0 (0 = as fast as possible), not {speed}")
        self.fast = speed == 0 or math.isinf(speed)
        self.speed = speed
        self._origin: float | None = None
        self._virtual = 0.0

    def start(self) -> None:
        if self._origin is None:
            self._origin = time.monotonic()

    def now(self) -> float:
        if self.fast:
            return self._virtual
        if self._origin is None:
            return 0.0
        return (time.monotonic() - self._origin) * self.speed

    def delay(self, dt: float) -> None:
        """Shift what is still to come `dt` take-seconds later (the host answered late)."""
        if not self.fast and self._origin is not None and dt > 0:
            self._origin += dt / self.speed

    def wait_until(self, t: float, timeout: float, stop: threading.Event) -> bool:
        """Wait until take time `t` (at most `timeout` real seconds); True if it was reached."""
        if self.fast:
            self._virtual = max(self._virtual, t)
            return True
        self.start()
        wait = (t - self.now()) / self.speed
        if wait <= 0:
            return True
        if wait > timeout:
            stop.wait(timeout)
            return False
        stop.wait(wait)
        return not stop.is_set()

    def idle(self, timeout: float, stop: threading.Event) -> None:
        """Nothing is due: let `timeout` pass (virtually when fast)."""
        if self.fast:
            self._virtual += timeout
        elif timeout > 0:
            stop.wait(timeout)


def _gate_key(report: bytes) -> tuple:
    """What identifies a host write for matching against the take (rumble bit ignored)."""
    rid = report[0]
    if rid in (0x11, 0x15):
        return (rid,)
    if rid == 0x12:
        return (rid, report[2] if len(report) > 2 else None)
    rest = bytes([report[1] & 0xFE]) + bytes(report[2:]) if len(report) > 1 else b""
    return (rid, rest)


class ReplayRemote:
    """A recorded Wii Remote, shared by the successive connections the driver opens to it.

    Parameters
    ----------
    take : Take
        A take with transport "hid".
    speed : float
        1.0 real time, 0 as fast as possible.
    gate_patience : float
        Take-seconds a recorded host write waits for the driver to make it before it is skipped
        (a take recorded by another host program may hold writes this driver never makes). The
        mode write (0x12) is never skipped: without it a real remote sends no data.
    """

    def __init__(self, take: Take, speed: float = 1.0, gate_patience: float = 1.0):
        if take.header.get("transport") != "hid":
            raise SensorError(f"{take.path}: a Wii Remote replay needs a hid take, "
                              f"not {take.header.get('transport')!r}")
        self.take = take
        self.records = take.records
        self.clock = ReplayClock(speed)
        self.gate_patience = gate_patience
        self.pos = 0
        self.present = True
        self.last_time = 0.0
        self.matched: set[int] = set()
        self.skipped_writes = 0
        self.unmatched_writes = 0
        self.vendor_id = int(str(take.header.get("vendor_id", "057e")), 16)
        self.product_id = int(str(take.header.get("product_id", "0306")), 16)
        self._stop = threading.Event()

    @property
    def finished(self) -> bool:
        return self.pos >= len(self.records)

    def device(self) -> "ReplayHidDevice":
        """A new, unopened device object (what `hidraw.device()` is for a real remote)."""
        return ReplayHidDevice(self)

    def stop(self) -> None:
        """Wake anything waiting on the replay (used when the reader shuts down)."""
        self._stop.set()

    # called by ReplayHidDevice
    def connect(self) -> None:
        self.clock.start()
        if self.present:
            return
        back = next((i for i in range(self.pos, len(self.records))
                     if self.records[i].event == "back"), None)
        if back is None:
            raise OSError("open failed: the replayed remote never comes back")
        self.clock.wait_until(self.records[back].t, 0.0, self._stop)
        if self.clock.now() < self.records[back].t:
            raise OSError("open failed: the replayed remote is away (out of range)")
        self.pos, self.present = back + 1, True

    def write(self, report: bytes) -> None:
        self._check_gone()
        key = _gate_key(report)
        for i in range(self.pos, min(len(self.records), self.pos + 400)):
            r = self.records[i]
            if r.event:
                break
            if r.dir == "out" and i not in self.matched and _gate_key(r.data) == key:
                self.matched.add(i)
                self.clock.delay(self.clock.now() - r.t)
                return
        self.unmatched_writes += 1

    def _check_gone(self) -> None:
        if not self.present:
            raise OSError("write error: the replayed remote is away")
        if self.pos < len(self.records):
            r = self.records[self.pos]
            if r.event == "gone" and self.clock.now() >= r.t:
                self.pos += 1
                self.present = False
                raise OSError("read error: the replayed remote went away")

    def read(self, timeout: float) -> bytes | None:
        """The next report the remote sends within `timeout` real seconds, or None."""
        self._check_gone()
        deadline = time.monotonic() + timeout
        while True:
            remaining = max(0.0, deadline - time.monotonic())
            if self.pos >= len(self.records):
                self.clock.idle(remaining, self._stop)
                return None
            r = self.records[self.pos]
            if r.event == "gone":
                if not self.clock.wait_until(r.t, remaining, self._stop):
                    return None
                self._check_gone()
            elif r.event == "back":
                self.pos += 1
            elif r.dir == "out":
                if self.pos in self.matched:
                    self.pos += 1
                elif r.data[:1] != b"\x12" and self.clock.now() - r.t > self.gate_patience:
                    log.info("%s:%d: the driver never wrote %s; skipped",
                             self.take.path, r.line, r.data.hex())
                    self.skipped_writes += 1
                    self.pos += 1
                else:  # the remote waits for the host's request, as a real one does
                    self.clock.idle(remaining, self._stop)
                    return None
            else:
                if not self.clock.wait_until(r.t, remaining, self._stop):
                    return None
                self.pos += 1
                self.last_time = r.t
                return r.data


class ReplayHidDevice:
    """hidapi's `device` interface over a `ReplayRemote` (one connection to it)."""

    def __init__(self, remote: ReplayRemote):
        self.remote = remote
        self._open = False
        self._nonblocking = False

    def _require_open(self) -> None:
        if not self._open:
            raise ValueError("not open")

    def open(self, vendor_id: int = 0, product_id: int = 0, serial_number=None) -> None:
        if (vendor_id, product_id) != (self.remote.vendor_id, self.remote.product_id):
            raise OSError("open failed")
        self.remote.connect()
        self._open = True

    def open_path(self, path: bytes | str) -> None:
        self.remote.connect()
        self._open = True

    def write(self, data) -> int:
        self._require_open()
        data = bytes(data)
        self.remote.write(data)
        return len(data)

    def read(self, max_length: int, timeout_ms: int = 0) -> list[int]:
        self._require_open()
        timeout = 0.0 if self._nonblocking else (timeout_ms / 1000.0 if timeout_ms >= 0 else 3600)
        data = self.remote.read(timeout)
        return list(data[:max_length]) if data else []

    def set_nonblocking(self, value) -> int:
        self._nonblocking = bool(value)
        return 0

    def send_feature_report(self, data) -> int:
        self._require_open()
        raise OSError("the Wii Remote has no feature reports")

    def get_feature_report(self, report_num: int, max_length: int) -> list[int]:
        self._require_open()
        raise OSError("the Wii Remote has no feature reports")

    def get_manufacturer_string(self) -> str:
        return str(self.remote.take.header.get("manufacturer", "Nintendo"))

    def get_product_string(self) -> str:
        return str(self.remote.take.header.get("device", "RVL-CNT-01"))

    def get_serial_number_string(self) -> str:
        return str(self.remote.take.header.get("serial", ""))

    def close(self) -> None:
        self._open = False


class ReplaySerialLink:
    """Plays a serial take into a pseudo-terminal; open `path` with pyserial to read it.

    Call `notify_opened()` once the port is open (the replay source does): playback starts
    then, and when fast, waits for it again after every replug so no byte is written to a port
    nobody has open (pyserial flushes input on open, as a real adapter loses bytes sent while
    unplugged).
    """

    def __init__(self, take: Take, speed: float = 1.0):
        if take.header.get("transport") != "serial":
            raise SensorError(f"{take.path}: a serial replay needs a serial take, "
                              f"not {take.header.get('transport')!r}")
        self.take = take
        self.clock = ReplayClock(speed)
        self._dir = tempfile.mkdtemp(prefix="dancebox-replay-")
        self.path = os.path.join(self._dir, "tty")
        self._master: int | None = None
        self._slave: int | None = None
        self._opened = threading.Event()
        self._stop = threading.Event()
        self.finished = threading.Event()
        self.plugged = threading.Event()
        self._thread: threading.Thread | None = None
        self._progress = threading.Condition()
        self._written = self._taken = 0
        self.last_time = 0.0

    def start(self) -> "ReplaySerialLink":
        self._plug()
        self._thread = threading.Thread(target=self._run, name="serial-replay", daemon=True)
        self._thread.start()
        return self

    def notify_opened(self) -> None:
        self.clock.start()
        with self._progress:
            self._written = self._taken = 0
        self._opened.set()

    def notify_read(self, count: int) -> None:
        """The reader took `count` bytes (the pty cannot tell: its buffer fills asynchronously)."""
        with self._progress:
            self._taken += count
            self._progress.notify_all()

    def _plug(self) -> None:
        master, slave = pty.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        tmp = self.path + ".new"
        os.symlink(os.ttyname(slave), tmp)
        os.replace(tmp, self.path)
        self.plugged.set()

    def _unplug(self) -> None:
        self.plugged.clear()
        self._opened.clear()
        try:
            os.unlink(self.path)
        except FileNotFoundError:
            pass
        for fd in (self._master, self._slave):
            if fd is not None:
                os.close(fd)
        self._master = self._slave = None

    def _wait_opened(self) -> bool:
        while not self._opened.wait(0.05):
            if self._stop.is_set():
                return False
        return True

    def _drain(self, limit: float = 2.0) -> None:
        """Wait until the reader has taken every byte written (before an unplug, and after
        each chunk when fast)."""
        end = time.monotonic() + limit
        with self._progress:
            while (self._taken < self._written and self._opened.is_set()
                   and not self._stop.is_set()):
                left = end - time.monotonic()
                if left <= 0:
                    return
                self._progress.wait(min(left, 0.05))

    def _write_all(self, data: bytes) -> None:
        with self._progress:
            self._written += len(data)
        view = memoryview(data)
        while view and not self._stop.is_set():
            try:
                n = os.write(self._master, view)
                view = view[n:]
            except BlockingIOError:
                self._stop.wait(0.002)  # the pty is full: the reader is behind

    def _run(self) -> None:
        try:
            if not self._wait_opened():
                return
            for r in self.take.records:
                if self._stop.is_set() or r.dir == "out":
                    continue
                if not self.clock.wait_until(r.t, math.inf, self._stop):
                    return
                if r.event == "gone":
                    self._drain()
                    self._unplug()
                elif r.event == "back":
                    self._plug()
                    if self.clock.fast and not self._wait_opened():
                        return
                elif self._master is not None:
                    self.last_time = r.t
                    self._write_all(r.data)
                    if self.clock.fast:  # lock-step, so the reader's time stamps are the take's
                        self._drain()
            self._drain()
        except OSError as exc:  # the reader side vanished for good; nothing left to play to
            log.info("serial replay stopped: %s", exc)
        finally:
            self.finished.set()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self._master is not None:
            self._unplug()
        shutil.rmtree(self._dir, ignore_errors=True)
