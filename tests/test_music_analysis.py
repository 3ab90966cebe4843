"""Music analysis on known-answer synthetic songs, bad inputs and one annotated GTZAN clip."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
import soundfile

from appliance.errors import AnalysisError
from offline_tools.music_analysis import MusicAnalysis, analyse_music

SR = 22050
BEAT = 0.5  # 120 BPM
PHRASE_BEATS = 16  # four 4/4 bars: the shortest phrase the segmentation keeps


def data_dir() -> str:
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    return os.path.abspath(os.environ.get("DANCEBOX_DATA", os.path.join(root, "..", "shared", "data")))


def click(rng: np.random.Generator, loud: float) -> np.ndarray:
    """A 30 ms decaying noise burst, like a hi-hat or a metronome tick."""
    n = int(0.03 * SR)
    return loud * rng.standard_normal(n) * np.exp(-np.arange(n) / (0.005 * SR))


def click_track(seconds: float, rng: np.random.Generator) -> np.ndarray:
    """Clicks every 0.5 s from t=0, the first of every four louder (the downbeat)."""
    y = np.zeros(int(seconds * SR))
    for i, t in enumerate(np.arange(0, seconds - 0.05, BEAT)):
        burst = click(rng, 0.8 if i % 4 == 0 else 0.4)
        start = int(round(t * SR))
        y[start : start + len(burst)] += burst
    return y


def phrase(pitches_hz: list[float], harmonics: list[float]) -> np.ndarray:
    """One note per beat, cycling through `pitches_hz`, with the given harmonic amplitudes (timbre)."""
    n = int(BEAT * SR)
    t = np.arange(n) / SR
    envelope = np.minimum(1.0, t / 0.01) * np.exp(-t / 0.3)
    notes = []
    for beat in range(PHRASE_BEATS):
        f0 = pitches_hz[beat % len(pitches_hz)]
        tone = sum(a * np.sin(2 * np.pi * f0 * (k + 1) * t) for k, a in enumerate(harmonics))
        notes.append(0.3 * envelope * tone / sum(harmonics))
    return np.concatenate(notes)


def write(tmp_path, name: str, y: np.ndarray) -> str:
    path = str(tmp_path / name)
    soundfile.write(path, y.astype(np.float32), SR)
    return path


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


@pytest.fixture
def click_song(tmp_path, rng) -> tuple[str, MusicAnalysis]:
    path = write(tmp_path, "click120.wav", click_track(20.0, rng))
    return path, analyse_music(path)


def test_click_track_gives_beats_half_a_second_apart(click_song):
    _, analysis = click_song
    assert abs(analysis.tempo - 120.0) < 1.0
    assert len(analysis.beats) >= 35
    assert np.all(np.abs(np.diff(analysis.beats) - BEAT) < 0.02)
    clicks = np.arange(0, 20.0, BEAT)
    nearest = np.abs(analysis.beats[:, None] - clicks[None, :]).min(axis=1)
    assert np.all(nearest < 0.03), "beats must sit on the clicks, not between them"


def test_click_track_downbeats_on_the_accents(click_song):
    _, analysis = click_song
    assert analysis.meter == 4
    accents = np.arange(0, 20.0, 4 * BEAT)
    offset = np.abs(analysis.bars[:, None] - accents[None, :]).min(axis=1)
    assert np.all(offset < 0.03)
    assert set(np.unique(analysis.beat_in_bar)) == {1, 2, 3, 4}


def test_fields_shapes_and_json(click_song):
    path, a = click_song
    assert a.duration == pytest.approx(20.0, abs=1e-3) and a.sample_rate == SR
    assert len(a.sha256) == 64
    assert a.beats.shape == a.beat_in_bar.shape
    assert a.cqt_db.shape[0] == 84 and a.cqt_db.shape[1] == pytest.approx(len(a.onset_envelope), abs=1)
    assert a.onset_rate == pytest.approx(SR / 512)
    assert a.segments.shape == (len(a.segment_energy), 2)
    assert a.segments[0, 0] == 0.0 and a.segments[-1, 1] == pytest.approx(a.duration)
    assert np.all(a.segments[1:, 0] == a.segments[:-1, 1])
    assert np.all((a.segment_energy >= 0) & (a.segment_energy <= 1))
    summary = json.loads(a.to_json())
    assert summary["tempo"] == pytest.approx(a.tempo, abs=1e-3)
    assert len(summary["segments"]) == len(a.segments) and summary["path"] == path


def test_rhythm_feature_peaks_on_beats(click_song):
    _, a = click_song
    rate = 100.0
    feature = a.rhythm_feature(4.0, 8.0, rate)
    assert feature.shape == (400,)
    on_beat = [feature[int(round((b - 4.0) * rate))] for b in a.beats if 4.0 <= b < 8.0]
    between = [feature[int(round((b + BEAT / 2 - 4.0) * rate))] for b in a.beats if 4.0 <= b < 7.5]
    assert min(on_beat) > 0.9 and max(between) < 0.01
    onset = a.rhythm_feature(4.0, 8.0, rate, kind="onset", normalize=True)
    assert onset.shape == (400,) and np.linalg.norm(onset) == pytest.approx(1.0)
    assert abs(onset.mean()) < 1e-9
    with pytest.raises(AnalysisError, match="kind must be"):
        a.rhythm_feature(0, 1, rate, kind="spectral")


def test_repeated_phrases_are_cut_at_the_repeats(tmp_path, rng):
    a = phrase([261.6, 329.6, 392.0, 523.3], [1.0, 0.5, 0.25])  # C major arpeggio, soft timbre
    b = phrase([185.0, 233.1, 277.2, 370.0], [1.0, 0.0, 0.8, 0.0, 0.6])  # F# arpeggio, hollow timbre
    tune = np.concatenate([a, b, a, b])
    y = tune + click_track(len(tune) / SR, rng)[: len(tune)]
    analysis = analyse_music(write(tmp_path, "abab.wav", y))
    phrase_seconds = PHRASE_BEATS * BEAT
    expected = np.array([1, 2, 3]) * phrase_seconds
    found = analysis.segments[1:, 0]
    assert len(found) == len(expected), f"boundaries at {found}, expected {expected}"
    assert np.all(np.abs(found - expected) <= BEAT)


def test_garbage_bytes_are_refused(tmp_path):
    path = tmp_path / "garbage.wav"
    path.write_bytes(np.random.default_rng(0).bytes(50_000))
    with pytest.raises(AnalysisError, match=r"garbage\.wav: cannot decode as audio.*expected a wav, flac, ogg or mp3"):
        analyse_music(path)


def test_missing_and_empty_files_are_refused(tmp_path):
    with pytest.raises(AnalysisError, match="song file not found"):
        analyse_music(tmp_path / "nothing.ogg")
    (tmp_path / "empty.wav").write_bytes(b"")
    with pytest.raises(AnalysisError, match=r"empty \(0 bytes\)"):
        analyse_music(tmp_path / "empty.wav")


def test_silence_is_refused(tmp_path):
    path = write(tmp_path, "silence.wav", np.zeros(20 * SR))
    with pytest.raises(AnalysisError, match=r"silence\.wav: the audio is silent"):
        analyse_music(path)


def test_too_short_song_is_refused(tmp_path, rng):
    path = write(tmp_path, "short.wav", click_track(4.0, rng))
    with pytest.raises(AnalysisError, match=r"short\.wav: the song is 4\.00 s long; at least 8 s"):
        analyse_music(path)


def test_real_gtzan_clip_matches_its_annotation():
    mir_eval = pytest.importorskip("mir_eval")
    clip = os.path.join(data_dir(), "music", "gtzan", "disco.00004.wav")
    if not os.path.exists(clip):
        pytest.skip(f"shared data not found at {clip} (set DANCEBOX_DATA)")
    reference = np.loadtxt(clip[:-4] + ".beats", ndmin=2)[:, 0]
    analysis = analyse_music(clip)
    f = mir_eval.beat.f_measure(mir_eval.beat.trim_beats(reference), mir_eval.beat.trim_beats(analysis.beats))
    assert f > 0.9
    assert 115 < analysis.tempo < 128
