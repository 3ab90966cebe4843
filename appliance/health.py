"""The box's health: undervoltage, throttling, CPU temperature, memory, uptime: ``[health]``.

Unattended boxes die of things nobody sees: a phone charger that sags under load (the Pi's
firmware then throttles and SD writes fail), a hot enclosure, memory creeping until a freeze at
night. This part samples them every ``check_every_s`` seconds in its own thread (``vcgencmd`` is a
subprocess: it must never hold up a frame), logs every change to the journal, and says what is
wrong in one short text for the screen's status line.

Where the readings come from, first found wins:

* throttling and undervoltage: ``vcgencmd get_throttled`` (Raspberry Pi OS), else the firmware's
  sysfs file ``/sys/devices/platform/soc/soc:firmware/get_throttled``, else the ``rpi_volt`` hwmon's
  ``in0_lcrit_alarm`` (undervoltage only); none of them (a PC): ``None``, unknown.
* temperature: the thermal zone of type ``cpu-thermal``/``x86_pkg_temp``/... (else the first zone),
  else a hwmon ``temp1_input`` (``cpu_thermal``, ``coretemp``, ``k10temp``); none: ``None``.

The memory ceiling (``memory_limit_mb``, 0 = none): past it, :meth:`Health.restart_due` is true and
the daemon restarts itself cleanly at the end of the song, so RAM that crept up over weeks is given
back before it freezes the box, and never in the middle of a dance.
"""

from __future__ import annotations

import glob
import logging
import os
import shutil
import subprocess
import threading
import time
from typing import Any, Callable

log = logging.getLogger(__name__)

# Bits of the firmware's throttled word (Raspberry Pi documentation, "vcgencmd get_throttled").
UNDERVOLTAGE, FREQ_CAPPED, THROTTLED, SOFT_TEMP_LIMIT = 0x1, 0x2, 0x4, 0x8
UNDERVOLTAGE_OCCURRED, THROTTLED_OCCURRED = 0x10000, 0x40000
HOT_C = 80.0                     # the Pi 4/5 firmware starts throttling at 80-85 degC
SYSFS_THROTTLED = "/sys/devices/platform/soc/soc:firmware/get_throttled"
_ZONE_TYPES = ("cpu-thermal", "cpu_thermal", "soc-thermal", "x86_pkg_temp", "acpitz")
_HWMON_TEMPS = ("cpu_thermal", "coretemp", "k10temp", "soc_thermal")


def parse_throttled(text: str) -> int:
    """``throttled=0x50005`` (vcgencmd) or ``50005`` (sysfs, hex) -> the bit word.

    Raises
    ------
    ValueError
        Not such a line.
    """
    value = text.strip().rpartition("=")[2].strip()
    return int(value, 16)


def throttled_fields(word: int | None) -> dict[str, bool | None]:
    """The bit word as status fields (``None`` each when unknown)."""
    if word is None:
        return {"undervoltage": None, "throttled": None, "freq_capped": None,
                "undervoltage_since_boot": None, "throttled_since_boot": None}
    return {"undervoltage": bool(word & UNDERVOLTAGE), "throttled": bool(word & (THROTTLED | SOFT_TEMP_LIMIT)),
            "freq_capped": bool(word & FREQ_CAPPED),
            "undervoltage_since_boot": bool(word & UNDERVOLTAGE_OCCURRED),
            "throttled_since_boot": bool(word & THROTTLED_OCCURRED)}


class Readers:
    """Where the readings come from; the roots are parameters so tests read a sysfs tree of files.

    Parameters
    ----------
    sys_root : str
        ``/sys`` or a folder shaped like it.
    vcgencmd : str or None
        Path of vcgencmd (default: looked up on PATH); "" = do not use it.
    """

    def __init__(self, sys_root: str = "/sys", vcgencmd: str | None = None):
        self.sys_root = sys_root
        self.vcgencmd = shutil.which("vcgencmd") if vcgencmd is None else (vcgencmd or None)

    def throttled(self) -> tuple[int | None, str | None]:
        """(bit word, source) or (None, None); undervoltage-only sources set just that bit."""
        if self.vcgencmd:
            try:
                out = subprocess.run([self.vcgencmd, "get_throttled"], capture_output=True, text=True, timeout=2.0)
                if out.returncode == 0:
                    return parse_throttled(out.stdout), "vcgencmd"
            except (OSError, subprocess.SubprocessError, ValueError):
                pass
        text = _read(os.path.join(self.sys_root, SYSFS_THROTTLED.removeprefix("/sys/")))
        if text is not None:
            try:
                return parse_throttled(text), "sysfs"
            except ValueError:
                pass
        for hwmon in sorted(glob.glob(os.path.join(self.sys_root, "class/hwmon/hwmon*"))):
            if (_read(os.path.join(hwmon, "name")) or "").strip() == "rpi_volt":
                alarm = _read(os.path.join(hwmon, "in0_lcrit_alarm"))
                if alarm is not None and alarm.strip() in ("0", "1"):
                    return (UNDERVOLTAGE if alarm.strip() == "1" else 0), "hwmon"
        return None, None

    def temperature_c(self) -> float | None:
        zones = sorted(glob.glob(os.path.join(self.sys_root, "class/thermal/thermal_zone*")))
        typed = {(_read(os.path.join(z, "type")) or "").strip(): z for z in zones}
        ordered = [typed[t] for t in _ZONE_TYPES if t in typed] + zones
        for zone in ordered:
            value = _millidegrees(_read(os.path.join(zone, "temp")))
            if value is not None:
                return value
        for hwmon in sorted(glob.glob(os.path.join(self.sys_root, "class/hwmon/hwmon*"))):
            if (_read(os.path.join(hwmon, "name")) or "").strip() in _HWMON_TEMPS:
                value = _millidegrees(_read(os.path.join(hwmon, "temp1_input")))
                if value is not None:
                    return value
        return None


def _read(path: str) -> str | None:
    try:
        with open(path) as handle:
            return handle.read()
    except (OSError, UnicodeDecodeError):
        return None


def _millidegrees(text: str | None) -> float | None:
    try:
        return round(int(text.strip()) / 1000.0, 1) if text is not None else None
    except ValueError:
        return None


def rss_mb() -> float:
    """This process's resident memory in MiB (0.0 when /proc is not there)."""
    try:
        with open("/proc/self/statm") as handle:
            pages = int(handle.read().split()[1])
        return round(pages * os.sysconf("SC_PAGE_SIZE") / 2**20, 1)
    except (OSError, ValueError, IndexError):
        return 0.0


class Health:
    """Samples the readings in a thread; the main loop only reads the latest.

    Parameters
    ----------
    section : dict
        The checked ``[health]`` section: ``check_every_s``, ``memory_limit_mb``.
    readers : Readers, optional
    started : float
        ``time.monotonic()`` of the daemon's start (uptime is counted from it).
    over_budget : callable () -> int, optional
        Frames over budget so far (the daemon's counter).
    """

    def __init__(self, section: dict[str, Any], *, readers: Readers | None = None,
                 started: float | None = None, over_budget: Callable[[], int] | None = None):
        self.readers = readers or Readers()
        self.started = time.monotonic() if started is None else started
        self.over_budget = over_budget or (lambda: 0)
        self._lock = threading.Lock()
        self._sampling = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._latest: dict[str, Any] = {}
        self._problems: tuple[str, ...] = ()
        self.peak_rss_mb = 0.0
        self.samples = 0               # readings taken so far (lets a reader see that one is new)
        self.configure(section)
        self.sample()
        self._thread = threading.Thread(target=self._loop, name="health", daemon=True)
        self._thread.start()

    def configure(self, section: dict[str, Any]) -> None:
        self.check_every_s = float(section.get("check_every_s", 5.0))
        self.memory_limit_mb = float(section.get("memory_limit_mb", 0.0))
        self._wake.set()

    def _loop(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(self.check_every_s)
            self._wake.clear()
            if self._stop.is_set():
                return
            try:
                self.sample()
            except Exception as exc:  # a reading gone strange must not end the checks
                log.warning("health check failed: %s", exc)

    def sample(self) -> dict[str, Any]:
        """Read everything now, log what changed; returns the health fields."""
        with self._sampling:  # one reading at a time: an older one never lands after a newer one
            return self._sample()

    def _sample(self) -> dict[str, Any]:
        word, source = self.readers.throttled()
        rss = rss_mb()
        self.peak_rss_mb = max(self.peak_rss_mb, rss)
        fields = {**throttled_fields(word), "temperature_c": self.readers.temperature_c(), "rss_mb": rss,
                  "rss_peak_mb": self.peak_rss_mb, "memory_limit_mb": self.memory_limit_mb or None,
                  "source": source}
        problems = tuple(self._problems_of(fields))
        with self._lock:
            self._latest = fields
            old, self._problems = self._problems, problems
            self.samples += 1
        for text in problems:
            if text not in old:
                log.warning("health: %s", text)
        for text in old:
            if text not in problems:
                log.info("health: no longer %s", text)
        return fields

    def _problems_of(self, f: dict[str, Any]) -> list[str]:
        out = []
        if f["undervoltage"]:
            out.append("UNDERVOLTAGE (use the official power supply)")
        if f["throttled"]:
            out.append("throttled")
        if f["temperature_c"] is not None and f["temperature_c"] >= HOT_C:
            out.append(f"hot {f['temperature_c']:.0f} C")
        if self.memory_limit_mb and f["rss_mb"] > self.memory_limit_mb:
            out.append(f"memory {f['rss_mb']:.0f} MB over the {self.memory_limit_mb:.0f} MB ceiling")
        return out

    def problems(self) -> tuple[str, ...]:
        """What is wrong now (empty when all is well): for the screen's status line."""
        with self._lock:
            return self._problems

    def restart_due(self) -> bool:
        """Resident memory is past the ceiling (read afresh: the answer decides a restart)."""
        return bool(self.memory_limit_mb) and rss_mb() > self.memory_limit_mb

    def status(self) -> dict[str, Any]:
        with self._lock:
            out = dict(self._latest)
        out["rss_mb"] = rss_mb()
        out["uptime_s"] = round(time.monotonic() - self.started, 1)
        out["over_budget"] = int(self.over_budget())
        out["problems"] = list(self.problems())
        return out

    def close(self) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread.is_alive():
            self._thread.join(2.0)
