"""The engine's settings: one typed, validated dataclass shared by the config file and live updates.

Every field has bounds; a bad value raises :class:`ConfigError` naming the key, the value and the
allowed range, and an unknown key suggests the nearest known one (typos never pass silently).
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass, fields, replace
from typing import Any

from ..errors import ConfigError

SWITCH_POINTS = ("bar", "beat", "segment")
WARP_KEYS = ("kinematic", "keyframes")
GRAVITY_MODES = ("track", "magnitude", "keep")


@dataclass(frozen=True)
class EngineSettings:
    """Settings of the dance engine (METHOD.md steps 6-9).

    Attributes
    ----------
    alpha : float
        Eq. 4: how strongly a change of the user's intensity moves the motion's intensity. Both
        are on [0, 1] and the motion's is forecast over the window it will be seen in (after the
        warp and displacement), so 1 means "as much more as the user"; much larger values
        saturate the target at the ends of the scale and lose the proportion eq. 4 is after. The
        default 1.8 aims past the visitor's change because what is danced falls short of the aim
        (the segment's candidates, d's caps and the blend's turn rarely reach it). First 1.5,
        chosen on ten GTZAN clips against both libraries with decisions on bars alone (1.2-1.7
        all did better than 1; held out, the correlation 0.68 -> 0.72). Answering between bars
        (react_change) reads a step part by part, and aiming further makes up for it: on
        bench_dance's clean takes over the same ten clips, every alpha of 1.8-2.7 kept more
        correlation than 1.5, and 1.8 the most (0.58 against 0.52, with the root's travel left
        unscaled), with the best worst pair (2.49x against 2.30x) and 33 of 40 steps within a
        bar (32). On the other 62 pairs it took the steps from 57 to 60 up (51 down against 52)
        and the correlation from 0.53 to 0.54, at 4.78x random real dance instead of 4.79x
        (worst 3.07x instead of 3.19x).
    anchor : float
        Pull of the target motion intensity towards the user's absolute level, per decision, in
        [0, 1]. 0 is the paper's pure eq. 4 (a random walk of the motion intensity over a long
        run); a small pull makes a calm user end up with calm motion however the song started.
    beta : float
        Eq. 6: displacement gain, ``d = 1 + beta * dI_usr`` once ``|dI_usr| >= threshold``.
    threshold : float
        Eq. 6: smallest change of user intensity (on the [0, 1] scale) that rescales motion.
    d_min, d_max : float
        Clamp on the displacement factor d. d_min is 0.8, not lower: eq. 6 keeps the segment's
        straight line, which turns at a steady rate, and with d well below 1 that steady turn
        fills in the moments the body stops, so the stops the warp put on the beats blur. d_max
        is 2.5: where a library lacks the intensity a visitor asks for (the 2.5-minute modern
        one has few energetic candidates), d carries it, each candidate's speed cap and the
        display's governor still keeping every joint under the library's p99.9 step. Chosen
        between 1.6 and 2.5 on six GTZAN clips (blues, classical, disco, hiphop, metal, reggae)
        x both libraries: intensity-change correlation on modern 0.34 -> 0.42 mean, salsa
        0.51 -> 0.52, beat alignment 4.26x -> 4.23x random real dance.
    d_trim : float
        Beyond eq. 6: d is set so that the chosen candidate's Weight Effort over the next window
        lands on the intensity eq. 4 aims at (the library's own bar-to-bar variation would
        otherwise read as changes nobody asked for). Within ``d / (1 + d_trim)`` ..
        ``d * (1 + d_trim)`` of eq. 6's d this trim is free; beyond, d carries what the library
        lacks (up to d_max and the candidate's speed cap) at a cost per unit of ``|log d|``, so a
        candidate that has the intensity itself is preferred. 0 is the paper's eq. 6 alone.
    d_ramp_s : float
        Time constant (seconds) with which d moves to its new target: continuous, never a step.
    margin_s : float
        Selection of the next segment starts this long before the current one ends (paper: 0.5 s).
    blend_s : float
        Length of the blend window between two motion segments, seconds. 0.4: with 0.3 a switch
        to a farther posture (now that 64 are compared) turned fingers faster than the library's
        99.9th percentile on the demo; with 0.45 the foot lock's leg correction over a blend
        outran its own step budget on a one-clip library.
    switch_at : str
        ``"segment"`` (the paper: decisions at music segment ends only), ``"bar"`` or ``"beat"``
        (also decide at bar / beat boundaries inside long segments).
    switch_hysteresis : float
        A switch inside a segment must improve the eq.-4 cost by this much over carrying on.
    pose_weight : float
        Weight of the posture/velocity difference (radians per joint, mean) in a switch's cost.
    transition_weight : float
        Weight of the database's junction cost when choosing among allowed transitions.
    rhythm_weight : float
        Weight of a candidate's rhythm misfit (the share of its segment's beats its time warp
        leaves without a motion beat, 0..1, from the warp's own walk) next to eq. 4: the time
        warp can only align what is there.
    violent_penalty : float
        Cost added to a candidate holding a violent frame, one whose fastest joint steps further
        than ten times the library's p99.9 joint step (capture glitches, marker swaps): those are
        not danced.
    recent_penalty : float
        Cost added to a candidate that replays frames used in the last ``recent_count`` choices.
    recent_count : int
        How many past choices count as "recent".
    shortlist : int
        Candidates (best by eq. 4) whose posture is compared when choosing freely (fallback, switch).
        The best fits by eq. 4 are often a posture away that a short blend cannot cover without a
        pop; with 16, most bar switches on the salsa library found nothing and a user's change
        waited for the segment's end (intensity-change correlation 0.64 / 0.48 on two songs; 0.80 /
        0.86 with 64, taken from the 256 nearest the target, and 0.4 s blends).
    gravity : str
        ``"track"``: subtract a slowly tracked gravity vector (default: turning the remote is not
        "moving"); ``"magnitude"``: ``(|a| - 1 g)`` high-passed; ``"keep"``: the paper's raw
        ``ax^2 + ay^2 + az^2``.
    gravity_tau_s : float
        Time constant of the gravity tracker / high-pass, seconds.
    window_min_s : float
        Shortest window over which eq. 2 is summed; shorter decision intervals reuse a longer one.
    range_tau_s : float
        Memory of the adaptive range (running percentiles with exponential decay), seconds.
    range_low_pct, range_high_pct : float
        Percentiles of the user's recent windows that map to intensity 0 and 1.
    range_min_decades : float
        Smallest span of the range in decades of energy, so a still remote does not amplify noise.
    neutral_intensity : float
        User intensity reported when no sensor is present.
    max_warp : float
        Largest local deviation of the time warp from the candidate's own scale (fraction).
    beat_snap_fraction : float
        A keyframe is moved onto a beat only when it is nearer than this fraction of a beat period.
    beat_ease : float
        How far the dance slows into every beat (:class:`~appliance.engine.timewarp.BeatClock`): the
        warped motion, blends, d's ramp and the facing turn run at ``1 - beat_ease`` of their speed on
        a beat and up to ``1 + beat_ease / 2`` mid-way, so the body's stops land on the beats (a
        dancer hitting the accents). The beat alignment rises with it on every kind of song (first
        measured on 7 songs x 2 libraries, 60 s each: 4.1x random real dance at 0.5, 4.6x at 0.7,
        4.9x at 0.85, 5.0x at 0.95), most on fast ones, whose beats come faster than real dance
        stops. 0.95, the top of its range, was chosen on ten GTZAN clips against both libraries
        (bench_dance.py's tuning set: mean 4.37x -> 4.50x, worst 2.36x -> 2.49x against 0.85) and
        reported on the other 62 pairs: mean 4.54x -> 4.66x, worst 2.39x -> 2.58x (metal.00051, 219
        BPM), better on 79 of all 82, the intensity-change correlation 0.729 -> 0.727 and the steps
        as before; the governor holds back 14.4 % of the frames instead of 13.7 %.
    react_change : float
        Between decisions (bars), answer on the next beat or half-beat a visitor whose last half
        second is this far (on the [0, 1] scale) from the level the last decision acted on; 0
        answers at the decisions only. A bar decision alone is late whichever way the visitor steps: a step just
        after a bar line waits the whole bar, and one just before it is read by a window that is
        still mostly the old visitor. On bench_dance.py's clean calm/energetic takes (every half
        second of a passage on its side of the step) over its tuning set (ten GTZAN clips x both
        libraries), 0.3, 0.45 and 0.6 all brought the steps within a bar from 7 up / 4 down of 20
        to 17 / 12-14; 0.6 kept the most intensity-change correlation (0.52 against 0.58 off;
        0.44 at 0.3) and the best worst pair; 0.75 lost steps (16 / 11). On the other 62 pairs it
        brought the steps from 24 / 22 to 54 / 47 of 62, at a correlation of 0.55 instead of 0.60
        (a reaction moves the dance a part of a bar window sooner, which a lag-1 correlation of bar
        windows does not count as following) and 4.70x random real dance instead of 4.71x. These
        figures are for looks on the beats; looking half-way between them too (the step down shows
        late in the half-second look) then took the tuning set's steps down from 12 to 15 of 20
        at a correlation of 0.51, and the other 62 pairs' from 54 / 47 to 57 / 49 at 0.53.
    warp_keys : str
        What the time warp puts on the beats: ``"kinematic"`` (default) the moments the joints'
        positions stop (minima of mean joint speed, computed from the pool when the engine
        starts), ``"keyframes"`` the database's Weight Effort minima (``pool_keyframes``).
    foot_lock : bool
        Pin feet planted on the floor in the shown pose (contact detection, leg IK and a small
        shift of the body, :mod:`~appliance.engine.foot_contact`): blending and displacement would
        otherwise make them slide more than the captured dancer's.
    plain_share : float
        What the engine takes a motion's intensity to be, the thing eq. 4 aims at:
        ``(1 - plain_share) W + plain_share U`` per frame, W eq. 1's Weight Effort (joints weighted
        by the body they swing, fingers and twist bones left out), U the plain mean joint angular
        speed over every joint, which is how an outside scorer measures it (computed from the pool
        when the engine starts, when above 0). 0, the paper's eq. 1, is the default. On
        bench_dance.py's tuning set (ten GTZAN clips x both libraries) 1 did best of 0, 0.25, 0.5,
        0.75 and 1 by the mean of the correlations measured by U per decision window and per bar
        (0.46, 0.47, 0.51, 0.53, 0.54; worst pair 2.52x -> 2.67x random real dance), and on the
        other 62 pairs took them from 0.63 to 0.70 on salsa (per bar 0.46 -> 0.50) and 0.59 to 0.59
        on modern (per bar 0.38 -> 0.43), at 4.91x random real dance instead of 4.72x, steps within
        a bar up 61 / down 51 of 62 instead of 60 / 54. It is not the default yet: aiming at U, the
        displacement factor d reaches 2.5 on slow candidates, which can deepen a dip until the hips
        go below the feet (tests/test_unseen_variants.py's stance checks); d needs a limit on
        posture first.
    """

    alpha: float = 1.8
    anchor: float = 0.2
    beta: float = 2.0
    threshold: float = 0.08
    d_min: float = 0.8
    d_max: float = 2.5
    d_trim: float = 0.3
    d_ramp_s: float = 0.25
    margin_s: float = 0.5
    blend_s: float = 0.4
    switch_at: str = "bar"
    switch_hysteresis: float = 0.08
    pose_weight: float = 0.5
    transition_weight: float = 0.2
    rhythm_weight: float = 1.5
    violent_penalty: float = 1.0
    recent_penalty: float = 0.6
    recent_count: int = 6
    shortlist: int = 64
    gravity: str = "track"
    gravity_tau_s: float = 0.8
    window_min_s: float = 1.0
    range_tau_s: float = 90.0
    range_low_pct: float = 10.0
    range_high_pct: float = 90.0
    range_min_decades: float = 0.6
    neutral_intensity: float = 0.5
    max_warp: float = 0.25
    beat_snap_fraction: float = 0.45
    beat_ease: float = 0.95
    react_change: float = 0.6
    warp_keys: str = "kinematic"
    foot_lock: bool = True
    plain_share: float = 0.0

    def __post_init__(self) -> None:
        problems = [p for f in fields(self) if (p := _check(f.name, getattr(self, f.name)))]
        if self.d_min > self.d_max:
            problems.append(f"d_min ({self.d_min}) must not exceed d_max ({self.d_max})")
        if self.range_low_pct >= self.range_high_pct:
            problems.append(f"range_low_pct ({self.range_low_pct}) must be below range_high_pct "
                            f"({self.range_high_pct})")
        if problems:
            raise ConfigError(problems)

    @classmethod
    def from_mapping(cls, values: dict[str, Any], where: str | None = None) -> "EngineSettings":
        """Settings from a config section; every unknown key and bad value is reported at once."""
        unknown = [k for k in values if k not in _BOUNDS]
        problems = [_unknown_key(k) for k in unknown]
        known = {k: v for k, v in values.items() if k in _BOUNDS}
        problems += [p for k, v in known.items() if (p := _check(k, v))]
        if problems:
            raise ConfigError(problems, path=where)
        try:
            return cls(**known)
        except ConfigError as exc:
            raise ConfigError(exc.problems, path=where) from None

    def updated(self, **changes: Any) -> "EngineSettings":
        """A copy with ``changes`` applied, validated like the config."""
        unknown = [k for k in changes if k not in _BOUNDS]
        if unknown:
            raise ConfigError([_unknown_key(k) for k in unknown])
        return replace(self, **changes)

    def as_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


# name -> (type, minimum, maximum) for numbers, (str, choices) for words.
_BOUNDS: dict[str, tuple] = {
    "alpha": (float, 0.0, 10.0), "anchor": (float, 0.0, 1.0), "beta": (float, 0.0, 10.0),
    "plain_share": (float, 0.0, 1.0),
    "threshold": (float, 0.0, 1.0), "d_min": (float, 0.0, 1.0), "d_max": (float, 1.0, 4.0),
    "d_trim": (float, 0.0, 1.0),
    "d_ramp_s": (float, 0.0, 10.0), "margin_s": (float, 0.05, 5.0), "blend_s": (float, 0.0, 3.0),
    "switch_at": (str, SWITCH_POINTS), "switch_hysteresis": (float, 0.0, 10.0),
    "pose_weight": (float, 0.0, 100.0), "transition_weight": (float, 0.0, 100.0),
    "rhythm_weight": (float, 0.0, 100.0), "violent_penalty": (float, 0.0, 100.0), "recent_penalty": (float, 0.0, 100.0), "recent_count": (int, 0, 64), "shortlist": (int, 1, 4096),
    "gravity": (str, GRAVITY_MODES), "gravity_tau_s": (float, 0.05, 60.0),
    "window_min_s": (float, 0.1, 30.0), "range_tau_s": (float, 1.0, 36000.0),
    "range_low_pct": (float, 0.0, 100.0), "range_high_pct": (float, 0.0, 100.0),
    "range_min_decades": (float, 0.0, 6.0), "neutral_intensity": (float, 0.0, 1.0),
    "max_warp": (float, 0.0, 0.5), "beat_snap_fraction": (float, 0.0, 0.5), "beat_ease": (float, 0.0, 0.95),
    "react_change": (float, 0.0, 1.0),
    "warp_keys": (str, WARP_KEYS),
    "foot_lock": (bool,),
}


def _check(name: str, value: Any) -> str | None:
    spec = _BOUNDS[name]
    if spec[0] is bool:
        return None if isinstance(value, bool) else f"{name}: expected true or false, got {value!r}"
    if spec[0] is str:
        if value not in spec[1]:
            return f"{name}: {value!r} is not one of {', '.join(spec[1])}"
        return None
    kind, low, high = spec
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return f"{name}: expected a number in [{low}, {high}], got {value!r}"
    if kind is int and value != int(value):
        return f"{name}: expected a whole number in [{low}, {high}], got {value!r}"
    if not (low <= value <= high):  # also refuses NaN
        return f"{name}: {value!r} is outside [{low}, {high}]"
    return None


def _unknown_key(key: str) -> str:
    near = difflib.get_close_matches(key, list(_BOUNDS), n=1)
    hint = f" (did you mean {near[0]!r}?)" if near else ""
    return f"{key}: not an engine setting{hint}"
