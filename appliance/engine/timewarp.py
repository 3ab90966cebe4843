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
    last = float(max(frames - 1, 1))
    span = max(m1 - m0, 1e-6)
    nominal = last / span                                    # frames per music second
    lo, hi = np.searchsorted(beats, [m0, m1], side="right")
    inside = beats[lo:hi]
    if len(inside) and inside[-1] >= m1:
        inside = inside[:-1]
    if len(keyframes) == 0 or len(inside) == 0 or settings.max_warp == 0.0:
        return np.array([m0, m1]), np.array([0.0, last])
    key_times = m0 + np.asarray(keyframes, dtype=np.float64) / nominal
    nearest = _nearest(key_times, inside)
    if typical_period is None:
        typical_period = float(np.median(np.diff(beats))) if len(beats) > 1 else 0.5
    period = _beat_periods(inside, typical_period)
    close = np.abs(key_times[nearest] - inside) <= settings.beat_snap_fraction * period
    low, high = nominal * (1.0 - settings.max_warp), nominal * (1.0 + settings.max_warp)
    times, frames_out = [m0], [0.0]
    for beat, key in zip(inside[close].tolist(), np.asarray(keyframes)[nearest[close]].tolist()):
        dt, df = beat - times[-1], key - frames_out[-1]
        if dt <= 0.0 or df <= 0.0 or not (low <= df / dt <= high):
            continue
        rest_dt, rest_df = m1 - beat, last - key
        if rest_dt <= 0.0 or rest_df <= 0.0:
            continue
        times.append(beat)
        frames_out.append(float(key))
    # The last piece must reach the end within the bound too: drop anchors until it does.
    while len(times) > 1 and not (low <= (last - frames_out[-1]) / (m1 - times[-1]) <= high):
        times.pop()
        frames_out.pop()
    times.append(m1)
    frames_out.append(last)
    return np.array(times), np.array(frames_out)


def _nearest(values: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """Index into ``values`` (sorted) of the element nearest each target."""
    right = np.clip(np.searchsorted(values, targets), 1, len(values) - 1) if len(values) > 1 else \
        np.zeros(len(targets), dtype=np.int64)
    if len(values) == 1:
        return right
    left = right - 1
    return np.where(np.abs(values[left] - targets) <= np.abs(values[right] - targets), left, right)


def _beat_periods(inside: np.ndarray, typical: float) -> np.ndarray:
    """Local beat period at each beat (the song's typical period when a neighbour is missing)."""
    if len(inside) < 2:
        return np.full(len(inside), typical)
    gaps = np.diff(inside)
    before = np.concatenate([[typical], gaps])
    after = np.concatenate([gaps, [typical]])
    return np.minimum(before, after)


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
    """

    __slots__ = ("times", "frames", "_t", "_f", "_m")

    def __init__(self, times: np.ndarray, frames: np.ndarray):
        self.times = np.asarray(times, dtype=np.float64)
        self.frames = np.asarray(frames, dtype=np.float64)
        secant = np.diff(self.frames) / np.maximum(np.diff(self.times), 1e-12)
        slopes = np.empty(len(self.times))
        slopes[0], slopes[-1] = secant[0], secant[-1]
        if len(secant) > 1:
            a, b = secant[:-1], secant[1:]
            slopes[1:-1] = np.where(a * b > 0, 2.0 * a * b / np.maximum(a + b, 1e-12), 0.0)
        self._t, self._f, self._m = self.times.tolist(), self.frames.tolist(), slopes.tolist()

    def shifted(self, offset: float) -> "Warp":
        return Warp(self.times + offset, self.frames)

    def __call__(self, t: float) -> float:
        """The (fractional) candidate frame shown at music time ``t`` (held at the ends)."""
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
