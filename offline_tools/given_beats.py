"""Beats the user gives instead of the tracker's: a beat file (``--beats``) or a tempo (``--bpm``).

Installations often dance to one soundtrack that someone knows well; their beats beat any tracker.
A beat file holds one beat per line, ``time_s [beat_in_bar]`` separated by spaces or a tab (the
shared ``.beats`` annotation format; beat_in_bar 1 = downbeat); blank lines and ``#`` comments are
skipped. The analysis then uses those times exactly, and the database records where they came from.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np

from appliance.errors import AnalysisError

MIN_BPM, MAX_BPM = 20.0, 400.0


@dataclass(frozen=True)
class GivenBeats:
    """Beat times the user gave, and where they came from.

    Attributes
    ----------
    times : np.ndarray [shape=(B,)]
        Beat times in seconds, increasing; or empty for a `bpm` grid still to be laid.
    beat_in_bar : np.ndarray [shape=(B,), dtype=int] or None
        1..meter per beat when the file gave it.
    lines : np.ndarray [shape=(B,), dtype=int]
        The file line of each beat (for error messages), 0 for a grid.
    source : str
        What the database records: ``"file NAME"`` or ``"--bpm N --first-beat T"``.
    bpm : float
        The imposed tempo for a grid (0 for a file).
    first_beat : float or None
        The grid's first beat in seconds; None = fit its phase to the music.
    """

    times: np.ndarray
    beat_in_bar: np.ndarray | None
    lines: np.ndarray
    source: str
    bpm: float = 0.0
    first_beat: float | None = None


def read_beat_file(path: str | os.PathLike) -> GivenBeats:
    """Parse a beat file (see the module docstring).

    Raises
    ------
    AnalysisError
        Unreadable file, or a line that is not ``time [beat_in_bar]`` with a finite time >= 0 later
        than the line before and a whole beat_in_bar >= 1; the message names the file and line.
    """
    path = os.fspath(path)
    try:
        with open(path, encoding="utf-8-sig") as handle:
            text = handle.read()
    except (OSError, UnicodeDecodeError) as error:
        raise AnalysisError(f"{path}: cannot read the beat file: {getattr(error, 'strerror', None) or error}") from None
    times, numbers, lines = [], [], []
    for number, raw in enumerate(text.splitlines(), start=1):
        fields = raw.split("#", 1)[0].split()
        if not fields:
            continue
        where = f"{path} line {number}"
        if len(fields) > 2:
            raise AnalysisError(f"{where}: expected 'time [beat_in_bar]', found {len(fields)} fields: {raw.strip()!r}")
        time = _number(fields[0], where, "beat time")
        if not math.isfinite(time) or time < 0:
            raise AnalysisError(f"{where}: the beat time must be a finite number of seconds >= 0, got {fields[0]!r}")
        if times and time <= times[-1]:
            raise AnalysisError(f"{where}: beat at {time:g} s is not after the one before ({times[-1]:g} s, "
                                f"line {lines[-1]}); beats must be in increasing time order")
        if numbers and (len(fields) == 2) != (numbers[-1] is not None):
            raise AnalysisError(f"{where}: every line must have a beat_in_bar number or none does "
                                f"(line {lines[-1]} {'has one' if numbers[-1] is not None else 'has none'})")
        beat = None
        if len(fields) == 2:
            value = _number(fields[1], where, "beat_in_bar")
            if value != int(value) or value < 1:
                raise AnalysisError(f"{where}: beat_in_bar must be a whole number >= 1 (1 = downbeat), got {fields[1]!r}")
            beat = int(value)
        times.append(time)
        numbers.append(beat)
        lines.append(number)
    if len(times) < 2:
        raise AnalysisError(f"{path}: the beat file holds {len(times)} beat(s); at least 2 are needed")
    beat_in_bar = None if numbers[0] is None else np.array(numbers, dtype=int)
    return GivenBeats(times=np.array(times, dtype=np.float64), beat_in_bar=beat_in_bar,
                      lines=np.array(lines, dtype=int), source=f"file {os.path.basename(path)}")


def tempo_grid(bpm: float, first_beat: float | None = None) -> GivenBeats:
    """A constant tempo (``--bpm``), its first beat at `first_beat` s or, if None, fitted to the music.

    Raises
    ------
    AnalysisError
        A tempo outside 20-400 BPM or a negative first beat.
    """
    if not (math.isfinite(bpm) and MIN_BPM <= bpm <= MAX_BPM):
        raise AnalysisError(f"--bpm must be between {MIN_BPM:g} and {MAX_BPM:g}, got {bpm:g}")
    if first_beat is not None and not (math.isfinite(first_beat) and first_beat >= 0):
        raise AnalysisError(f"--first-beat must be a time in seconds >= 0, got {first_beat:g}")
    source = f"--bpm {bpm:g}" + (f" --first-beat {first_beat:g}" if first_beat is not None else "")
    return GivenBeats(times=np.zeros(0), beat_in_bar=None, lines=np.zeros(0, dtype=int), source=source,
                      bpm=float(bpm), first_beat=first_beat)


def lay_grid(given: GivenBeats, duration: float, envelope: np.ndarray, frame_rate: float) -> GivenBeats:
    """The beats of a `tempo_grid` over a song of `duration` s.

    Without a first beat, the phase (within one beat period, at frame resolution) is the one whose
    beats collect the most onset strength of `envelope` (shape (T,), `frame_rate` frames/s).
    """
    period = 60.0 / given.bpm
    first = given.first_beat
    source = given.source
    if first is None:
        phases = np.arange(0.0, period, 1.0 / frame_rate)
        strength = [envelope[np.minimum(np.round(np.arange(p, duration, period) * frame_rate).astype(int),
                                        len(envelope) - 1)].sum() for p in phases]
        first = float(phases[int(np.argmax(strength))])
        source += f" (first beat {first:.3f} s, fitted to the onsets)"
    if first >= duration:
        raise AnalysisError(f"--first-beat {first:g} s is past the song's end ({duration:.2f} s)")
    times = first + period * np.arange(int(np.floor((duration - first) / period)) + 1)
    times = times[times < duration]
    return GivenBeats(times=times, beat_in_bar=None, lines=np.zeros(len(times), dtype=int), source=source,
                      bpm=given.bpm, first_beat=first)


def check_within(given: GivenBeats, duration: float, path: str) -> None:
    """Refuse beats past the song's end, naming the first such line."""
    late = np.flatnonzero(given.times >= duration)
    if len(late):
        line = f" line {given.lines[late[0]]}" if given.lines[late[0]] else ""
        raise AnalysisError(f"{given.source.removeprefix('file ')}{line}: beat at {given.times[late[0]]:g} s is past "
                            f"the end of {path} ({duration:.2f} s)")


def _number(text: str, where: str, what: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise AnalysisError(f"{where}: the {what} must be a number, got {text!r}") from None
