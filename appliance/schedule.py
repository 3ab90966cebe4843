"""Opening hours and the attract loop: ``[schedule]``.

A gallery switches the show on and off by the clock. ``on`` and ``off`` are either one time for
every day (``on = "10:00"``) or a table per weekday (``on = { mon = "10:00", fri = "18:00" }``; a
day left out is closed). An ``off`` time not after its day's ``on`` time crosses midnight: it belongs
to the slot that *began* that day (``fri`` 20:00 to 02:00 ends on Saturday at 02:00). The state is
read from the clock on every check, never from edges, so a box that boots (or is restarted) in the
middle of a slot starts playing at once, and one that boots after hours stays dark.

Idle: when nobody has moved the remote (or pressed a button) for ``attract_after_s`` seconds, the
dance goes on as an *attract loop* at ``attract_intensity`` (the user intensity is overridden, a song
waiting for its start button is started), until the next movement.

Both empty (the default): always open.
"""

from __future__ import annotations

import datetime as dt
import logging
import re
from dataclasses import dataclass
from typing import Any

log = logging.getLogger(__name__)

DAYS = ("mon", "tue", "wed", "thu", "fri", "sat", "sun")
_TIME = re.compile(r"^(\d{1,2}):(\d{2})$")


def parse_weekly(raw: Any) -> dict[str, str]:
    """``on``/``off`` as written -> ``{"mon": "HH:MM", ...}`` (empty dict: no schedule).

    Accepts "" (none), "HH:MM" or a TOML time (every day), or a table of weekday -> time.

    Raises
    ------
    ValueError
        Saying which day and what was expected.
    """
    if raw == "" or raw == {}:
        return {}
    if isinstance(raw, (str, dt.time)):
        minutes = _minutes(raw, "")
        return {day: _format(minutes) for day in DAYS}
    if not isinstance(raw, dict):
        raise ValueError(f'expected "HH:MM" or a table of weekdays ({", ".join(DAYS)}), got {raw!r}')
    out = {}
    for day, value in raw.items():
        key = str(day).lower()[:3]
        if key not in DAYS or str(day).lower() not in (key, _long(key)):
            raise ValueError(f"unknown weekday {day!r}: expected one of {', '.join(DAYS)}")
        out[key] = _format(_minutes(value, f"{day}: "))
    return {day: out[day] for day in DAYS if day in out}


def _long(day: str) -> str:
    return {"mon": "monday", "tue": "tuesday", "wed": "wednesday", "thu": "thursday", "fri": "friday",
            "sat": "saturday", "sun": "sunday"}[day]


def _minutes(value: Any, where: str) -> int:
    if isinstance(value, dt.time):
        return value.hour * 60 + value.minute
    match = _TIME.match(value) if isinstance(value, str) else None
    if not match or int(match.group(1)) > 24 or int(match.group(2)) > 59 or \
            (int(match.group(1)) == 24 and int(match.group(2)) != 0):
        raise ValueError(f'{where}expected a time "HH:MM" (00:00 to 24:00), got {value!r}')
    return int(match.group(1)) * 60 + int(match.group(2))


def _format(minutes: int) -> str:
    return f"{minutes // 60:02d}:{minutes % 60:02d}"


def check(section: dict[str, Any]) -> list[str]:
    """Problems between ``on`` and ``off`` (a day with one and not the other)."""
    on, off = section.get("on", {}), section.get("off", {})
    problems = []
    for day in DAYS:
        if (day in on) != (day in off):
            have, lack = ("on", "off") if day in on else ("off", "on")
            problems.append(f"schedule: {day} has an '{have}' time but no '{lack}' time")
    return problems


@dataclass(frozen=True)
class Slot:
    """One opening, ``start`` to ``end`` (local time, end may be the next day)."""

    start: dt.datetime
    end: dt.datetime


class Schedule:
    """When the show is open, and whether it is idle.

    Parameters
    ----------
    section : dict
        The checked ``[schedule]`` section.
    """

    def __init__(self, section: dict[str, Any] | None = None):
        self.configure(section or {})

    def configure(self, section: dict[str, Any]) -> None:
        self.on = dict(section.get("on", {}))
        self.off = dict(section.get("off", {}))
        self.attract_after_s = float(section.get("attract_after_s", 0.0))
        self.attract_intensity = float(section.get("attract_intensity", 0.15))
        self.screen_off = bool(section.get("screen_off", True))
        self.screen_off_command = str(section.get("screen_off_command", ""))
        self.screen_on_command = str(section.get("screen_on_command", ""))

    @property
    def active(self) -> bool:
        """A timetable is set (otherwise always open)."""
        return bool(self.on)

    def slots(self, around: dt.datetime) -> list[Slot]:
        """The openings that began yesterday, today or tomorrow, in order."""
        out = []
        for days in (-1, 0, 1):
            date = (around + dt.timedelta(days=days)).date()
            day = DAYS[date.weekday()]
            if day not in self.on:
                continue
            start = _at(date, self.on[day])
            end = _at(date, self.off[day])
            if end <= start:  # crosses midnight: the slot that began this day ends the next
                end += dt.timedelta(days=1)
            out.append(Slot(start, end))
        return out

    def is_open(self, now: dt.datetime) -> bool:
        if not self.active:
            return True
        return any(s.start <= now < s.end for s in self.slots(now))

    def next_change(self, now: dt.datetime) -> dt.datetime | None:
        """When the open/closed state next changes (None: never, no timetable)."""
        if not self.active:
            return None
        slots = [s for days in range(0, 9, 3) for s in self.slots(now + dt.timedelta(days=days))]
        times = sorted({t for s in slots for t in (s.start, s.end) if t > now})
        state = self.is_open(now)
        for t in times:
            if self.is_open(t) != state:
                return t
        return None

    def idle(self, seconds_since_movement: float) -> bool:
        """Nobody moved the remote for long enough: the attract loop plays."""
        return self.attract_after_s > 0 and seconds_since_movement >= self.attract_after_s

    def status(self, now: dt.datetime, seconds_since_movement: float) -> dict[str, Any]:
        change = self.next_change(now)
        return {"active": self.active, "open": self.is_open(now),
                "next_change": change.isoformat(timespec="minutes") if change else None,
                "attract": self.is_open(now) and self.idle(seconds_since_movement),
                "idle_s": round(seconds_since_movement, 1)}

    def close(self) -> None:
        pass


def _at(date: dt.date, hhmm: str) -> dt.datetime:
    hours, minutes = map(int, hhmm.split(":"))
    return dt.datetime.combine(date, dt.time()) + dt.timedelta(hours=hours, minutes=minutes)
