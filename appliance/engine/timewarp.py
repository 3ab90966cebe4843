"""Time warp of a chosen motion segment so that its motion keyframes land on the music's beats.

A candidate plays its frames ``0 .. F-1`` over its music segment ``[m0, m1]`` at the database's
scale. The warp is a piecewise-linear map from music time to source frame through anchors: the two
ends of the segment (kept, so junctions stay where connectivity was measured) and, for each beat,
the nearest keyframe when it is close (``beat_snap_fraction`` of a beat period). Anchors are kept
in order in both times (monotonic) and only while every piece plays within ``max_warp`` of the
candidate's own rate, so the warp never visibly speeds up or stalls the motion.
"""

from __future__ import annotations

import bisect
import math

import numpy as np

from .settings import EngineSettings


def build_warp(m0: float, m1: float, frames: int, keyframes: np.ndarray, beats: np.ndarray,
               settings: EngineSettings, typical_period: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Anchors of the music-time -> source-frame map of one candidate.

    Parameters
    ----------
    m0, m1 : float
        Music segment start and end, seconds.
    frames : int
        Frames of the candidate (its frame 0 plays at m0, frame F-1 at m1 before warping).
    keyframes : np.ndarray [shape=(K,)]
        Keyframes of the candidate, as frame numbers inside it, sorted.
    beats : np.ndarray [shape=(B,)]
        Beat times of the whole song, sorted.
    typical_period : float, optional
        The song's median beat period (computed from ``beats`` when not given).

    Returns
    -------
    (np.ndarray [shape=(A,)], np.ndarray [shape=(A,)])
        Music times and source frames of the anchors, both strictly increasing (A >= 2).
    """
    m0, m1 = float(m0), float(m1)   # numpy scalars would make every step below ten times slower
    last = float(max(frames - 1, 1))
    span = max(m1 - m0, 1e-6)
    nominal = last / span                                    # frames per music second
    lo, hi = np.searchsorted(beats, [m0, m1], side="right")
    inside = np.asarray(beats[lo:hi], dtype=np.float64).tolist()
    if inside and inside[-1] >= m1:
        inside.pop()
    keys = np.asarray(keyframes, dtype=np.float64).tolist()
    if not keys or not inside or settings.max_warp == 0.0:
        return np.array([m0, m1]), np.array([0.0, last])
    if typical_period is None:
        typical_period = float(np.median(np.diff(beats))) if len(beats) > 1 else 0.5
    # Plain Python on short lists: this runs inside a decision, where numpy's per-call cost rules.
    snap = settings.beat_snap_fraction
    low, high = nominal * (1.0 - settings.max_warp), nominal * (1.0 + settings.max_warp)
    times, frames_out = [m0], [0.0]
    count, last_key = len(inside), len(keys) - 1
    for i, beat in enumerate(inside):
        before = beat - inside[i - 1] if i > 0 else typical_period
        after = inside[i + 1] - beat if i + 1 < count else typical_period
        # Where the beat falls in the candidate when the rest plays at the rate that ends on time:
        # "near" is judged on the warp as built so far, so earlier anchors' drift is not held
        # against the later ones.
        rate = (last - frames_out[-1]) / max(m1 - times[-1], 1e-9)
        expected = frames_out[-1] + (beat - times[-1]) * rate
        reach = snap * (before if before < after else after) * rate
        # The nearest keyframe first, then its other neighbour: the nearest may break the rate bound.
        j = bisect.bisect_left(keys, expected)
        if j > last_key or (j > 0 and expected - keys[j - 1] < keys[j] - expected):
            j -= 1
        for k in (j, j + 1 if keys[j] < expected else j - 1):
            if k < 0 or k > last_key or abs(keys[k] - expected) > reach:
                continue
            dt, df = beat - times[-1], keys[k] - frames_out[-1]
            if dt <= 0.0 or df <= 0.0 or not (low <= df / dt <= high):
                continue
            rest_dt, rest_df = m1 - beat, last - keys[k]
            if rest_df <= 0.0 or not (low <= rest_df / rest_dt <= high):
                continue   # the end could no longer be reached within the bound
            times.append(beat)
            frames_out.append(keys[k])
            break
    # The last piece must reach the end within the bound too: drop anchors until it does.
    while len(times) > 1 and not (low <= (last - frames_out[-1]) / (m1 - times[-1]) <= high):
        times.pop()
        frames_out.pop()
    times.append(m1)
    frames_out.append(last)
    return np.array(times), np.array(frames_out)


class Warp:
    """Music time -> candidate frame through the anchors of :func:`build_warp`, without rate jumps.

    A piecewise-linear map changes the playback rate abruptly at every anchor, and an anchor is a
    moment the body stops: the slower side then drags the stop (the minimum of joint speed, i.e.
    the kinematic beat the warp put on the music beat) off its beat by tens of milliseconds. A
    monotone cubic Hermite (Fritsch-Carlson: harmonic-mean slopes) keeps the rate continuous, so
    the stop stays on the beat. Evaluated on Python floats: one bisection and a cubic per frame.

    Parameters
    ----------
    times, frames : np.ndarray [shape=(A,)]
        Anchors, both strictly increasing (A >= 2).
    clock : BeatClock, optional
        Read the anchors on this clock instead of song time (see :class:`BeatClock`): the rate
        then eases into every beat.
    """

    __slots__ = ("times", "frames", "clock", "_t", "_f", "_m")

    def __init__(self, times: np.ndarray, frames: np.ndarray, clock: "BeatClock | None" = None):
        self.times = np.asarray(times, dtype=np.float64)
        self.frames = np.asarray(frames, dtype=np.float64)
        self.clock = clock
        t, f = self.times.tolist(), self.frames.tolist()
        secant = [(f[k + 1] - f[k]) / max(t[k + 1] - t[k], 1e-12) for k in range(len(t) - 1)]
        slopes = [secant[0]]
        for a, b in zip(secant[:-1], secant[1:]):
            slopes.append(2.0 * a * b / (a + b) if a * b > 0.0 else 0.0)
        slopes.append(secant[-1])
        self._t, self._f, self._m = t, f, slopes

    def shifted(self, offset: float) -> "Warp":
        return Warp(self.times + offset, self.frames, self.clock)

    def __call__(self, t: float) -> float:
        """The (fractional) candidate frame shown at music time ``t`` (held at the ends)."""
        if self.clock is not None:
            t = self.clock(t)
        times = self._t
        if t <= times[0]:
            return self._f[0]
        if t >= times[-1]:
            return self._f[-1]
        k = bisect.bisect_right(times, t) - 1
        h = times[k + 1] - times[k]
        s = (t - times[k]) / h
        s2, s3 = s * s, s * s * s
        return ((2 * s3 - 3 * s2 + 1) * self._f[k] + (s3 - 2 * s2 + s) * h * self._m[k]
                + (3 * s2 - 2 * s3) * self._f[k + 1] + (s3 - s2) * h * self._m[k + 1])


class BeatClock:
    """Song time -> the dance's clock, which slows into every beat and makes up for it between.

    A dancer hits a beat by slowing into it. Between two beats ``b0 < b1`` (``h = b1 - b0``,
    ``x = (t - b0) / h``)::

        tau(t) = b0 + h * ((1 - ease) * x + ease * x^2 * (3 - 2 x))

    so ``tau`` passes through every beat (``tau(b) = b``), is monotone, advances one beat per beat,
    and runs at ``1 - ease`` of song speed on the beats and ``1 + ease / 2`` mid-way. Whatever the
    engine plays on this clock (the warped motion, a blend's fade, the ramp of d, the slow facing
    turn) moves ``1 - ease`` as fast on a beat as around it: the joints' speed dips on the beat
    itself, where the music's beat alignment looks for the body's stop, even where the source
    motion had no stop of its own (the anchors of :func:`build_warp` put its own stops there when it
    has one). Before the first and after the last beat it is song time; it repeats every
    ``period`` (the song loops). ``ease`` may be changed in place (live settings).

    Parameters
    ----------
    beats : np.ndarray [shape=(B,)]
        Beat times of one pass of the song, sorted.
    ease : float
        In [0, 1): 0 is song time.
    period : float, optional
        Length of one pass of the song (the clock repeats); none: no repeat.
    """

    __slots__ = ("ease", "_beats", "_period", "_memo")

    def __init__(self, beats: np.ndarray, ease: float, period: float | None = None):
        self.ease = float(ease)
        # Only strictly increasing beats: a repeated annotation would be an empty interval.
        beats = np.asarray(beats, dtype=np.float64)
        keep = np.concatenate([[True], np.diff(beats) > 1e-6]) if len(beats) else np.zeros(0, dtype=bool)
        self._beats = beats[keep].tolist()
        self._period = float(period) if period else 0.0
        self._memo = (math.nan, 0.0, 0.0)   # (t, ease, tau): a frame asks for the same t several times

    def __call__(self, t: float) -> float:
        ease, beats = self.ease, self._beats
        if ease <= 0.0 or len(beats) < 2:
            return t
        memo = self._memo
        if memo[0] == t and memo[1] == ease:
            return memo[2]
        tau = self._tau(t, ease, beats)
        self._memo = (t, ease, tau)
        return tau

    def _tau(self, t: float, ease: float, beats: list[float]) -> float:
        base = 0.0
        if self._period > 0.0:
            base = math.floor(t / self._period) * self._period
        local = t - base
        if local <= beats[0] or local >= beats[-1]:
            return t
        k = bisect.bisect_right(beats, local) - 1
        b0 = beats[k]
        h = beats[k + 1] - b0
        x = (local - b0) / h
        return base + b0 + h * (x + ease * x * x * (3.0 - 2.0 * x) - ease * x)

    def rate(self, t: float) -> float:
        """``d tau / dt`` at ``t``: ``1 - ease`` on a beat, ``1 + ease / 2`` mid-way, 1 outside."""
        ease, beats = self.ease, self._beats
        if ease <= 0.0 or len(beats) < 2:
            return 1.0
        local = t - (math.floor(t / self._period) * self._period if self._period > 0.0 else 0.0)
        if local < beats[0] or local > beats[-1]:
            return 1.0
        k = min(bisect.bisect_right(beats, local) - 1, len(beats) - 2)
        x = (local - beats[k]) / (beats[k + 1] - beats[k])
        return 1.0 - ease + 6.0 * ease * x * (1.0 - x)


def anchored_beats(m0: float, m1: float, starts: np.ndarray, frames: np.ndarray, keyframes: np.ndarray,
                   beats: np.ndarray, settings: EngineSettings, typical_period: float | None = None) -> np.ndarray:
    """How many beats :func:`build_warp` anchors for each of many candidates of one segment ``(n,)``.

    The same greedy walk over the segment's beats, run for all the candidates at once (one numpy
    step per beat instead of a Python loop per candidate), so the engine can rate every candidate
    of a database by what its warp will really put on the beats when it starts.

    Parameters
    ----------
    m0, m1 : float
        The music segment.
    starts, frames : np.ndarray [shape=(n,)]
        The candidates' first pool frame and length.
    keyframes : np.ndarray [shape=(K,)]
        Motion beats of the whole pool (fractional pool frames), sorted.
    beats : np.ndarray [shape=(B,)]
        Beat times of the song, sorted.
    """
    m0, m1 = float(m0), float(m1)
    starts = np.asarray(starts, dtype=np.float64)
    last = np.maximum(np.asarray(frames, dtype=np.float64) - 1.0, 1.0)
    lo, hi = np.searchsorted(beats, [m0, m1], side="right")
    inside = np.asarray(beats[lo:hi], dtype=np.float64).tolist()
    if inside and inside[-1] >= m1:
        inside.pop()
    count = np.zeros(len(starts), dtype=np.int64)
    keys = np.asarray(keyframes, dtype=np.float64)
    if len(keys) == 0 or not inside or settings.max_warp == 0.0 or len(starts) == 0:
        return count
    if typical_period is None:
        typical_period = float(np.median(np.diff(beats))) if len(beats) > 1 else 0.5
    nominal = last / max(m1 - m0, 1e-6)
    low, high = nominal * (1.0 - settings.max_warp), nominal * (1.0 + settings.max_warp)
    times, done = np.full(len(starts), m0), np.zeros(len(starts))
    for i, beat in enumerate(inside):
        before = beat - inside[i - 1] if i > 0 else typical_period
        after = inside[i + 1] - beat if i + 1 < len(inside) else typical_period
        rate = (last - done) / np.maximum(m1 - times, 1e-9)
        expected = done + (beat - times) * rate
        reach = settings.beat_snap_fraction * min(before, after) * rate
        j = np.searchsorted(keys, starts + expected)
        left = keys[np.maximum(j - 1, 0)] - starts
        right = keys[np.minimum(j, len(keys) - 1)] - starts
        left_first = np.abs(expected - left) <= np.abs(right - expected)
        taken = np.zeros(len(starts), dtype=bool)
        for key in (np.where(left_first, left, right), np.where(left_first, right, left)):
            dt, df = beat - times, key - done
            rest_dt, rest_df = m1 - beat, last - key
            ok = (~taken & (key >= 0.0) & (np.abs(key - expected) <= reach) & (dt > 0.0) & (df > 0.0)
                  & (df >= low * dt) & (df <= high * dt) & (rest_df > 0.0)
                  & (rest_df >= low * rest_dt) & (rest_df <= high * rest_dt))
            times = np.where(ok, beat, times)
            done = np.where(ok, key, done)
            taken |= ok
        count += taken
    return count
