"""Stage 3: candidate motion segments for every music segment, by rhythm matching.

For a music segment of duration D and a time scale s (source second t plays at music time t * s),
the music rhythm feature of the segment is resampled onto source time (``template[k] = m(k * s)``,
``round(D / s * rate)`` samples) and its normalized correlation (Pearson) with the motion rhythm
feature is taken at *every* position of every clip at once:

    r(p) = sum_k t'[k] x[p+k] / (||t'|| * sqrt(sum_k x[p+k]^2 - (sum_k x[p+k])^2 / n))

with ``t'`` the zero-mean template. The numerator for all positions is one FFT product with the
spectrum of the whole library's feature (computed once, all clips end to end); the window sums of
the denominator are running sums. A position counts only where the window fits inside one clip.

Of the scales, each position keeps its best. Positions above ``threshold`` that are the best within
``min_separation`` seconds of their clip are kept (non-maximum suppression, so one good match does
not turn into a dozen near-identical offsets), and of those the ``max_per_segment`` best.

A segment without rhythm (a flat feature: a silent intro, a held chord) correlates 0 with every
position; it takes offsets spread evenly over the library instead, so the engine picks them by
intensity alone.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from appliance.errors import AnalysisError

DEFAULT_SCALES = tuple(float(s) for s in np.round(np.linspace(0.9, 1.1, 7), 4))


@dataclass(frozen=True)
class CandidateSettings:
    """Choices of the rhythm matching.

    Attributes
    ----------
    scales : tuple of float
        Time scales s tried (METHOD.md: [0.9, 1.1]).
    threshold : float
        Minimum normalized correlation of a candidate, in [-1, 1].
    max_per_segment : int
        K: best candidates kept per music segment (1300: the paper's 1319 per segment on 69 minutes).
    min_separation : float
        Seconds between two kept offsets in one clip (non-maximum suppression).
    """

    scales: tuple[float, ...] = DEFAULT_SCALES
    threshold: float = 0.2
    max_per_segment: int = 1300
    min_separation: float = 0.25

    def __post_init__(self) -> None:
        if not self.scales or any(not (0.25 <= s <= 4.0) for s in self.scales):
            raise AnalysisError(f"time scales must lie in [0.25, 4], got {self.scales}")
        if not -1.0 <= self.threshold <= 1.0:
            raise AnalysisError(f"the candidate threshold is a correlation in [-1, 1], got {self.threshold}")
        if self.max_per_segment < 1:
            raise AnalysisError(f"max candidates per segment must be at least 1, got {self.max_per_segment}")
        if self.min_separation < 0:
            raise AnalysisError(f"min_separation must be >= 0 seconds, got {self.min_separation}")


@dataclass
class MotionStream:
    """The motion rhythm features of all clips end to end, at one rate.

    Attributes
    ----------
    rate : float
        Samples per second (the clips' frame rate: sample index = frame index).
    feature : np.ndarray [shape=(N,)]
        All clips' features concatenated.
    clip_starts : np.ndarray [shape=(n_clips + 1,), dtype=int64]
        Clip c covers ``feature[clip_starts[c]:clip_starts[c+1]]``.
    """

    rate: float
    feature: np.ndarray
    clip_starts: np.ndarray
    _spectrum: dict = field(default_factory=dict, repr=False)

    @classmethod
    def from_features(cls, features: Sequence[np.ndarray], rate: float) -> "MotionStream":
        """Concatenate per-clip features ``(F_c,)``, each sampled at ``rate``."""
        lengths = np.array([len(f) for f in features], dtype=np.int64)
        starts = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        feature = np.concatenate([np.asarray(f, dtype=np.float64) for f in features]) if len(features) else np.zeros(0)
        return cls(rate=float(rate), feature=feature, clip_starts=starts)

    @property
    def num_clips(self) -> int:
        return len(self.clip_starts) - 1

    def spectrum(self, length: int) -> np.ndarray:
        """rfft of the feature zero-padded to ``length`` (cached: one per FFT size)."""
        if length not in self._spectrum:
            self._spectrum[length] = np.fft.rfft(self.feature, length)
        return self._spectrum[length]

    def clip_ends(self) -> np.ndarray:
        """End (exclusive) of the clip each position lies in ``(N,)``: a window must end by it."""
        if "ends" not in self._spectrum:
            positions = np.arange(len(self.feature))
            clip_of = np.searchsorted(self.clip_starts, positions, side="right") - 1
            self._spectrum["ends"] = self.clip_starts[np.minimum(clip_of + 1, self.num_clips)].astype(np.int64)
        return self._spectrum["ends"]

    def window_sums(self) -> tuple[np.ndarray, np.ndarray]:
        """Running sums of the feature and its square ``(N+1,)`` each, for window statistics."""
        if "sums" not in self._spectrum:
            x = self.feature
            self._spectrum["sums"] = (np.concatenate([[0.0], np.cumsum(x)]),
                                      np.concatenate([[0.0], np.cumsum(x * x)]))
        return self._spectrum["sums"]


@dataclass
class Candidates:
    """Candidates of every music segment; segment s owns ``[segment_offsets[s], segment_offsets[s+1])``.

    Attributes
    ----------
    segment_offsets : np.ndarray [shape=(S+1,), dtype=int64]
    clip : np.ndarray [shape=(C,), dtype=int64]
        Clip index (order of the stream).
    start : np.ndarray [shape=(C,), dtype=int64]
        First frame in the clip.
    frames : np.ndarray [shape=(C,), dtype=int64]
        Frames spanned (``round(D / s * rate)``).
    scale : np.ndarray [shape=(C,)]
        Time scale s.
    score : np.ndarray [shape=(C,)]
        Normalized correlation, descending within a segment.
    best_score : np.ndarray [shape=(S,)]
        Best correlation found per segment, kept or not (-inf: no clip long enough).
    above_threshold : np.ndarray [shape=(S,), dtype=int64]
        Positions x scales above the threshold before suppression and K (the paper-style count).
    """

    segment_offsets: np.ndarray
    clip: np.ndarray
    start: np.ndarray
    frames: np.ndarray
    scale: np.ndarray
    score: np.ndarray
    best_score: np.ndarray
    above_threshold: np.ndarray

    @property
    def per_segment(self) -> np.ndarray:
        """Candidates kept per segment ``(S,)``."""
        return np.diff(self.segment_offsets)

    @property
    def num_candidates(self) -> int:
        return len(self.clip)

    def segment_slice(self, s: int) -> slice:
        return slice(int(self.segment_offsets[s]), int(self.segment_offsets[s + 1]))


def scaled_template(feature: np.ndarray, scale: float) -> np.ndarray:
    """The music feature of a segment on source time: ``out[k] = feature(k * scale)``.

    Parameters
    ----------
    feature : np.ndarray [shape=(n,)]
        Music rhythm feature of the segment at the stream rate.
    scale : float
        Time scale s; the output spans ``round(n / s)`` samples.
    """
    n = len(feature)
    count = max(2, int(round(n / scale)))
    return np.interp(np.arange(count) * scale, np.arange(n), feature)


def correlate(stream: MotionStream, template: np.ndarray) -> np.ndarray:
    """Normalized correlation of ``template`` at every position of ``stream``.

    Returns
    -------
    np.ndarray [shape=(N,)]
        ``r(p)`` for windows starting at p that fit inside one clip; ``-inf`` elsewhere; 0 where the
        template or the window is flat (nothing to correlate).
    """
    return correlate_many(stream, [template])[0]


def correlate_many(stream: MotionStream, templates: Sequence[np.ndarray]) -> np.ndarray:
    """:func:`correlate` for several templates at once (one batched FFT) ``(len(templates), N)``."""
    total = len(stream.feature)
    out = np.full((len(templates), total), -np.inf)
    if total == 0 or not templates:
        return out
    length = _fast_length(total)
    centred = [np.asarray(t, dtype=np.float64) - np.mean(t) for t in templates]
    kernels = np.zeros((len(templates), length))
    for i, t in enumerate(centred):
        n = min(len(t), length)
        kernels[i, :n] = t[:n]
    # Cross-correlation: x (*) t = irfft(X * conj(T)); no wrap-around reaches a valid window since
    # p + k < N <= length for every window that fits.
    numerators = np.fft.irfft(stream.spectrum(length)[None, :] * np.conj(np.fft.rfft(kernels, axis=1)),
                              length, axis=1)
    sums, squares = stream.window_sums()
    clip_end = stream.clip_ends()
    normalized_scores = _kernels().normalized_scores
    for i, t in enumerate(centred):
        n = len(t)
        if n > total:
            continue
        # one compiled pass per template: numpy's fancy-indexed temporaries of the whole library cost 5x more
        normalized_scores(numerators[i], sums, squares, clip_end, n, float(np.sqrt(np.dot(t, t))), out[i])
    return out


def _fast_length(n: int) -> int:
    """Smallest 2^a 3^b 5^c >= n (FFT sizes numpy handles fast)."""
    best = 1 << int(np.ceil(np.log2(max(n, 1))))
    f5 = 1
    while f5 < best:
        f3 = f5
        while f3 < best:
            f2 = f3
            while f2 < n:
                f2 *= 2
            best = min(best, f2)
            f3 *= 3
        f5 *= 5
    return best


def suppress_non_maxima(score: np.ndarray, radius: int) -> np.ndarray:
    """Positions ``(M,)`` that hold the best score within ``radius`` samples (first of equal ones)."""
    # compiled: a sliding window view of the whole library and its two maxima cost 20x more
    return _kernels().local_maxima(np.ascontiguousarray(score, dtype=np.float64), int(max(radius, 0)))


def _kernels():
    from .numba_guard import import_compiled

    return import_compiled("offline_tools._build_kernels")


def _has_no_rhythm(feature: np.ndarray) -> bool:
    """True for a segment whose rhythm feature is flat (silence, a drone): nothing to correlate."""
    values = np.asarray(feature, dtype=np.float64)
    return values.size == 0 or float(np.ptp(values)) <= 1e-9 * max(1.0, float(np.abs(values).max()))


def _rhythm_free_offsets(scores: np.ndarray, scales: np.ndarray, radius: int, limit: int
                         ) -> tuple[np.ndarray, np.ndarray]:
    """Offsets for a segment without rhythm: every position fits it equally (score 0), so take them
    evenly over the library, ``radius`` apart, at the scale nearest 1 that fits, at most ``limit``.

    Without this a song with a silent intro (or a held chord) had no candidate for that segment and
    could not be built at all: every correlation with a flat template is 0, below any threshold.

    Returns
    -------
    which : np.ndarray [shape=(N,), dtype=int]
        Scale index per position.
    peaks : np.ndarray [shape=(M,), dtype=int]
        Chosen positions.
    """
    by_closeness = np.argsort(np.abs(scales - 1.0), kind="stable")
    fits = np.isfinite(scores)  # (scales, N)
    which = np.argmax(scores, axis=0)
    for s in by_closeness[::-1]:  # the nearest-to-1 scale that fits is written last
        which = np.where(fits[s], s, which)
    positions = np.flatnonzero(fits.any(axis=0))[::max(radius, 1)]
    if len(positions) > limit:
        positions = positions[np.linspace(0, len(positions) - 1, limit).round().astype(np.int64)]
    return which, positions


def find_candidates(segment_features: Sequence[np.ndarray], stream: MotionStream,
                    settings: CandidateSettings = CandidateSettings()) -> Candidates:
    """Candidates of every music segment (see the module docstring).

    Parameters
    ----------
    segment_features : sequence of np.ndarray [shape=(n_s,)]
        Music rhythm feature of each segment, sampled at ``stream.rate`` from the segment's start.
    stream : MotionStream
        The library's motion rhythm feature.
    settings : CandidateSettings

    Returns
    -------
    Candidates
        A segment may get no candidates (see ``best_score``); the caller decides if that is an error.
    """
    radius = int(round(settings.min_separation * stream.rate))
    scales = np.asarray(settings.scales, dtype=np.float64)
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("clip", "start", "frames", "scale", "score")}
    counts, best, above = [], [], []
    for feature in segment_features:
        templates = [scaled_template(np.asarray(feature, dtype=np.float64), s) for s in scales]
        scores = correlate_many(stream, templates)  # (scales, N)
        top, which = np.empty(scores.shape[1]), np.empty(scores.shape[1], dtype=np.int64)
        above.append(int(_kernels().best_over_scales(scores, settings.threshold, top, which)))  # argmax, max, count
        best.append(float(top.max()) if top.size else -np.inf)
        if _has_no_rhythm(feature):
            which, peaks = _rhythm_free_offsets(scores, scales, radius, settings.max_per_segment)
        else:
            peaks = suppress_non_maxima(top, radius)
            peaks = peaks[top[peaks] >= settings.threshold]
        if len(peaks) > settings.max_per_segment:
            keep = np.argpartition(-top[peaks], settings.max_per_segment - 1)[:settings.max_per_segment]
            peaks = peaks[keep]
        peaks = peaks[np.argsort(-top[peaks], kind="stable")]
        clip = np.searchsorted(stream.clip_starts, peaks, side="right") - 1
        parts["clip"].append(clip)
        parts["start"].append(peaks - stream.clip_starts[clip])
        parts["frames"].append(np.array([len(templates[w]) for w in which[peaks]], dtype=np.int64))
        parts["scale"].append(scales[which[peaks]])
        parts["score"].append(top[peaks])
        counts.append(len(peaks))
    joined = {k: (np.concatenate(v) if v else np.zeros(0)) for k, v in parts.items()}
    return Candidates(
        segment_offsets=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
        clip=joined["clip"].astype(np.int64), start=joined["start"].astype(np.int64),
        frames=joined["frames"].astype(np.int64), scale=joined["scale"].astype(np.float64),
        score=joined["score"].astype(np.float64), best_score=np.array(best),
        above_threshold=np.array(above, dtype=np.int64))
