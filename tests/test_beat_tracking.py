"""Beat tracker on known-answer synthetic signals: librosa's placement, metrical level, no pulse."""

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


def backbeat(bpm: float, seconds: float, rng: np.random.Generator, hats: float = 0.0) -> np.ndarray:
    """Kick and snare taking turns on the beats, optional hi-hats (loudness `hats`) on the off-beats."""
    beat = 60.0 / bpm
    y = np.zeros(int(seconds * SR))
    for i, t in enumerate(np.arange(0.1, seconds - 0.2, beat)):
        add(y, kick(0.9) if i % 2 == 0 else burst(rng, 0.12, 0.03, 0.5), t)
        if hats:
            add(y, burst(rng, 0.04, 0.006, hats), t + beat / 2)
    return y


def tempo_of(y: np.ndarray, *, drums: bool = True) -> float:
    power = beat_tracking.power_spectrogram(y)
    envelope = beat_tracking.beat_envelope(y, SR, power=power)
    bands = beat_tracking.drum_band_onsets(y, SR, power=power) if drums else None
    return beat_tracking.track_beats(envelope, SR, drum_bands=bands)[0]


def test_fast_backbeat_is_tracked_at_full_tempo_not_half_time():
    # At 176 BPM the prior alone leans to 88 (each kick-snare pair as one beat); the alternation of
    # kick and snare from beat to beat is what says the beat is 176.
    y = backbeat(176.0, 20.0, np.random.default_rng(1))
    assert tempo_of(y, drums=False) == pytest.approx(88.0, rel=0.02)
    assert tempo_of(y) == pytest.approx(176.0, rel=0.02)


def test_backbeat_is_found_across_a_bar_that_swaps_kick_and_snare():
    # Halfway through, a fill leaves out one beat's kick, so the kick moves from the even to the odd
    # beats: measured over the whole song the two halves cancel, measured per four bars they agree.
    rng = np.random.default_rng(4)
    beat = 60.0 / 176.0
    y = np.zeros(int(40.0 * SR))
    for i, t in enumerate(np.arange(0.1, 39.7, beat)):
        add(y, kick(0.9) if (i + (i >= 58)) % 2 == 0 else burst(rng, 0.12, 0.03, 0.5), t)
    assert tempo_of(y) == pytest.approx(176.0, rel=0.02)


def test_slow_backbeat_under_eighth_note_hi_hats_is_not_doubled():
    y = backbeat(68.0, 30.0, np.random.default_rng(2), hats=0.4)
    assert tempo_of(y, drums=False) == pytest.approx(136.0, rel=0.02)
    assert tempo_of(y) == pytest.approx(68.0, rel=0.02)


def hi_hat(rng: np.random.Generator, loud: float) -> np.ndarray:
    """Open hi-hat: noise above 6 kHz with a 50 ms decay (a hat has next to nothing at 1-4 kHz)."""
    n = int(0.12 * SR)
    spectrum = np.fft.rfft(rng.standard_normal(n))
    spectrum[np.fft.rfftfreq(n, 1.0 / SR) < 6000.0] = 0.0
    noise = np.fft.irfft(spectrum, n)
    return loud * noise / noise.std() * np.exp(-np.arange(n) / (0.05 * SR))


@pytest.mark.parametrize("bpm", [100.0, 118.0])
def test_four_on_the_floor_with_off_beat_hats_is_not_doubled(bpm):
    # House: a kick on every beat and an open hat on every off-beat alternate at twice the tempo,
    # like a kick and a snare would; the hats are not snares, so the beat stays the kick's.
    rng = np.random.default_rng(0)
    beat = 60.0 / bpm
    y = np.zeros(int(30.0 * SR))
    for t in np.arange(0.1, 29.7, beat):
        add(y, kick(0.9), t)
        add(y, hi_hat(rng, 0.6), t + beat / 2)
    assert tempo_of(y) == pytest.approx(bpm, rel=0.02)


def test_without_drum_evidence_the_beats_are_librosas():
    # No drums, no alternation at any level: tempo and beats are exactly librosa.beat.beat_track's
    # (at the fitted tightness) on the same envelope.
    import librosa

    rng = np.random.default_rng(1)
    y = np.zeros(int(20.0 * SR))
    for t in np.arange(0.1, 19.7, 60.0 / 100.0):
        add(y, burst(rng, 0.04, 0.006, 0.5), t)
    envelope = beat_tracking.beat_envelope(y, SR)
    tempo, frames = beat_tracking.track_beats(envelope, SR, drum_bands=beat_tracking.drum_band_onsets(y, SR))
    librosa_tempo, librosa_frames = librosa.beat.beat_track(
        onset_envelope=envelope, sr=SR, tightness=beat_tracking.DEFAULT_SETTINGS.tightness)
    np.testing.assert_array_equal(frames, librosa_frames)
    # the tempo reported is the beats' own rate, finer than librosa's whole-lag estimate
    assert abs(float(np.atleast_1d(librosa_tempo)[0]) - 100.0) > 0.5  # lag 26 frames: 99.4 BPM
    assert tempo == pytest.approx(100.0, rel=0.003)


def test_backbeat_alternation_sign():
    frames = np.arange(10, 410, 20)
    kick, snare = np.zeros(420), np.zeros(420)
    kick[frames[0::2]] = 1.0
    snare[frames[1::2]] = 1.0
    assert beat_tracking.backbeat_alternation(frames, kick, snare) > 0.9
    # both drums on the same beats (half the beats are off-beats): they move together, not in turn
    assert beat_tracking.backbeat_alternation(frames, kick, kick) < -0.9
    # a band that is the same on every beat carries no evidence either way
    assert beat_tracking.backbeat_alternation(frames, kick, np.ones(420)) == pytest.approx(0.0, abs=1e-9)
    assert beat_tracking.backbeat_alternation(frames[:5], kick, snare) == 0.0


def test_off_beat_hi_hats_do_not_double_the_tempo():
    y = drum_loop(90.0, 30.0, np.random.default_rng(3))
    envelope = beat_tracking.beat_envelope(y, SR)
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
    # 25.4 frames per beat (101.7 BPM at 43 frames/s): librosa's DP rounds the period to 25 frames,
    # but its penalty is soft enough to follow the onsets rather than slip a beat every ~60 beats.
    period = 25.4
    n_beats = 100
    envelope = np.full(int(period * (n_beats + 1)), 0.2)
    onsets = np.round(np.arange(n_beats) * period + 5).astype(int)
    envelope[onsets] += 1.0
    tempo = 60.0 * FRAME_RATE / period
    frames = beat_tracking.place_beats(envelope, FRAME_RATE, tempo)
    nearest = np.min(np.abs(frames[:, None] - onsets[None, :]), axis=1)
    assert len(frames) >= n_beats - 2
    assert np.all(nearest <= 1), nearest.max()


def test_flat_or_tiny_envelope_has_no_tempo():
    assert beat_tracking.librosa_tempo(np.ones(500), FRAME_RATE) == 0.0
    assert beat_tracking.librosa_tempo(np.ones(2), FRAME_RATE) == 0.0
    tempo, frames = beat_tracking.track_beats(np.zeros(500), SR)
    assert tempo == 0.0 and len(frames) == 0
