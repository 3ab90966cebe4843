"""Onset envelope, tempo, beats and downbeats of a song.

The tracker is librosa's (Ellis 2007: onset envelope, tempo from the prior-weighted tempogram,
beats by dynamic programming at that tempo), and departs from it in one place only, on strong
evidence: the metrical level.

* onset envelope: positive log-mel spectral flux pooled over 128 mel bands (librosa's
  `onset_strength`; the median over bands, as librosa's `beat_track` takes it, unless the fit says
  the mean), hop 512 at 22050 Hz (43 frames/s);
* tempo: librosa's estimate (`librosa.feature.tempo`, log-normal prior at 120 BPM);
* beats: librosa's DP (`librosa.beat.beat_track`) at the chosen tempo, so the beats are placed the
  way librosa places them (an earlier 4x-upsampled, tighter DP placed them worse on unseen clips);
* metrical level: the tempogram and its prior cannot tell a fast song's beat from its half time, or
  a slow song's beat from its eighth notes. Drums can: in most popular music the kick and the snare
  take turns beat by beat (kick on 1 and 3, snare on the backbeat 2 and 4), so the level whose beats
  alternate between a kick-band and a snare-band accent is the one people tap. The half and double
  tempo are tracked too, and one of them replaces librosa's level only when its alternation is above
  a threshold and a margin above that of librosa's level (`choose_metrical_level`; the half and the
  double have their own). Music with no drums shows none at any level and keeps librosa's.

Every band, threshold and the DP's tightness (`TrackerSettings`) is fitted by
`bench/bench_beats.py`, by leave-one-genre-out cross-validation over the annotated shared GTZAN
clips; the defaults below are the same procedure's choice on all the annotated shared music, and
the figures to quote are the bench's left-out-fold scores.

Downbeats: the meter (3 or 4) and the bar phase come from per-beat cues that rise at bar starts
(bass onsets and harmonic change); see `estimate_bars`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

HOP_LENGTH = 512
N_FFT = 2048  # librosa onset strength's frame: 93 ms at 22050 Hz
AGGREGATES = {"mean": np.mean, "median": np.median}


@dataclass(frozen=True)
class TrackerSettings:
    """The tracker's fitted choices (bench/bench_beats.py fits them; the defaults are its choice).

    Attributes
    ----------
    aggregate : {"median", "mean"}
        How `beat_envelope` pools the mel bands' flux (librosa's beat tracker: median).
    kick_band_hz : tuple of float
        Band of the kick drum's onsets (fundamentals at 40-120 Hz; a band reaching the bass guitar
        blurs the kick pattern).
    snare_band_hz : tuple of float
        Band of the snare's crack and claps, below the hi-hats (off-beat hats alternate with a
        four-on-the-floor kick just like a backbeat would).
    double_min, half_min : float
        Backbeat alternation (`backbeat_alternation`, about 1 for a plain rock beat, mostly within
        +-0.2 without drums) the double (half) tempo must show to replace librosa's level.
    double_margin, half_margin : float
        Its lead over the alternation at librosa's level.
    level_range_bpm : tuple of float
        Levels the drums may move the beat to.
    tightness : float
        librosa's DP tightness (its default is 100).
    """

    aggregate: str = "median"
    kick_band_hz: tuple[float, float] = (30.0, 150.0)
    snare_band_hz: tuple[float, float] = (500.0, 2000.0)
    double_min: float = 0.4
    double_margin: float = 0.4
    half_min: float = 0.6
    half_margin: float = 0.4
    level_range_bpm: tuple[float, float] = (60.0, 320.0)
    tightness: float = 150.0


# The defaults are bench/bench_beats.py's fit on all the annotated shared music (its last lines say
# whether they still match).
DEFAULT_SETTINGS = TrackerSettings()
ALTERNATION_WINDOW = 16  # beats (four bars of 4/4) over which the drums' alternation is measured


@dataclass(frozen=True)
class BeatGrid:
    """Beats and bars of a song.

    Attributes
    ----------
    tempo : float
        Global tempo in BPM.
    beat_frames : np.ndarray [shape=(B,), dtype=int]
        Beats as onset-envelope frames.
    beats : np.ndarray [shape=(B,)]
        Beat times in seconds.
    beat_in_bar : np.ndarray [shape=(B,), dtype=int]
        Position of each beat in its bar, 1..meter (1 = downbeat).
    meter : int
        Beats per bar (3 or 4).
    """

    tempo: float
    beat_frames: np.ndarray
    beats: np.ndarray
    beat_in_bar: np.ndarray
    meter: int

    @property
    def bars(self) -> np.ndarray:
        """Downbeat times in seconds, shape (bars,)."""
        return self.beats[self.beat_in_bar == 1]


def power_spectrogram(y: np.ndarray, *, hop_length: int = HOP_LENGTH) -> np.ndarray:
    """|STFT|^2 as librosa's onset strength takes it (2048-sample centred Hann frames), shape (1025, T).

    The onset envelopes below each take it as ``power``, so a song's analysis runs one STFT for all.
    """
    import librosa

    return np.abs(librosa.stft(y, n_fft=N_FFT, hop_length=hop_length)) ** 2


def _mel_onsets(y: np.ndarray, sr: int, hop_length: int, power: np.ndarray | None, *,
                n_mels: int = 128, fmin: float = 0.0, fmax: float | None = None, aggregate: str = "mean") -> np.ndarray:
    """librosa's onset strength (positive log-mel flux, mean or median over bands) of one band, shape (T,)."""
    import librosa

    if power is None:
        power = power_spectrogram(y, hop_length=hop_length)
    mel = librosa.feature.melspectrogram(S=power, sr=sr, n_mels=n_mels, fmin=fmin,
                                         fmax=None if fmax is None else min(fmax, sr / 2))
    return librosa.onset.onset_strength(S=librosa.power_to_db(mel), sr=sr, n_fft=N_FFT, hop_length=hop_length,
                                        aggregate=AGGREGATES[aggregate]).astype(np.float64)


def onset_envelope(y: np.ndarray, sr: int, *, hop_length: int = HOP_LENGTH,
                   power: np.ndarray | None = None) -> np.ndarray:
    """Onset strength: mean positive log-mel flux, shape (T,), frame t at t*hop_length/sr s.

    The same curve as librosa's default `onset_strength(y=y, sr=sr)`. ``power``: the song's
    `power_spectrogram`, when the caller has it already.
    """
    return _mel_onsets(y, sr, hop_length, power)


def beat_envelope(y: np.ndarray, sr: int, *, hop_length: int = HOP_LENGTH, power: np.ndarray | None = None,
                  settings: TrackerSettings = DEFAULT_SETTINGS) -> np.ndarray:
    """The onset strength the tempo and the beats are found on, shape (T,).

    With ``settings.aggregate == "median"`` it is librosa's `beat_track` default (the median over
    mel bands ignores a flux that only a few bands show); with "mean", `onset_envelope`.
    """
    return _mel_onsets(y, sr, hop_length, power, aggregate=settings.aggregate)


def low_band_onsets(y: np.ndarray, sr: int, *, hop_length: int = HOP_LENGTH,
                    power: np.ndarray | None = None) -> np.ndarray:
    """Onset strength below 300 Hz (kick drum, bass notes), shape (T,).

    From a short-time spectrum (93 ms window), not the CQT: the CQT's low bins integrate half a
    second, which smears a kick over the neighbouring beats and shifts the bar phase.
    """
    return _mel_onsets(y, sr, hop_length, power, n_mels=16, fmax=300.0)


def band_onsets(y: np.ndarray, sr: int, band_hz: tuple[float, float], *, hop_length: int = HOP_LENGTH,
                power: np.ndarray | None = None) -> np.ndarray:
    """Onset strength of one frequency band, shape (T,): 8 mel bands below 400 Hz, else 24."""
    low, high = band_hz
    return _mel_onsets(y, sr, hop_length, power, n_mels=8 if high <= 400.0 else 24, fmin=low, fmax=high)


def drum_band_onsets(y: np.ndarray, sr: int, *, hop_length: int = HOP_LENGTH, power: np.ndarray | None = None,
                     settings: TrackerSettings = DEFAULT_SETTINGS) -> tuple[np.ndarray, np.ndarray]:
    """Onset strength of the kick band and of the snare band (`settings`), each shape (T,)."""
    if power is None:
        power = power_spectrogram(y, hop_length=hop_length)
    return (band_onsets(y, sr, settings.kick_band_hz, hop_length=hop_length, power=power),
            band_onsets(y, sr, settings.snare_band_hz, hop_length=hop_length, power=power))


def backbeat_alternation(beat_frames: np.ndarray, kick: np.ndarray, snare: np.ndarray) -> float:
    """How much the beats alternate between kick and snare accents: > 0 when they do.

    Parameters
    ----------
    beat_frames : np.ndarray [shape=(B,), dtype=int]
    kick, snare : np.ndarray [shape=(T,)]
        Band onset strengths (`drum_band_onsets`).

    Returns
    -------
    float
        minus the product of the even-minus-odd beat contrasts of the two bands (each z-scored over
        the beats), averaged over windows of ALTERNATION_WINDOW beats: positive when the kick is
        strong on one set of beats and the snare on the other, near 0 when either band is the same on
        every beat, negative when both peak together. 0.0 for fewer than 8 beats.
    """
    if len(beat_frames) < 8:
        return 0.0
    z = []
    for band in (kick, snare):
        frames = np.clip(beat_frames, 0, len(band) - 1)
        # the band's flux peaks within a frame of the beat the DP put on the full-band onset
        per_beat = np.maximum(np.maximum(band[np.maximum(frames - 1, 0)], band[frames]), band[np.minimum(frames + 1, len(band) - 1)])
        z.append(_zscore(per_beat))
    # Over a whole song the DP may slip or add a beat (a break, a fill), which swaps which beats are
    # even; the product of the two contrasts does not care which, so it is taken per window of
    # ALTERNATION_WINDOW beats (half overlapping) and averaged, and a swap costs one window.
    width = min(ALTERNATION_WINDOW, len(beat_frames) - len(beat_frames) % 2)
    products = []
    for start in range(0, len(beat_frames) - width + 1, width // 2):
        kick_z, snare_z = z[0][start:start + width], z[1][start:start + width]
        products.append(-(kick_z[0::2].mean() - kick_z[1::2].mean()) * (snare_z[0::2].mean() - snare_z[1::2].mean()))
    return float(np.mean(products))


def librosa_tempo(envelope: np.ndarray, frame_rate: float) -> float:
    """librosa's global tempo estimate (BPM) of `envelope` (shape (T,)); 0.0 for a flat envelope."""
    import librosa

    if len(envelope) < 4 or not np.any(envelope - envelope.mean()):
        return 0.0
    tempo = librosa.feature.tempo(onset_envelope=envelope, sr=frame_rate, hop_length=1)
    return float(np.atleast_1d(tempo)[0])


def place_beats(envelope: np.ndarray, frame_rate: float, tempo: float, *,
                tightness: float = DEFAULT_SETTINGS.tightness) -> np.ndarray:
    """Beat frames (shape (B,), int, increasing) of `envelope` (shape (T,)) at `tempo` BPM.

    librosa's dynamic program (Ellis 2007), exactly as `librosa.beat.beat_track` runs it.
    """
    import librosa

    if tempo <= 0 or not np.any(envelope):
        return np.zeros(0, dtype=int)
    # librosa only uses sr / hop_length (the frame rate)
    _, frames = librosa.beat.beat_track(onset_envelope=envelope, sr=frame_rate, hop_length=1, bpm=tempo,
                                        tightness=tightness, units="frames")
    return np.asarray(frames, dtype=int)


LEVELS = (1.0, 0.5, 2.0)  # librosa's tempo, its half, its double


def choose_metrical_level(tempo: float, alternations: np.ndarray, settings: TrackerSettings = DEFAULT_SETTINGS) -> int:
    """Index into LEVELS of the level to keep, given each level's backbeat alternation.

    Parameters
    ----------
    tempo : float
        librosa's tempo in BPM (LEVELS[0]).
    alternations : np.ndarray [shape=(3,)]
        `backbeat_alternation` of the beats at each of LEVELS.

    Returns
    -------
    int
        0 (librosa's level) unless the half or the double tempo lies within ``level_range_bpm`` and
        its alternation is above its ``*_min`` and ``*_margin`` above librosa's level's; then the one
        of those two with the higher alternation.
    """
    low, high = settings.level_range_bpm
    first = alternations[0]
    best, best_score = 0, -np.inf
    for index, minimum, margin in ((1, settings.half_min, settings.half_margin),
                                   (2, settings.double_min, settings.double_margin)):
        score = alternations[index]
        if low <= tempo * LEVELS[index] <= high and score > minimum and score > first + margin and score > best_score:
            best, best_score = index, score
    return best


def track_beats(
    envelope: np.ndarray,
    sr: int,
    *,
    hop_length: int = HOP_LENGTH,
    drum_bands: tuple[np.ndarray, np.ndarray] | None = None,
    settings: TrackerSettings = DEFAULT_SETTINGS,
) -> tuple[float, np.ndarray]:
    """Tempo (BPM, `beat_rate` of the beats) and beat frames (shape (B,), int) from an onset envelope (shape (T,)).

    With `drum_bands` (kick and snare onsets from `drum_band_onsets`, each shape (T,)), the
    metrical level is chosen by `choose_metrical_level`; without, librosa's level stands.
    """
    frame_rate = sr / hop_length
    tempo = librosa_tempo(envelope, frame_rate)
    if tempo <= 0:
        return 0.0, np.zeros(0, dtype=int)
    if drum_bands is None:
        frames = place_beats(envelope, frame_rate, tempo, tightness=settings.tightness)
        return beat_rate(frames, frame_rate, tempo), frames
    frames = [place_beats(envelope, frame_rate, tempo * level, tightness=settings.tightness) for level in LEVELS]
    chosen = choose_metrical_level(tempo, np.array([backbeat_alternation(f, *drum_bands) for f in frames]), settings)
    return beat_rate(frames[chosen], frame_rate, tempo * LEVELS[chosen]), frames[chosen]


def beat_rate(beat_frames: np.ndarray, frame_rate: float, fallback: float) -> float:
    """The tempo (BPM) the placed beats keep: 60 / the least-squares slope of beat time over index.

    librosa's tempo estimate snaps to whole frame lags (117.5 or 123.0 BPM, never 120); the DP's
    beats follow the onsets between whole frames, so their mean period is the finer figure.
    `fallback` for fewer than 8 beats.
    """
    if len(beat_frames) < 8:
        return fallback
    slope = np.polyfit(np.arange(len(beat_frames)), beat_frames / frame_rate, 1)[0]
    return float(60.0 / slope) if slope > 0 else fallback


def estimate_bars(
    beat_frames: np.ndarray, bass_envelope: np.ndarray, chroma: np.ndarray, loudness: np.ndarray
) -> tuple[int, np.ndarray]:
    """Meter and beat-in-bar numbers from per-beat downbeat cues.

    Parameters
    ----------
    beat_frames : np.ndarray [shape=(B,), dtype=int]
    bass_envelope : np.ndarray [shape=(T,)]
        Onset strength of the low band (kick drum, bass notes land on bar starts).
    chroma : np.ndarray [shape=(12, T)]
        Chroma; chords tend to change on the downbeat.
    loudness : np.ndarray [shape=(T,)]
        Level in dB (RMS); accents fall on the downbeat.

    Returns
    -------
    meter : int
        3 or 4. 4 unless triple grouping is clearly stronger, since 4/4 is far more common.
    beat_in_bar : np.ndarray [shape=(B,), dtype=int]
        1..meter, 1 on the estimated downbeats.
    """
    cue = _downbeat_cue(beat_frames, bass_envelope, chroma, loudness)
    best = {}
    for meter in (3, 4):
        best[meter] = _best_phase(cue, meter)
    # Triple meter must win clearly: the contrast of a wrong grouping is noisy on short clips.
    meter = 3 if best[3][1] > 1.25 * best[4][1] and best[3][1] > 0 else 4
    phase = best[meter][0]
    beat_in_bar = ((np.arange(len(beat_frames)) - phase) % meter) + 1
    return meter, beat_in_bar.astype(int)


def _downbeat_cue(beat_frames: np.ndarray, bass_envelope: np.ndarray, chroma: np.ndarray, loudness: np.ndarray) -> np.ndarray:
    """Per-beat evidence for a bar start: z-scored bass onset + chroma change + accent level."""
    if len(beat_frames) == 0:
        return np.zeros(0)
    frames = np.clip(beat_frames, 0, len(bass_envelope) - 1)
    bass = np.array([bass_envelope[max(f - 2, 0) : f + 3].max() for f in frames])
    accent = np.array([loudness[max(f - 1, 0) : f + 4].max() for f in np.clip(frames, 0, len(loudness) - 1)])
    bounds = np.concatenate([frames, [chroma.shape[1]]])
    beat_chroma = np.stack(
        [chroma[:, a:b].mean(axis=1) if b > a else chroma[:, min(a, chroma.shape[1] - 1)] for a, b in zip(bounds[:-1], bounds[1:])],
        axis=1,
    )
    beat_chroma /= np.linalg.norm(beat_chroma, axis=0, keepdims=True) + 1e-9
    change = np.concatenate([[0.0], 1.0 - np.sum(beat_chroma[:, 1:] * beat_chroma[:, :-1], axis=0)])
    return _zscore(bass) + _zscore(change) + _zscore(accent)


def _best_phase(cue: np.ndarray, meter: int) -> tuple[int, float]:
    """Phase whose beats stand out most from the others, and that contrast (in cue units)."""
    if len(cue) < 2 * meter:
        return 0, 0.0
    index = np.arange(len(cue))
    contrasts = [cue[index % meter == p].mean() - cue[index % meter != p].mean() for p in range(meter)]
    phase = int(np.argmax(contrasts))
    return phase, float(contrasts[phase])


def _zscore(x: np.ndarray) -> np.ndarray:
    spread = x.std()
    return (x - x.mean()) / spread if spread > 0 else np.zeros_like(x, dtype=np.float64)
