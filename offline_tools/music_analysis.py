"""Music analysis of one song: CQT, onsets, tempo, beats, bars, phrases, excitement, rhythm feature.

Step 2 of the method (shared/METHOD.md). `analyse_music(path)` returns a `MusicAnalysis`; the
beat tracker lives in `beat_tracking.py`, the phrase segmentation and excitement in `structure.py`.
All frame curves share one clock: hop 512 samples at the analysis rate (43.07 frames/s at 22050 Hz).
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from appliance.errors import AnalysisError
from offline_tools import beat_tracking, structure
from offline_tools.audio_io import load_audio
from offline_tools.given_beats import GivenBeats, check_within, lay_grid
from offline_tools.numba_guard import compile_lock

MIN_SECONDS = 8.0
MIN_SONG_BARS = 2
SILENCE_RMS = 1e-4  # -80 dBFS over the whole song: nothing a listener would call music
CQT_FMIN_HZ = 32.703195662574764  # C1
CQT_BINS = 84  # 7 octaves, C1..B7
CQT_BINS_PER_OCTAVE = 12

Progress = Callable[[str, float], None]


@dataclass
class MusicAnalysis:
    """Everything the builder needs to know about a song.

    Attributes
    ----------
    path : str
        The analysed file.
    duration : float
        Length in seconds.
    sample_rate : int
        Analysis rate in Hz (the file was resampled to it).
    sha256 : str
        Hex SHA-256 of the file's bytes.
    tempo : float
        Global tempo in BPM.
    meter : int
        Beats per bar, 3 or 4.
    beats : np.ndarray [shape=(B,)]
        Beat times in seconds.
    beat_in_bar : np.ndarray [shape=(B,), dtype=int]
        1..meter for each beat, 1 = downbeat.
    bars : np.ndarray [shape=(K,)]
        Downbeat times in seconds.
    onset_envelope : np.ndarray [shape=(T,)]
        Onset strength (mean positive log-mel flux); frame t is at t / onset_rate seconds.
    onset_rate : float
        Frames per second of `onset_envelope` and `cqt_db`.
    cqt_db : np.ndarray [shape=(n_bins, T), dtype=float32]
        Constant-Q magnitude in dB (max 0), bins from `cqt_fmin` up in semitones, hop `hop_length`.
    cqt_fmin : float
        Frequency of the lowest CQT bin in Hz (C1).
    hop_length : int
        Samples between frames at `sample_rate`.
    segments : np.ndarray [shape=(S, 2)]
        Music segments (phrases), start and end in seconds, contiguous, covering [0, duration].
        Inner boundaries fall on downbeats (tracked ones, or the bar grid continued at the bar
        period over an untracked intro or fade-out). 4 to 16 bars each, except a short song's ends.
    segment_energy : np.ndarray [shape=(S,)]
        Excitement of each segment in [0, 1] across the song (see `structure.segment_energy`).
    timings : dict[str, float]
        Seconds spent per stage.
    beats_source : str
        Where the beats came from: "tracked", or what the user gave (`GivenBeats.source`).
    warnings : list of str
        What analysed but looks wrong (a song file cut short), one sentence each, for the user.
    """

    path: str
    duration: float
    sample_rate: int
    sha256: str
    tempo: float
    meter: int
    beats: np.ndarray
    beat_in_bar: np.ndarray
    bars: np.ndarray
    onset_envelope: np.ndarray
    onset_rate: float
    cqt_db: np.ndarray
    cqt_fmin: float
    hop_length: int
    segments: np.ndarray
    segment_energy: np.ndarray
    timings: dict[str, float] = field(default_factory=dict)
    beats_source: str = "tracked"
    warnings: list[str] = field(default_factory=list)

    def rhythm_feature(
        self, start: float, end: float, rate: float, *, kind: str = "beats", smoothing: float = 0.05, normalize: bool = False
    ) -> np.ndarray:
        """The music rhythm feature of a time span, sampled at `rate` Hz.

        Sample k is the feature at time ``start + k / rate``, for k in 0..N-1 with
        ``N = round((end - start) * rate)``.

        kind="beats" (default): a train of unit Gaussians of standard deviation `smoothing` seconds,
        one centred on every tracked beat (beats just outside the span contribute their tails). It is
        built exactly like the motion rhythm feature (keyframes as a smoothed impulse train), so the
        normalized correlation of the two compares like with like.

        kind="onset": the onset envelope, smoothed by a Gaussian of `smoothing` seconds, linearly
        interpolated at the sample times and divided by the envelope's standard deviation over the
        whole song (so values are comparable between segments of one song).

        Parameters
        ----------
        start, end : float
            Span in seconds, 0 <= start < end.
        rate : float
            Samples per second (the motion frame rate it will be matched against).
        kind : {"beats", "onset"}
        smoothing : float
            Gaussian standard deviation in seconds (> 0).
        normalize : bool
            If True, subtract the mean and divide by the L2 norm (a flat feature stays all zeros).

        Returns
        -------
        np.ndarray [shape=(N,)]
        """
        if not (end > start >= 0) or rate <= 0 or smoothing <= 0:
            raise AnalysisError(
                f"{self.path}: rhythm_feature needs 0 <= start < end, rate > 0 and smoothing > 0, "
                f"got start={start}, end={end}, rate={rate}, smoothing={smoothing}"
            )
        times = start + np.arange(int(round((end - start) * rate))) / rate
        if kind == "beats":
            near = self.beats[(self.beats > start - 4 * smoothing) & (self.beats < end + 4 * smoothing)]
            feature = np.exp(-0.5 * ((times[:, None] - near[None, :]) / smoothing) ** 2).sum(axis=1)
        elif kind == "onset":
            feature = self._smoothed_onset(smoothing)(times)
        else:
            raise AnalysisError(f"{self.path}: rhythm_feature kind must be 'beats' or 'onset', got {kind!r}")
        if normalize:
            feature = feature - feature.mean()
            norm = np.linalg.norm(feature)
            feature = feature / norm if norm > 0 else feature
        return feature

    def _smoothed_onset(self, smoothing: float) -> Callable[[np.ndarray], np.ndarray]:
        from scipy.ndimage import gaussian_filter1d

        smoothed = gaussian_filter1d(self.onset_envelope, sigma=smoothing * self.onset_rate, mode="nearest")
        smoothed = smoothed / (self.onset_envelope.std() + 1e-12)
        frame_times = np.arange(len(smoothed)) / self.onset_rate
        return lambda t: np.interp(t, frame_times, smoothed)

    def to_dict(self) -> dict:
        """A JSON-ready summary (no frame curves): tempo, meter, beats, bars, segments with energy."""
        return {
            "path": self.path,
            "sha256": self.sha256,
            "duration": round(self.duration, 4),
            "sample_rate": self.sample_rate,
            "tempo": round(self.tempo, 3),
            "meter": self.meter,
            "beats_source": self.beats_source,
            "beats": [round(float(t), 4) for t in self.beats],
            "beat_in_bar": [int(b) for b in self.beat_in_bar],
            "bars": [round(float(t), 4) for t in self.bars],
            "segments": [
                {"start": round(float(a), 4), "end": round(float(b), 4), "energy": round(float(e), 4)}
                for (a, b), e in zip(self.segments, self.segment_energy)
            ],
            "onset_rate": self.onset_rate,
            "cqt": {"hop_length": self.hop_length, "fmin": self.cqt_fmin, "n_bins": int(self.cqt_db.shape[0]),
                    "bins_per_octave": CQT_BINS_PER_OCTAVE},
            "timings": {k: round(v, 4) for k, v in self.timings.items()},
            "warnings": list(self.warnings),
        }

    def to_json(self, *, indent: int | None = None) -> str:
        """`to_dict()` as a JSON string."""
        return json.dumps(self.to_dict(), indent=indent)


def analyse_music(path: str | os.PathLike, *, sr: int = 22050, progress: Progress | None = None,
                  given_beats: GivenBeats | None = None) -> MusicAnalysis:
    """Analyse a song file.

    Parameters
    ----------
    path : str or PathLike
        wav, flac, ogg or mp3.
    sr : int
        Analysis sample rate in Hz.
    progress : callable(stage: str, fraction_done: float), optional
        Called after each stage.
    given_beats : GivenBeats, optional
        Beats the user gave (`given_beats.read_beat_file` or `tempo_grid`), used instead of the
        tracker's.

    Returns
    -------
    MusicAnalysis

    Raises
    ------
    AnalysisError
        Unreadable file, silent audio, a song shorter than 8 s or than two bars, no steady beat, or
        given beats past the song's end.
    """
    warm_up()  # before any librosa kernel runs: parallel first compilations corrupt numba's cache
    path = os.fspath(path)
    clock = _StageClock(progress, n_stages=6)
    audio = load_audio(path, sr=sr)
    clock.done("decode")
    try:
        music = analyse_samples(audio.samples, sr, name=path, sha256=audio.sha256, clock=clock, given_beats=given_beats)
    except AnalysisError as exc:
        if not audio.warnings:
            raise
        # "too short" or "no beat" of a file cut off: say that the file is cut off, the real cause
        raise AnalysisError(f"{exc}; {' '.join(w.removeprefix(path + ': ') for w in audio.warnings)}") from None
    music.warnings.extend(audio.warnings)
    return music


def analyse_samples(y: np.ndarray, sr: int, *, name: str = "<samples>", sha256: str = "",
                    progress: Progress | None = None, given_beats: GivenBeats | None = None,
                    clock: "_StageClock | None" = None) -> MusicAnalysis:
    """Analyse decoded mono samples (shape (N,), at `sr` Hz); `analyse_music` without the file.

    ``name`` stands for the path in messages and in the result. Callers other than `analyse_music`
    run `warm_up` first when other processes may be compiling librosa's kernels at the same time.
    """
    import librosa

    clock = clock or _StageClock(progress, n_stages=6)
    duration = len(y) / sr
    _check_playable(name, y, duration)

    hop = beat_tracking.HOP_LENGTH
    power = beat_tracking.power_spectrogram(y, hop_length=hop)  # one STFT for every onset band
    envelope = beat_tracking.onset_envelope(y, sr, hop_length=hop, power=power)
    bass = beat_tracking.low_band_onsets(y, sr, hop_length=hop, power=power)
    if given_beats is None:
        beat_envelope = beat_tracking.beat_envelope(y, sr, hop_length=hop, power=power)
        drum_bands = beat_tracking.drum_band_onsets(y, sr, hop_length=hop, power=power)
    del power  # ~50 MB for a five-minute song; the CQT comes next
    clock.done("onsets")

    if given_beats is None:
        tempo, beat_frames = beat_tracking.track_beats(beat_envelope, sr, hop_length=hop, drum_bands=drum_bands)
        beats_source = "tracked"
    else:
        given_beats = _lay_given(given_beats, name, duration, envelope, sr / hop)
        tempo = 60.0 / float(np.median(np.diff(given_beats.times)))
        beat_frames = np.round(given_beats.times * sr / hop).astype(int)
        beats_source = given_beats.source
    clock.done("beats")

    cqt_db, chroma = _constant_q(y, sr, hop)
    clock.done("cqt")

    n_frames = min(len(envelope), cqt_db.shape[1])
    rms = librosa.feature.rms(y=y, hop_length=hop)[0]
    if given_beats is None:
        beat_frames, n_frames = _usable_beats(name, beat_frames, tempo, n_frames)
        meter, beat_in_bar = beat_tracking.estimate_bars(beat_frames, bass, chroma, librosa.amplitude_to_db(rms))
        beats = beat_frames * hop / sr
    else:
        beat_frames = np.minimum(beat_frames, n_frames - 1)  # the last frame may end a few ms early
        beats = given_beats.times
        if given_beats.beat_in_bar is not None:
            beat_in_bar = given_beats.beat_in_bar
            meter = int(beat_in_bar.max())
        else:
            meter, beat_in_bar = beat_tracking.estimate_bars(beat_frames, bass, chroma, librosa.amplitude_to_db(rms))
    bar_frames = beat_frames[beat_in_bar == 1]
    if len(bar_frames) < MIN_SONG_BARS:
        raise AnalysisError(
            f"{name}: only {len(bar_frames)} bar(s) found at {tempo:.0f} BPM; at least {MIN_SONG_BARS} bars "
            f"are needed to cut the song into phrases"
        )
    clock.done("bars")

    segments, energy = _phrases(y, sr, hop, cqt_db, chroma, envelope, bar_frames, n_frames, duration)
    clock.done("segments")
    return MusicAnalysis(
        path=name, duration=duration, sample_rate=sr, sha256=sha256, tempo=float(tempo), meter=meter,
        beats=beats, beat_in_bar=beat_in_bar, bars=beats[beat_in_bar == 1], onset_envelope=envelope,
        onset_rate=sr / hop, cqt_db=cqt_db, cqt_fmin=CQT_FMIN_HZ, hop_length=hop, segments=segments,
        segment_energy=energy, timings=clock.timings, beats_source=beats_source,
    )


def _lay_given(given: GivenBeats, name: str, duration: float, envelope: np.ndarray, frame_rate: float) -> GivenBeats:
    """The given beats checked against the song (a tempo grid laid over it first)."""
    if given.bpm > 0:
        given = lay_grid(given, duration, envelope, frame_rate)
    check_within(given, duration, name)
    if len(given.times) < 3 * MIN_SONG_BARS:
        raise AnalysisError(f"{name}: {given.source} gives {len(given.times)} beats; at least "
                            f"{3 * MIN_SONG_BARS} are needed to find {MIN_SONG_BARS} bars")
    return given


_warm = {"done": False}
WARM_UP_SR = 22050


def warm_up() -> None:
    """Compile or load librosa's numba kernels in this process, one process at a time.

    Analyses 16 s of a synthetic kick, snare and hi-hat loop at 120 BPM under the compile lock
    (`numba_guard.compile_lock`): that runs every kernel the real analysis uses, while any other
    process waits. Once the cache is written, later processes hold the lock only for the ~0.3 s
    it takes to load it. Once per process.
    """
    if _warm["done"]:
        return
    with compile_lock():
        try:
            analyse_samples(_drum_loop(WARM_UP_SR), WARM_UP_SR, name="<warm-up drum loop>")
        except AnalysisError:
            pass  # a loop has no phrases to find; the kernels ran all the same
    _warm["done"] = True


def _drum_loop(sr: int) -> np.ndarray:
    """16 s of kick, snare and hi-hat at 120 BPM, shape (16 * sr,)."""
    rng = np.random.default_rng(0)
    y = np.zeros(16 * sr)
    for i, start in enumerate(np.arange(0.1, 15.5, 0.5)):
        at = int(start * sr)
        t = np.arange(int(0.12 * sr)) / sr
        hit = np.sin(2 * np.pi * 60 * t) if i % 2 == 0 else rng.standard_normal(len(t)) * 0.5
        y[at:at + len(t)] += hit * np.exp(-t / 0.04)
        hat = int((start + 0.25) * sr)
        y[hat:hat + 800] += 0.2 * rng.standard_normal(800) * np.exp(-np.arange(800) / 130.0)
    return (0.5 * y / np.abs(y).max()).astype(np.float32)


class _StageClock:
    """Times each stage and reports progress."""

    def __init__(self, progress: Progress | None, n_stages: int):
        self.progress, self.n_stages = progress, n_stages
        self.timings: dict[str, float] = {}
        self._last = time.perf_counter()

    def done(self, stage: str) -> None:
        now = time.perf_counter()
        self.timings[stage] = now - self._last
        self._last = now
        if self.progress is not None:
            self.progress(stage, len(self.timings) / self.n_stages)


def _check_playable(path: str, y: np.ndarray, duration: float) -> None:
    if duration < MIN_SECONDS:
        raise AnalysisError(
            f"{path}: the song is {duration:.2f} s long; at least {MIN_SECONDS:.0f} s (two bars or more) "
            f"are needed to find beats and phrases"
        )
    rms = float(np.sqrt(np.mean(np.square(y, dtype=np.float64))))
    if rms < SILENCE_RMS:
        level = 20 * np.log10(max(rms, 1e-12))
        raise AnalysisError(
            f"{path}: the audio is silent (RMS level {level:.0f} dBFS, below {20 * np.log10(SILENCE_RMS):.0f} dBFS); "
            f"is it the right file, or was it exported muted?"
        )


def _usable_beats(path: str, beat_frames: np.ndarray, tempo: float, n_frames: int) -> tuple[np.ndarray, int]:
    beat_frames = beat_frames[(beat_frames >= 0) & (beat_frames < n_frames)]
    if tempo <= 0 or len(beat_frames) < 3 * MIN_SONG_BARS:
        raise AnalysisError(
            f"{path}: no steady beat found ({len(beat_frames)} beats, tempo {tempo:.0f} BPM); the analysis "
            f"needs music with a pulse, at least {MIN_SONG_BARS} bars long"
        )
    return beat_frames, n_frames


def _constant_q(y: np.ndarray, sr: int, hop: int) -> tuple[np.ndarray, np.ndarray]:
    """CQT in dB (n_bins, T) float32 and its chroma (12, T)."""
    import librosa

    magnitude = np.abs(librosa.cqt(y, sr=sr, hop_length=hop, fmin=CQT_FMIN_HZ, n_bins=CQT_BINS,
                                   bins_per_octave=CQT_BINS_PER_OCTAVE))
    chroma = librosa.feature.chroma_cqt(C=magnitude, sr=sr, hop_length=hop, bins_per_octave=CQT_BINS_PER_OCTAVE)
    cqt_db = librosa.amplitude_to_db(magnitude, ref=np.max).astype(np.float32)
    return cqt_db, chroma


def _phrases(y, sr, hop, cqt_db, chroma, envelope, bar_frames, n_frames, duration) -> tuple[np.ndarray, np.ndarray]:
    """Segments (S, 2) in seconds and their excitement (S,)."""
    import librosa

    bar_frames = structure.extend_bar_grid(bar_frames, n_frames)
    frame_bounds = np.concatenate([bar_frames, [n_frames]])
    features = structure.bar_features(cqt_db[:, :n_frames], chroma[:, :n_frames], frame_bounds)
    starts = structure.pick_boundaries(structure.novelty(features))
    start_times = bar_frames[starts] * hop / sr
    start_times[0] = 0.0
    segments = np.stack([start_times, np.concatenate([start_times[1:], [duration]])], axis=1)

    rms = librosa.feature.rms(y=y, hop_length=hop)[0]
    n = min(len(rms), len(envelope))
    onset_frames = librosa.onset.onset_detect(onset_envelope=envelope, sr=sr, hop_length=hop)
    density = np.zeros(n)
    density[onset_frames[onset_frames < n]] = sr / hop  # mean over a span = onsets per second
    times = np.arange(n) * hop / sr
    energy = structure.segment_energy(segments, times, rms[:n], density, envelope[:n])
    return segments, energy


def main() -> int:
    """``python -m offline_tools.music_analysis``: compile and cache librosa's kernels once (setup)."""
    import sys

    from offline_tools.numba_guard import lock_path

    warm_up()
    print(f"librosa's numba kernels are compiled and cached (lock {lock_path()})", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
