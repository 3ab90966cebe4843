"""Rhythm matching: a planted rhythm is found at its clip, offset and scale; the FFT matches brute force."""

from __future__ import annotations

import numpy as np
import pytest

from offline_tools.candidates import (
    CandidateSettings, MotionStream, correlate, find_candidates, scaled_template, suppress_non_maxima)
from offline_tools.motion_analysis import impulse_train

RATE = 30.0
SIGMA = 0.05


@pytest.fixture
def rng():
    return np.random.default_rng(7)


def random_clip(rng, seconds: float) -> np.ndarray:
    times = np.cumsum(rng.uniform(0.3, 1.1, size=int(seconds)))
    return impulse_train(times[times < seconds], 0.0, seconds, RATE, SIGMA)


def test_planted_rhythm_found_at_its_offset_and_scale(rng):
    # Music: a 6 s segment with beats 0.5 s apart plus a syncopated one. The motion in clip 1 hits
    # the same pattern from 7.0 s on, played slower: source second t plays at music time t * 1.05,
    # so the keyframes sit at 7.0 + beat / 1.05.
    beats = np.concatenate([np.arange(0, 6, 0.5), [1.25, 3.75]])
    music = impulse_train(beats, 0.0, 6.0, RATE, SIGMA)
    scale = 1.05
    keyframes = np.sort(np.concatenate([rng.uniform(0, 6.5, 6), 7.0 + beats / scale, rng.uniform(13.0, 20.0, 8)]))
    clips = [random_clip(rng, 30.0), impulse_train(keyframes, 0.0, 20.0, RATE, SIGMA), random_clip(rng, 25.0)]
    stream = MotionStream.from_features(clips, RATE)
    settings = CandidateSettings(scales=(0.9, 0.95, 1.0, 1.05, 1.1), threshold=0.3, max_per_segment=10)
    found = find_candidates([music], stream, settings)
    assert found.clip[0] == 1
    assert found.start[0] == pytest.approx(7.0 * RATE, abs=1)
    assert found.scale[0] == pytest.approx(1.05)
    assert found.frames[0] == round(6.0 * RATE / 1.05)
    assert found.score[0] > 0.95
    assert np.all(np.diff(found.score) <= 0)  # best first
    assert found.per_segment.tolist() == [len(found.clip)]


def test_fft_correlation_equals_pearson_at_every_position(rng):
    clips = [random_clip(rng, 12.0), random_clip(rng, 9.0)]
    stream = MotionStream.from_features(clips, RATE)
    template = scaled_template(random_clip(rng, 4.0), 0.95)
    scores = correlate(stream, template)
    n = len(template)
    x = stream.feature
    for p in range(len(x)):
        clip = np.searchsorted(stream.clip_starts, p, side="right") - 1
        if p + n > stream.clip_starts[clip + 1]:
            assert scores[p] == -np.inf  # the window would cross into the next clip
            continue
        expected = np.corrcoef(template, x[p:p + n])[0, 1]
        assert scores[p] == pytest.approx(expected, abs=1e-9)


def test_suppression_keeps_one_peak_per_neighbourhood():
    score = np.array([0.1, 0.5, 0.6, 0.5, 0.2, 0.2, 0.9, -np.inf, 0.3, 0.3])
    assert suppress_non_maxima(score, 1).tolist() == [2, 6, 8]  # 9 ties with 8: the first wins
    assert suppress_non_maxima(score, 2).tolist() == [2, 6]  # 8 is within 2 of the 0.9


def test_k_and_threshold_bound_the_list(rng):
    stream = MotionStream.from_features([random_clip(rng, 200.0) for _ in range(3)], RATE)
    music = [random_clip(rng, 5.0), random_clip(rng, 8.0)]
    found = find_candidates(music, stream, CandidateSettings(threshold=0.0, max_per_segment=25))
    assert found.per_segment.tolist() == [25, 25]
    assert (found.above_threshold >= 25).all()
    strict = find_candidates(music, stream, CandidateSettings(threshold=0.99))
    assert strict.num_candidates == 0 and (strict.best_score < 0.99).all()
    # Near-duplicates are suppressed: two kept offsets of one clip are at least 0.25 s apart.
    for s in range(2):
        part = found.segment_slice(s)
        key = found.clip[part] * 100000 + found.start[part]
        gaps = np.diff(np.sort(key))
        assert gaps.min() >= int(0.25 * RATE)
