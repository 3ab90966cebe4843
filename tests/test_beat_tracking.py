"""Beat tracker on known-answer synthetic signals: sub-frame beat periods, metrical level, no pulse."""

from __future__ import annotations

import numpy as np
import pytest

from offline_tools import beat_tracking

SR = 22050
FRAME_RATE = SR / beat_tracking.HOP_LENGTH


def burst(rng: np.random.Generator, seconds: float, decay: float, loud: float) -> np.ndarray:
    """Decaying noise burst (hi-hat, snare) of `seconds`, time constant `decay` s."""
    n = int(seconds * SR)
    return loud * rng.standard_normal(n) * np.exp(-np.arange(n) / (decay * SR))


def kick(loud: float) -> np.ndarray:
    """Decaying 60 Hz thump with a short click at the attack, like a bass drum."""
    t = np.arange(int(0.15 * SR)) / SR
    return loud * (np.sin(2 * np.pi * 60 * t) * np.exp(-t / 0.05) + 0.3 * np.exp(-t / 0.002))


def add(y: np.ndarray, sound: np.ndarray, at_seconds: float) -> None:
    start = int(round(at_seconds * SR))
    end = min(len(y), start + len(sound))
    y[start:end] += sound[: end - start]


def drum_loop(bpm: float, seconds: float, rng: np.random.Generator) -> np.ndarray:
    """Rock beat: kick on 1 and 3, snare on 2 and 4, softer hi-hats on every off-beat (eighths)."""
    beat = 60.0 / bpm
    y = np.zeros(int(seconds * SR))
    for i, t in enumerate(np.arange(0.1, seconds - 0.2, beat)):
        add(y, kick(0.9) if i % 2 == 0 else burst(rng, 0.12, 0.03, 0.5), t)
        add(y, burst(rng, 0.04, 0.006, 0.25), t + beat / 2)
    return y


def test_off_beat_hi_hats_do_not_double_the_tempo():
    y = drum_loop(90.0, 30.0, np.random.default_rng(3))
    envelope = beat_tracking.onset_envelope(y, SR)
    tempo, frames = beat_tracking.track_beats(envelope, SR)
    assert tempo == pytest.approx(90.0, rel=0.02)
    beats = frames / FRAME_RATE
    expected = 0.1 + np.arange(len(beats) + 2) * 60.0 / 90.0
    # every beat on a kick or a snare, none on the hi-hats 333 ms away. 50 ms covers the
    # 23 ms frame grid plus the flux peaking a frame after the attack (mir_eval allows 70 ms).
    error = np.min(np.abs(beats[:, None] - expected[None, :]), axis=1)
    assert np.all(error < 0.05), error.max()
    assert np.median(np.diff(beats)) == pytest.approx(60.0 / 90.0, abs=0.025)


def test_beat_period_between_whole_frames_does_not_drift():
    # 25.4 frames per beat (101.7 BPM at 43 frames/s): a DP on whole-frame periods would use 25
    # and, held tight, slip a beat every ~60 beats; soft onsets make the DP lean on the period.
    period = 25.4
    n_beats = 100
    envelope = np.full(int(period * (n_beats + 1)), 0.2)
    onsets = np.round(np.arange(n_beats) * period + 5).astype(int)
    envelope[onsets] += 1.0
    tempo = 60.0 * FRAME_RATE / period
    frames = beat_tracking.dp_beats(envelope, FRAME_RATE, tempo)
    nearest = np.min(np.abs(frames[:, None] - onsets[None, :]), axis=1)
    assert len(frames) >= n_beats - 2
    assert np.all(nearest <= 1), nearest.max()


def test_estimated_tempo_interpolates_between_lags():
    period = 25.4
    envelope = np.zeros(2000)
    envelope[np.round(np.arange(0, 1990, period)).astype(int)] = 1.0
    assert beat_tracking.estimate_tempo(envelope, FRAME_RATE) == pytest.approx(60 * FRAME_RATE / period, rel=0.01)


def test_flat_or_tiny_envelope_has_no_tempo():
    assert beat_tracking.estimate_tempo(np.ones(500), FRAME_RATE) == 0.0
    assert beat_tracking.estimate_tempo(np.ones(2), FRAME_RATE) == 0.0
    tempo, frames = beat_tracking.track_beats(np.zeros(500), SR)
    assert tempo == 0.0 and len(frames) == 0
