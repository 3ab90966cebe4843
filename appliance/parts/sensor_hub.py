"""The sensor part: one reader thread per sensor URL, their queues, presence, and bad samples.

A sensor that goes away is not a halt: the dance goes on at a neutral intensity until it is
back (the reader retries within 1.5 s). A URL that cannot even be opened (a take with a bad
header, a malformed option) is shown in status and tried again every ``REOPEN_S``, so fixing
the file is enough. Samples that are not finite or lie beyond any supported device's range
(a line-protocol IMU printing ``1e308``) are dropped and counted, never given to the engine.
"""

from __future__ import annotations

import logging
import queue
import time
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from ..config import Config
from .base import Part, describe

log = logging.getLogger("dancebox.daemon")

RESYNC_S = 0.5     # a sensor clock further than this from the song clock is re-anchored
REOPEN_S = 1.0     # a sensor URL that could not be opened (a take being fixed) is tried again this often
MAX_G = 16.0       # the widest range of a supported device (WitMotion, MPU-6050 at +-16 g)
QUEUE_SIZE = 10000


@dataclass
class SensorLink:
    """One sensor reader, its queue, its state and the offset from its clock to song time."""

    url: str
    reader: Any
    queue: queue.Queue
    state: str = "idle"
    detail: str = ""
    offset: float | None = None
    samples: int = 0
    dropped: int = 0
    retry_at: float = 0.0


class SensorHub(Part):
    """The sensors: readers kept connected, samples put on song time, buttons handed on.

    Parameters
    ----------
    make_reader : callable (url, queue) -> reader, optional
        Builds a started reader; default :class:`~appliance.sensors.SensorReader`.
    """

    name = "sensors"
    sections = ("sensor",)

    def __init__(self, make_reader: Callable[[str, queue.Queue], Any] | None = None):
        super().__init__()
        self.links: list[SensorLink] = []
        self.present = False
        self._make_reader = make_reader or _start_reader

    def configure(self, config: Config) -> list[str]:
        self.close()
        problems = []
        for url in config["sensor.url"]:
            if url == "none":  # no sensor on purpose: neutral intensity, nothing to read
                continue
            link = SensorLink(url, None, queue.Queue(maxsize=QUEUE_SIZE))
            self.links.append(link)
            if not self._open(link):
                problems.append(f"sensor {url}: {link.detail}")
        self._update_fault()
        return problems

    def _open(self, link: SensorLink) -> bool:
        try:
            link.reader = self._make_reader(link.url, link.queue)
        except Exception as exc:  # a bad take header, a malformed URL: say so, try again later
            link.state, link.detail = "failed", describe(exc)
            link.retry_at = time.monotonic() + REOPEN_S
            log.error("sensor %s cannot be used (trying again every %.0f s): %s", link.url, REOPEN_S,
                      link.detail)
            return False
        link.state, link.detail = "connecting", ""
        return True

    def reanchor(self) -> None:
        """The song clock jumped (start from the top): anchor each sensor's clock afresh."""
        for link in self.links:
            link.offset = None

    # ------------------------------------------------------------------ every frame
    def tick(self, now: float, position: float) -> tuple[np.ndarray | None, list[str], bool | None]:
        """Drain every queue.

        Returns
        -------
        samples : np.ndarray [shape=(N, 4)] or None
            Good samples on song time, in time order.
        buttons : list of str
            Buttons pressed since the last tick.
        presence : bool or None
            The new presence when it changed, else None.
        """
        from ..sensors import ButtonEvent, Sample, SensorState

        batch, buttons = [], []
        for link in self.links:
            if link.reader is None:
                if now >= link.retry_at and self._open(link):
                    log.info("sensor %s can be used now", link.url)
                continue
            samples = []
            while True:
                try:
                    item = link.queue.get_nowait()
                except queue.Empty:
                    break
                if isinstance(item, Sample):
                    samples.append(item)
                elif isinstance(item, ButtonEvent):
                    if item.pressed:
                        buttons.append(item.button)
                elif isinstance(item, SensorState):
                    link.state, link.detail = item.state, item.detail
                    if item.state != "connected":
                        link.offset = None
            good = self._checked(link, samples)
            if len(good):
                batch.append(self._to_song_time(link, good, position))
        self._update_fault()
        present = any(link.state == "connected" for link in self.links)
        changed = None
        if present != self.present:
            self.present = changed = present
            log.info("sensor %s", "present" if present else "absent: dancing at a neutral intensity")
        if not batch:
            return None, buttons, changed
        samples = np.concatenate(batch)
        return samples[np.argsort(samples[:, 0], kind="stable")], buttons, changed

    @staticmethod
    def _checked(link: SensorLink, samples: list) -> np.ndarray:
        """``(N, 4)`` of the finite samples within the device range; the rest counted as dropped."""
        if not samples:
            return np.zeros((0, 4))
        array = np.asarray(samples, dtype=np.float64).reshape(-1, 4)
        with np.errstate(invalid="ignore"):
            keep = np.isfinite(array).all(axis=1) & (np.abs(array[:, 1:]) <= MAX_G).all(axis=1)
        bad = int(len(array) - keep.sum())
        if bad:
            if not link.dropped:
                log.warning("sensor %s: dropping samples that are not finite or beyond %g g "
                            "(a wrong unit or baud? counted in status)", link.url, MAX_G)
            link.dropped += bad
        return array[keep]

    @staticmethod
    def _to_song_time(link: SensorLink, array: np.ndarray, position: float) -> np.ndarray:
        """Samples on song time: the device's spacing kept, the newest one at "now".

        The anchor is set when the sensor (re)connects or its clock jumps (a song loop, a
        replayed take starting over); samples never land in the song's future.
        """
        newest = array[-1, 0]
        if link.offset is None or abs(newest + link.offset - position) > RESYNC_S:
            link.offset = position - newest
        array[:, 0] = np.minimum(array[:, 0] + link.offset, position)
        link.samples += len(array)
        return array

    def _update_fault(self) -> None:
        failed = [f"{link.url}: {link.detail}" for link in self.links if link.reader is None]
        if failed:
            self.fault = "sensor unusable: " + "; ".join(failed)
        else:
            self.fault = None

    # ------------------------------------------------------------------ status and life
    def summary(self) -> str:
        if not self.links:
            return "none"
        return ", ".join(link.state for link in self.links)

    def status(self) -> dict[str, Any]:
        return {
            "sensor": self.summary(),
            "sensors": [{"url": l.url, "state": l.state, "detail": l.detail, "samples": l.samples,
                         "dropped": l.dropped} for l in self.links],
            "sensor_present": self.present,
            "samples_dropped": sum(l.dropped for l in self.links),
            "sensor_error": self.fault,
        }

    def close(self) -> None:
        for link in self.links:
            if link.reader is not None:
                try:
                    link.reader.stop()
                except Exception as exc:  # stopping must reach every reader
                    log.warning("stopping sensor %s: %s", link.url, describe(exc))
        self.links = []


def _start_reader(url: str, out: queue.Queue):
    from ..sensors import SensorReader

    reader = SensorReader(url, out)
    reader.start()
    return reader
