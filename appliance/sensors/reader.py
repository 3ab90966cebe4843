"""A thread that owns one sensor source, keeps it connected, and posts what it reads to a queue.

Into `out_queue` go `Sample`s, `ButtonEvent`s and `SensorState`s (each change of `state`). When
the device goes away (out of range, flat battery, unplugged adapter) the reader posts "waiting"
and tries to open it again with a growing delay (backoff), forever, until stopped: the dance goes
on meanwhile at a neutral intensity, which is the engine's business.
"""

from __future__ import annotations

import logging
import queue
import threading
import time

from appliance.errors import SensorError
from appliance.sensors.samples import SensorState
from appliance.sensors.sources import SensorSource, open_source

log = logging.getLogger(__name__)


class SensorReader(threading.Thread):
    """Reads `url` in a daemon thread.

    Parameters
    ----------
    url : str or SensorSource
        Sensor URL (see `appliance.sensors.sources`) or an already built source.
    out_queue : queue.Queue
        Receives Sample, ButtonEvent and SensorState items.
    backoff : (float, float)
        First and longest delay in seconds between reconnection attempts; the longest is short
        so that a remote switched back on dances again within 2 s (an open attempt is cheap).
    read_timeout : float
        Longest wait inside one read, so `stop()` is honoured promptly.
    """

    STATES = ("idle", "connecting", "connected", "waiting", "finished", "stopped", "failed")

    def __init__(self, url, out_queue: queue.Queue, *, backoff: tuple[float, float] = (0.25, 1.5),
                 read_timeout: float = 0.1):
        super().__init__(name="sensor-reader", daemon=True)
        self.source: SensorSource = open_source(url) if isinstance(url, str) else url
        self.out_queue = out_queue
        self.backoff = backoff
        self.read_timeout = read_timeout
        self.state = "idle"
        self.detail = ""
        self.reconnects = 0
        self._logged: tuple[str, str] | None = None
        self._stop_event = threading.Event()

    def _set_state(self, state: str, detail: str = "") -> None:
        if state != self.state or detail != self.detail:
            # A retry (waiting -> connecting -> waiting for the same reason) is not news: logged
            # every 1.5 s while no remote is there, it filled the journal of a box left overnight.
            retry = state == "connecting" and self.state == "waiting"
            self.state, self.detail = state, detail
            if not retry and (state, detail) != self._logged:
                self._logged = (state, detail)
                log.info("sensor %s: %s%s", self.source.describe(), state,
                         f" ({detail})" if detail else "")
            self.out_queue.put(SensorState(time.monotonic(), state, detail))

    def stop(self, timeout: float = 2.0) -> None:
        """Stop reading, close the source for good, wait for the thread."""
        self._stop_event.set()
        if self.is_alive() and threading.current_thread() is not self:
            self.join(timeout)  # reads wait at most read_timeout, so this is prompt
        elif not self.is_alive():
            self.source.shutdown()

    def run(self) -> None:
        delay = self.backoff[0]
        try:
            while not self._stop_event.is_set():
                self._set_state("connecting", self.source.describe())
                try:
                    self.source.open()
                    delay = self.backoff[0]
                    self._set_state("connected", self.source.describe())
                    if not self._pump():
                        break
                    self.reconnects += 1
                    continue
                except SensorError as exc:
                    self._set_state("waiting", str(exc).splitlines()[0])
                except Exception as exc:  # a driver bug on odd bytes: say so, close, try again
                    self._report_bug(exc)
                    self._reset_source()
                if self._stop_event.wait(delay):
                    break
                delay = min(delay * 2, self.backoff[1])
        finally:
            self.source.shutdown()
        if self.state != "finished":
            self._set_state("stopped")

    def _report_bug(self, exc: Exception) -> None:
        detail = f"{type(exc).__name__}: {exc}"[:200]
        if detail != self.detail:  # once per distinct fault, not once per retry
            log.exception("sensor %s failed; retrying", self.source.describe())
        self._set_state("waiting", detail)

    def _reset_source(self) -> None:
        try:
            self.source.close()
        except Exception:  # closing a half-open source may fail too; the next open starts afresh
            log.debug("closing %s after a fault failed", self.source.describe(), exc_info=True)

    def _pump(self) -> bool:
        """Read until the device goes away (True: reconnect) or we stop/finish (False)."""
        while not self._stop_event.is_set():
            try:
                events = self.source.read(self.read_timeout)
            except SensorError as exc:
                self._set_state("waiting", str(exc).splitlines()[0])
                return True
            for event in events:
                self.out_queue.put(event)
            if not events and self.source.finished:
                self._set_state("finished", "the take has played out")
                return False
        return False
