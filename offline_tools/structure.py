"""Repetition-based segmentation of a song into phrases, and the excitement of each phrase.

Following the paper (self-similarity of CQT feature vectors), at bar resolution:

1. one feature vector per bar: the bar's mean log-CQT (84 semitones) and chroma, each standardized;
2. the bar self-similarity matrix (cosine);
3. Foote novelty: a Gaussian-tapered checkerboard kernel slid along the diagonal, at two scales
   (2 and 4 bars) so that both short riffs and 8-16 bar phrases show, each scale normalized to max 1;
4. boundaries at novelty peaks that stand out (above mean + 0.5 std of the novelty curve), taken
   greedily from the strongest, no two closer than `min_bars`;
5. guard rails: segments longer than `max_bars` are cut into equal whole-bar pieces.

Boundaries therefore always fall on downbeats. The first segment starts at 0 s (a pick-up before the
first downbeat belongs to it) and the last ends at the song's end.
"""

from __future__ import annotations

import numpy as np

MIN_BARS = 4  # a dance phrase; shorter repeats (2-bar riffs) would make segments too short to match
MAX_BARS = 16
NOVELTY_SCALES_BARS = (2, 4)
PEAK_STD_FACTOR = 0.5


def bar_features(cqt_db: np.ndarray, chroma: np.ndarray, bar_frames: np.ndarray) -> np.ndarray:
    """Mean of standardized log-CQT and chroma over each bar.

    Parameters
    ----------
    cqt_db : np.ndarray [shape=(n_bins, T)]
    chroma : np.ndarray [shape=(12, T)]
    bar_frames : np.ndarray [shape=(K+1,), dtype=int]
        Frame of each bar start, then the end frame of the last bar.

    Returns
    -------
    np.ndarray [shape=(K, n_bins + 12)]
    """
    stacked = np.vstack([_standardize_rows(cqt_db), _standardize_rows(chroma)])
    return np.stack([stacked[:, a:max(b, a + 1)].mean(axis=1) for a, b in zip(bar_frames[:-1], bar_frames[1:])])


def novelty(features: np.ndarray) -> np.ndarray:
    """Multi-scale checkerboard novelty at each bar start, shape (K,), in [0, 1] per scale summed."""
    unit = features - features.mean(axis=0, keepdims=True)
    unit /= np.linalg.norm(unit, axis=1, keepdims=True) + 1e-9
    similarity = unit @ unit.T
    total = np.zeros(len(features))
    for half_width in NOVELTY_SCALES_BARS:
        curve = _checkerboard_novelty(similarity, half_width)
        if curve.max() > 0:
            total += curve / curve.max()
    return total


def _checkerboard_novelty(similarity: np.ndarray, half_width: int) -> np.ndarray:
    """Foote novelty at the boundary before each bar k (bars k-w..k-1 against k..k+w-1)."""
    n = len(similarity)
    offsets = np.arange(-half_width, half_width) + 0.5
    taper = np.exp(-0.5 * (offsets / half_width) ** 2)
    kernel = np.sign(offsets)[:, None] * np.sign(offsets)[None, :] * np.outer(taper, taper)
    padded = np.pad(similarity, half_width, mode="edge")
    curve = np.zeros(n)
    for k in range(1, n):
        window = padded[k : k + 2 * half_width, k : k + 2 * half_width]
        curve[k] = np.sum(kernel * window)  # similar within each side, dissimilar across -> peak
    return np.maximum(curve, 0.0)


def pick_boundaries(curve: np.ndarray, *, min_bars: int = MIN_BARS, max_bars: int = MAX_BARS) -> np.ndarray:
    """Bar indices where segments start (always including 0), shape (S,), increasing.

    Peaks of `curve` above mean + 0.5 std are taken from the strongest down, skipping any closer than
    `min_bars` to the song's ends or to one already taken; then over-long segments are split evenly.
    """
    n = len(curve)
    threshold = curve.mean() + PEAK_STD_FACTOR * curve.std()
    is_peak = np.zeros(n, dtype=bool)
    is_peak[1:-1] = (curve[1:-1] >= curve[:-2]) & (curve[1:-1] >= curve[2:]) & (curve[1:-1] > threshold)
    chosen: list[int] = []
    for k in np.argsort(-curve):
        if not is_peak[k] or k < min_bars or n - k < min_bars:
            continue
        if all(abs(k - c) >= min_bars for c in chosen):
            chosen.append(int(k))
    starts = sorted([0] + chosen)
    return np.array(_split_long(starts, n, max_bars), dtype=int)


def _split_long(starts: list[int], n_bars: int, max_bars: int) -> list[int]:
    result = []
    for a, b in zip(starts, starts[1:] + [n_bars]):
        pieces = int(np.ceil((b - a) / max_bars))
        result.extend(a + (i * (b - a)) // pieces for i in range(pieces))
    return result


def segment_energy(spans: np.ndarray, times: np.ndarray, rms: np.ndarray, onset: np.ndarray, flux: np.ndarray) -> np.ndarray:
    """Excitement of each segment in [0, 1] across the song.

    The mean over each segment of three frame curves - loudness (RMS in dB), onset density (an
    impulse of height frame_rate at each detected onset, so its mean is onsets per second) and
    spectral flux (the onset envelope) - each z-scored across the song's segments, averaged, then mapped linearly so the
    calmest segment is 0 and the most excited 1. A song with one segment, or all segments equal,
    gets 0.5 everywhere.

    Parameters
    ----------
    spans : np.ndarray [shape=(S, 2)]
        Segment start and end in seconds.
    times : np.ndarray [shape=(T,)]
        Time of each frame of the curves.
    rms, onset, flux : np.ndarray [shape=(T,)]
        RMS amplitude, onset density, spectral flux.

    Returns
    -------
    np.ndarray [shape=(S,)]
    """
    loudness = 20.0 * np.log10(np.maximum(rms, 1e-5))
    per_segment = []
    for curve in (loudness, onset, flux):
        means = np.array([curve[(times >= a) & (times < b)].mean() if np.any((times >= a) & (times < b)) else curve.mean() for a, b in spans])
        per_segment.append(_zscore(means))
    combined = np.mean(per_segment, axis=0)
    spread = combined.max() - combined.min()
    if len(spans) < 2 or spread <= 1e-9:
        return np.full(len(spans), 0.5)
    return (combined - combined.min()) / spread


def extend_bar_grid(bar_frames: np.ndarray, n_frames: int) -> np.ndarray:
    """Bar starts continued at the median bar period over the untracked head and tail of the song.

    The beat tracker drops weak beats at the ends (intros, fade-outs); the dance still goes on
    there, so segmentation and the max-length guard rail see those bars too.
    """
    period = int(np.median(np.diff(bar_frames)))
    if period <= 0:
        return bar_frames
    # A head bar may start up to half a period before frame 0 (a pick-up): it is clipped to 0.
    head = np.maximum(np.arange(bar_frames[0] - period, -(period // 2) - 1, -period)[::-1], 0)
    tail = np.arange(bar_frames[-1] + period, n_frames - period // 2, period)
    return np.concatenate([head, bar_frames, tail]).astype(int)


def _standardize_rows(x: np.ndarray) -> np.ndarray:
    return (x - x.mean(axis=1, keepdims=True)) / (x.std(axis=1, keepdims=True) + 1e-9)


def _zscore(x: np.ndarray) -> np.ndarray:
    spread = x.std()
    return (x - x.mean()) / spread if spread > 0 else np.zeros_like(x, dtype=np.float64)
