"""Onset envelope, tempo, beats and downbeats of a song.

The tracker is librosa's dynamic-programming beat tracker (Ellis 2007) fed with a better tempo:

* onset envelope: positive log-mel spectral flux averaged over 128 mel bands (librosa's
  `onset_strength`), hop 512 at 22050 Hz (43 frames/s);
* tempo: the autocorrelation of the whole envelope, weighted by a log-normal prior centred on
  120 BPM with a one-octave spread (people tap near 120 BPM), with the peak lag refined by parabolic
  interpolation. librosa's own estimate snaps to whole lags, which at 43 frames/s is 3-5 % apart above
  120 BPM; a beat grid that far off drifts off the beat within a few bars;
* beats: librosa's DP (`librosa.beat.beat_track`) with that tempo, on the envelope interpolated to
  4x the frame rate (librosa rounds the period to whole frames, which would undo the sub-frame tempo);
* metrical level: the autocorrelation and the prior cannot tell a fast song's beat from its half
  time, or a slow song's beat from its eighth notes. Drums can: in most popular music the kick and
  the snare take turns beat by beat (kick on 1 and 3, snare on the backbeat 2 and 4), so the level
  whose beats alternate between a kick-band and a snare-band accent is the one people tap. The half and
  double tempo are tracked too, and one of them replaces the first choice only when it shows that
  alternation clearly and the first choice does not (`choose_metrical_level`). Music with no drums
  shows none at any level and keeps the first choice.

Measured on the 30 annotated GTZAN clips (bench/bench_beats.py): mean F 0.882 against librosa's
0.812 (the backbeat level choice alone: 0.839 -> 0.882). The other choices tried (superflux-style
median aggregation, multi-band flux, HPSS percussive flux, a comb filter over tempo harmonics, a
learned octave rule) did not beat this on the held-back half.

Downbeats: the meter (3 or 4) and the bar phase come from per-beat cues that rise at bar starts
(bass onsets and harmonic change); see `estimate_bars`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

HOP_LENGTH = 512
N_FFT = 2048  # librosa onset strength's frame: 93 ms at 22050 Hz
TEMPO_PRIOR_BPM = 120.0
TEMPO_PRIOR_OCTAVES = 1.0
MIN_BPM, MAX_BPM = 50.0, 320.0  # below 50 BPM a dancer feels the half bar, not the beat
# librosa's DP rounds the beat period to whole frames: at 43 frames/s that is up to 2-3 % off at
# 100-170 BPM, so a sub-frame tempo would be thrown away. The DP runs on the envelope interpolated
# to DP_UPSAMPLE times the frame rate, where the rounding costs at most 0.5 %.
DP_UPSAMPLE = 4
# Penalty on log(interval / period)^2. On the coarse grid the 1-frame quantisation itself held the
# beats to the period; on the 4x grid a 1-frame step is only 1 %, so the penalty must do that work.
TIGHTNESS = 800.0
# Kick drum fundamentals sit at 40-120 Hz; stopping at 150 Hz keeps most bass-guitar notes out (with
# the band taken up to 300 Hz the bass line blurs the kick pattern and the cue stops working).
KICK_BAND_HZ = (30.0, 150.0)
# The snare's crack (and claps), below the hi-hats: dance music's off-beat hats above ~5 kHz would
# otherwise alternate with a four-on-the-floor kick just like a backbeat, and double its tempo
# (a kick-and-hat house loop at 100-118 BPM read as 200-236 with a 2-8 kHz band; GTZAN F is the same
# 0.882 with either band).
SNARE_BAND_HZ = (1000.0, 4000.0)
# Alternation a level must show to replace the first choice (product of two z-score contrasts: about
# 1 for a plain rock beat, mostly within +-0.2 and as often negative for music without drums), and
# its lead over the first choice.
BACKBEAT_MIN = 0.2
BACKBEAT_MARGIN = 0.15
# Levels the drums may move the beat to. Below 60 BPM listeners tap the faster pulse; above 240 BPM
# (four taps a second) the slower one, whatever the drums do.
LEVEL_RANGE_BPM = (60.0, 240.0)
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
                n_mels: int = 128, fmin: float = 0.0, fmax: float | None = None) -> np.ndarray:
    """librosa's onset strength (positive log-mel flux, mean over bands) of one band, shape (T,)."""
    import librosa

    if power is None:
        power = power_spectrogram(y, hop_length=hop_length)
    mel = librosa.feature.melspectrogram(S=power, sr=sr, n_mels=n_mels, fmin=fmin,
                                         fmax=None if fmax is None else min(fmax, sr / 2))
    return librosa.onset.onset_strength(S=librosa.power_to_db(mel), sr=sr, n_fft=N_FFT,
                                        hop_length=hop_length).astype(np.float64)


def onset_envelope(y: np.ndarray, sr: int, *, hop_length: int = HOP_LENGTH,
                   power: np.ndarray | None = None) -> np.ndarray:
    """Onset strength: mean positive log-mel flux, shape (T,), frame t at t*hop_length/sr s.

    ``power``: the song's `power_spectrogram`, when the caller has it already.
    """
    return _mel_onsets(y, sr, hop_length, power)


def low_band_onsets(y: np.ndarray, sr: int, *, hop_length: int = HOP_LENGTH,
                    power: np.ndarray | None = None) -> np.ndarray:
    """Onset strength below 300 Hz (kick drum, bass notes), shape (T,).

    From a short-time spectrum (93 ms window), not the CQT: the CQT's low bins integrate half a
    second, which smears a kick over the neighbouring beats and shifts the bar phase.
    """
    return _mel_onsets(y, sr, hop_length, power, n_mels=16, fmax=300.0)


def drum_band_onsets(y: np.ndarray, sr: int, *, hop_length: int = HOP_LENGTH,
                     power: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Onset strength of the kick band and of the snare band, each shape (T,)."""
    if power is None:
        power = power_spectrogram(y, hop_length=hop_length)
    (kick_low, kick_high), (snare_low, snare_high) = KICK_BAND_HZ, SNARE_BAND_HZ
    return (_mel_onsets(y, sr, hop_length, power, n_mels=8, fmin=kick_low, fmax=kick_high),
            _mel_onsets(y, sr, hop_length, power, n_mels=24, fmin=snare_low, fmax=snare_high))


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


def choose_metrical_level(
    envelope: np.ndarray, kick: np.ndarray, snare: np.ndarray, frame_rate: float, tempo: float
) -> tuple[float, np.ndarray]:
    """Tempo and beat frames at the level the drums' backbeat points to.

    Tracks `tempo` and its half and double (those within LEVEL_RANGE_BPM), and keeps `tempo` unless
    another level's `backbeat_alternation` is above BACKBEAT_MIN and BACKBEAT_MARGIN above tempo's.

    Parameters
    ----------
    envelope, kick, snare : np.ndarray [shape=(T,)]
        Full-band onset envelope and the two drum bands.
    frame_rate : float
        Envelope frames per second.
    tempo : float
        First-choice tempo in BPM.

    Returns
    -------
    tempo : float
    beat_frames : np.ndarray [shape=(B,), dtype=int]
    """
    frames = dp_beats(envelope, frame_rate, tempo)
    first = backbeat_alternation(frames, kick, snare)
    best = (first, tempo, frames)
    low, high = LEVEL_RANGE_BPM
    for candidate in (tempo / 2, tempo * 2):
        if not low <= candidate <= high:
            continue
        candidate_frames = dp_beats(envelope, frame_rate, candidate)
        score = backbeat_alternation(candidate_frames, kick, snare)
        if score > BACKBEAT_MIN and score > first + BACKBEAT_MARGIN and score > best[0]:
            best = (score, candidate, candidate_frames)
    return best[1], best[2]


def estimate_tempo(envelope: np.ndarray, frame_rate: float) -> float:
    """Global tempo in BPM from the prior-weighted autocorrelation of `envelope` (shape (T,)).

    Returns 0.0 when the envelope has no periodicity at all (flat or too short).
    """
    import librosa

    centred = envelope - envelope.mean()
    max_lag = min(len(centred) - 1, int(frame_rate * 60.0 / MIN_BPM) + 2)
    if max_lag < 3 or not np.any(centred):
        return 0.0
    ac = librosa.autocorrelate(centred, max_size=max_lag + 2)
    # A period between two whole lags splits its peak over both, so a beat at 21.5 frames can score
    # below its own 1.5-beat multiple at 32.3 frames. Levels are compared on the peak's mass (a
    # 3-lag sum) and the lag is then refined on the raw autocorrelation.
    mass = np.convolve(np.maximum(ac, 0), np.ones(3), mode="same")
    lags = np.arange(len(ac), dtype=np.float64)
    bpm = 60.0 * frame_rate / np.maximum(lags, 1e-9)
    prior = np.exp(-0.5 * (np.log2(bpm / TEMPO_PRIOR_BPM) / TEMPO_PRIOR_OCTAVES) ** 2)
    score = np.where((bpm >= MIN_BPM) & (bpm <= MAX_BPM), mass * prior, 0.0)
    best = int(np.argmax(score))
    if score[best] <= 0 or best < 1 or best >= len(ac) - 1:
        return 0.0
    best = best - 1 + int(np.argmax(ac[best - 1 : best + 2]))
    if best < 1 or best >= len(ac) - 1 or ac[best] <= 0:
        return 0.0
    return float(60.0 * frame_rate / (best + _parabolic_offset(ac[best - 1 : best + 2])))


def _parabolic_offset(three: np.ndarray) -> float:
    """Sub-sample offset of the peak of a parabola through three samples, in [-0.5, 0.5]."""
    a, b, c = three
    denominator = a - 2 * b + c
    if denominator == 0:
        return 0.0
    return float(np.clip(0.5 * (a - c) / denominator, -0.5, 0.5))


def track_beats(
    envelope: np.ndarray,
    sr: int,
    *,
    hop_length: int = HOP_LENGTH,
    drum_bands: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[float, np.ndarray]:
    """Tempo (BPM) and beat frames (shape (B,), int) from an onset envelope (shape (T,)).

    With `drum_bands` (kick and snare onsets from `drum_band_onsets`, each shape (T,)), the
    metrical level is chosen by `choose_metrical_level`; without, the prior's choice stands.
    """
    frame_rate = sr / hop_length
    tempo = estimate_tempo(envelope, frame_rate)
    if tempo <= 0:
        return 0.0, np.zeros(0, dtype=int)
    if drum_bands is not None:
        return choose_metrical_level(envelope, *drum_bands, frame_rate, tempo)
    return tempo, dp_beats(envelope, frame_rate, tempo)


def dp_beats(envelope: np.ndarray, frame_rate: float, tempo: float, *, tightness: float = TIGHTNESS) -> np.ndarray:
    """Beat frames (shape (B,), int, increasing) of `envelope` (shape (T,)) at `tempo` BPM.

    Ellis's dynamic program (librosa's), run at DP_UPSAMPLE times the frame rate so that the beat
    period keeps its sub-frame precision; the beats are rounded back to envelope frames.
    """
    import librosa

    fine = np.interp(np.arange(len(envelope) * DP_UPSAMPLE) / DP_UPSAMPLE, np.arange(len(envelope)), envelope)
    # librosa only uses sr / hop_length (the frame rate); any pair with the fine rate will do.
    _, fine_frames = librosa.beat.beat_track(
        onset_envelope=fine, sr=frame_rate * DP_UPSAMPLE, hop_length=1, bpm=tempo, tightness=tightness, units="frames"
    )
    frames = np.round(np.asarray(fine_frames, dtype=np.float64) / DP_UPSAMPLE).astype(int)
    return np.unique(np.clip(frames, 0, len(envelope) - 1))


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
