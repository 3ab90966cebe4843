"""User intensity (METHOD.md eq. 2) from accelerometer samples, on a [0, 1] scale.

Eq. 2 sums ``ax^2 + ay^2 + az^2`` over a segment. Two things make the raw sum unusable as a
control, and both are decided here:

* **Gravity.** A still remote reads 1 g, so the raw sum is dominated by gravity and changes when the
  remote is merely turned. The default (``gravity="track"``) subtracts a slowly tracked gravity
  vector (an exponential average of the reading, time constant ``gravity_tau_s``, much shorter for
  readings near 1 g, which are most likely gravity alone): what is left is the user's own
  acceleration. ``"magnitude"`` uses ``|a| - 1 g`` high-passed the same way (immune to
  turning, blind to rotation-only motion); ``"keep"`` is the paper's raw sum.
* **Range.** People differ by an order of magnitude in how hard they move. The window energy (a
  mean, not a sum, so the sample rate does not matter) is taken in decades (log10 g^2) and mapped
  to [0, 1] between two running percentiles of the user's recent windows. The percentiles come
  from a fixed histogram whose weights decay with time constant ``range_tau_s``: memory stays flat.
  The histogram also always holds a **device prior**: the range of a hand-held accelerometer (calm
  sway to energetic dancing), weighing half of the user's memory and never fading. So the first
  second already reads a visitor on that scale (an energetic one gets energetic dance in the first
  bar), and a visitor who stays calm is not stretched over the whole control: calm reads low on the
  meter however long it lasts, while a person who moves harder or softer than the prior still
  shifts the range towards their own.

Without a sensor (or when no sample arrived for a while) the intensity is ``neutral_intensity``.
"""

from __future__ import annotations

import math
import numpy as np

from .settings import EngineSettings

_BIN_LOW, _BIN_HIGH, _BINS = -5.0, 1.5, 130          # log10 of g^2: still noise .. hard shaking
_BIN_STEP = (_BIN_HIGH - _BIN_LOW) / (_BINS - 1)
# The device prior, for a hand-held accelerometer (every driver reports g), of gravity-free energy
# per sample: a calm sway of the hand reads about 0.05 g^2 (0.2 g rms), energetic dancing about
# 2 g^2 (1.4 g rms). It weighs this share of the user's memory (range_tau_s seconds of windows at
# steady state) and does not fade.
PRIOR_CALM_G2, PRIOR_ENERGETIC_G2 = 0.05, 2.0
_PRIOR_LOW, _PRIOR_HIGH = math.log10(PRIOR_CALM_G2), math.log10(PRIOR_ENERGETIC_G2)
_PRIOR_SHARE = 0.5
_METER_TAU_S = 0.25
_CHUNK_S = 0.25                                     # eq. 2's window is averaged in decades per this much
_SILENCE_S = 2.0                                    # no samples this long: treat as no sensor
_CAPACITY = 1 << 14                                  # samples of history (160 s at 100 Hz)
# Gravity is tracked slowly (gravity_tau_s) while the hand moves, since a moving hand's mean
# reading is not gravity; but a reading whose magnitude is near 1 g is most likely gravity alone,
# wherever the hand turned it, so the tracker moves faster the nearer to 1 g the reading is: its
# rate is 1 / gravity_tau_s + w / _NEAR_TAU_S with w = exp(-((|a| - 1 g) / _NEAR_G)^2). A calm
# hand (|a| within a few tenths of a g of 1 g) re-reads gravity in a few tenths of a second; an
# energetic one passes 1 g only briefly. Without this a visitor who calmed down with the remote
# turned another way than its dancing average read as energetic for 1.5-2 s more (the slow
# tracker's error decaying), and the dance calmed a bar or two late. A hard "held still" band
# (0.1 g for 0.1 s) caught a hand held still, not one that calms to a sway. Chosen on simulated
# right-hand takes of the bench passages against the known dynamic acceleration (the window
# level's 90th percentile error 0.48 -> 0.35 decades), reported on the left hand (0.57 -> 0.39)
# and on other clips of both libraries (0.48 -> 0.40).
_NEAR_G = 0.2                                        # width of "near 1 g"
_NEAR_TAU_S = 0.2                                    # gravity's time constant at exactly 1 g


class UserIntensity:
    """Turns a stream of samples into per-window and instantaneous intensities in [0, 1].

    Parameters
    ----------
    settings : EngineSettings
    """

    def __init__(self, settings: EngineSettings):
        self.settings = settings
        self.present = True
        self._gravity: np.ndarray | None = None
        self._magnitude_mean = 1.0
        self._last_sample_t: float | None = None
        self._meter = None                           # short exponential average of energy
        self._heard_since: float | None = None       # song time of the first sample heard
        self._times = np.empty(_CAPACITY)
        self._energy = np.empty(_CAPACITY)
        self._count = 0
        self._hist = np.zeros(_BINS)
        self._prior = np.zeros(_BINS)
        self._centers = np.linspace(_BIN_LOW, _BIN_HIGH, _BINS)
        self._range: tuple[float, float] | None = None
        self._seed_prior()

    # ------------------------------------------------------------------ input
    def push(self, samples: np.ndarray) -> None:
        """Consume samples ``(N, 4)``: t (song seconds), ax, ay, az in g, in time order."""
        samples = np.asarray(samples, dtype=np.float64).reshape(-1, 4)
        samples = samples[np.all(np.isfinite(samples), axis=1)]
        if len(samples) == 0:
            return
        energies = self._energies(samples)
        if self._heard_since is None:
            self._heard_since = float(samples[0, 0])
        for t, e in zip(samples[-8:, 0].tolist(), energies[-8:].tolist()):
            self._update_meter(t, e)
        self._remember(samples[:, 0], energies)
        self._last_sample_t = float(samples[-1, 0])

    def _remember(self, times: np.ndarray, energies: np.ndarray) -> None:
        """Append to the history; when full, keep the newer half (memory stays flat)."""
        times, energies = times[-_CAPACITY // 2:], energies[-_CAPACITY // 2:]
        if self._count + len(times) > _CAPACITY:
            keep = _CAPACITY // 2 - len(times)
            self._times[:keep] = self._times[self._count - keep:self._count]
            self._energy[:keep] = self._energy[self._count - keep:self._count]
            self._count = keep
        end = self._count + len(times)
        self._times[self._count:end] = times
        self._energy[self._count:end] = energies
        self._count = end

    def _energies(self, samples: np.ndarray) -> np.ndarray:
        """Per-sample energy ``(N,)`` in g^2 after the gravity choice (sequential trackers)."""
        mode, tau = self.settings.gravity, self.settings.gravity_tau_s
        accel = samples[:, 1:]
        if mode == "keep":
            return np.einsum("ij,ij->i", accel, accel)
        out = np.empty(len(samples))
        last_t = self._last_sample_t
        for i, (t, a) in enumerate(zip(samples[:, 0], accel)):
            dt = 0.0 if last_t is None else max(t - last_t, 0.0)
            k = 1.0 if last_t is None else 1.0 - math.exp(-dt / tau)
            last_t = t
            if mode == "track":
                if self._gravity is None:
                    self._gravity = a.copy()
                near = math.exp(-((math.sqrt(float(a @ a)) - 1.0) * (1.0 / _NEAR_G)) ** 2)
                k = 1.0 - math.exp(-dt * (1.0 / tau + near * (1.0 / _NEAR_TAU_S)))
                self._gravity += k * (a - self._gravity)
                dyn = a - self._gravity
                out[i] = float(dyn @ dyn)
            else:
                magnitude = math.sqrt(float(a @ a))
                self._magnitude_mean += k * (magnitude - self._magnitude_mean)
                out[i] = (magnitude - self._magnitude_mean) ** 2
        return out

    def _update_meter(self, t: float, e: float) -> None:
        if self._meter is None:
            self._meter = (t, e)
            return
        last_t, value = self._meter
        k = 1.0 - math.exp(-max(t - last_t, 0.0) / _METER_TAU_S)
        self._meter = (t, value + k * (e - value))

    # ------------------------------------------------------------------ output
    def window(self, t_end: float, length: float, shortest: float | None = None) -> float | None:
        """Eq. 2 over ``[t_end - length, t_end)`` as an energy (g^2); None when no samples.

        The window is at least ``shortest`` long (default ``window_min_s``).

        The mean energy of each quarter second, averaged in decades (a geometric mean): a plain
        mean over a window that is half energetic, half calm reads nearly as energetic as the
        energetic half (energy spans decades), so a visitor who calms down would be seen a whole
        window later than one who livens up. In decades both steps show half-way at once.
        """
        length = max(length, self.settings.window_min_s if shortest is None else shortest)
        lo, hi = self._times[:self._count].searchsorted((t_end - length, t_end)).tolist()
        if hi <= lo:
            return None
        # The chunk edges of np.linspace(lo, hi, chunks + 1) truncated to samples, on Python floats
        # (the same products and sums); each chunk's mean then in decades. A decision reads one
        # window: at this size numpy's per-call cost, not the arithmetic, is what a window costs.
        chunks = min(max(int(round(length / _CHUNK_S)), 1), hi - lo)
        step = (hi - lo) / chunks
        edges = [int(i * step + lo) for i in range(chunks)]
        sums = np.add.reduceat(self._energy[lo:hi], [e - lo for e in edges]).tolist()
        edges.append(hi)
        floor, total = 10.0 ** _BIN_LOW, 0.0
        for k, value in enumerate(sums):
            total += math.log10(max(value / (edges[k + 1] - edges[k]), floor))
        return 10.0 ** (total / chunks)

    def window_intensity(self, t_end: float, length: float) -> float:
        """Window energy mapped to [0, 1] (neutral without a sensor); updates the adaptive range."""
        if not self.sensing(t_end):
            return self.settings.neutral_intensity
        energy = self.window(t_end, length)
        if energy is None:
            return self.settings.neutral_intensity
        level = _decades(energy)
        self._learn(level, max(length, self.settings.window_min_s))
        return self.normalize(level)

    def level(self, t_end: float, length: float, shortest: float | None = None) -> float:
        """Like :meth:`window_intensity` but without learning: a look at the visitor now (over at
        least ``shortest`` seconds, default ``window_min_s``)."""
        if not self.sensing(t_end):
            return self.settings.neutral_intensity
        energy = self.window(t_end, length, shortest)
        return self.settings.neutral_intensity if energy is None else self.normalize(_decades(energy))

    def meter(self, t: float) -> float:
        """Instantaneous intensity in [0, 1] for a display meter (no learning).

        Neutral until the meter has averaged ``_METER_TAU_S`` of samples: the first sample alone
        (gravity only, by definition) would read as the stillest visitor there is, and the dance
        would open on its calmest candidate whoever holds the remote.
        """
        if (not self.sensing(t) or self._meter is None or self._heard_since is None
                or t - self._heard_since < _METER_TAU_S):
            return self.settings.neutral_intensity
        return self.normalize(_decades(self._meter[1]))

    def sensing(self, t: float) -> bool:
        """True while a sensor is present and sent something in the last couple of seconds."""
        return (self.present and self._last_sample_t is not None
                and t - self._last_sample_t <= _SILENCE_S)

    def normalize(self, level: float) -> float:
        """Map a level in decades of g^2 to [0, 1] with the current adaptive range."""
        low, high = self.range()
        return min(1.0, max(0.0, (level - low) / (high - low)))

    def range(self) -> tuple[float, float]:
        """Current (low, high) of the adaptive range in decades of g^2 (cached until it learns)."""
        if self._range is None:
            self._range = self._percentile_range()
        return self._range

    def _percentile_range(self) -> tuple[float, float]:
        cumulative = np.cumsum(self._hist + self._prior)
        total = cumulative[-1]
        wanted = (self.settings.range_low_pct / 100.0 * total, self.settings.range_high_pct / 100.0 * total)
        low, high = np.interp(wanted, cumulative, self._centers).tolist()
        span = max(high - low, self.settings.range_min_decades, 1e-3)
        middle = 0.5 * (low + high)
        return middle - 0.5 * span, middle + 0.5 * span

    # ------------------------------------------------------------------ state
    def restart(self) -> None:
        """The song jumped back: forget the timeline, keep what was learnt about the user."""
        self._count = 0
        self._last_sample_t = None
        self._meter = None
        self._heard_since = None

    def update_settings(self, settings: EngineSettings) -> None:
        self.settings = settings
        self._range = None
        self._seed_prior()   # its spread and weight follow the range settings

    def _learn(self, level: float, seconds: float) -> None:
        self._range = None
        self._hist *= math.exp(-seconds / self.settings.range_tau_s)
        index = min(max(int(math.ceil((level - _BIN_LOW) / _BIN_STEP)), 0), _BINS - 1)
        self._hist[index] += seconds

    def _seed_prior(self) -> None:
        """Spread the prior so that its range percentiles fall on the calm and energetic levels."""
        share = max(self.settings.range_high_pct - self.settings.range_low_pct, 1.0) / 100.0
        width = (_PRIOR_HIGH - _PRIOR_LOW) / share
        low = _PRIOR_LOW - self.settings.range_low_pct / 100.0 * width
        inside = (self._centers >= low) & (self._centers <= low + width)
        self._prior[:] = 0.0
        self._prior[inside] = _PRIOR_SHARE * self.settings.range_tau_s / inside.sum()


def _decades(energy: float) -> float:
    return math.log10(max(energy, 10.0 ** _BIN_LOW))
