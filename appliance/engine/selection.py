"""Selection of the next motion segment (METHOD.md eq. 4) with a graceful fallback.

Eq. 4 picks, among the candidates allowed to follow the current one, the candidate whose change
of motion intensity best follows the user's change of intensity::

    l* = argmin_l | (I_mc^l(N+1) - I_m(N)) - alpha * (I_usr(N) - I_usr(N-1)) |

written here as ``|I_mc^l - target|`` with ``target = I_m(N) + alpha * dI_usr``, optionally pulled by
``anchor`` towards the user's absolute level (``I_m(N)`` is the target of the last decision, so a
change the allowed candidates could not follow is not forgotten). Intensities are on [0, 1]: the
user's from the adaptive range; the motion's is linear in Weight Effort between a calm and an
energetic window of the library (:func:`window_effort_range`), and ``I_mc^l`` is the *forecast*
over the window until the next decision, as it will be played (:meth:`Selector.forecast`): the
candidate's frames through the time warp, displaced by its d, plus a switch's blend. A candidate's
mean over its whole segment says little about the next bar, and the next bar is what is seen.
Without a window (``forecast(..., None)``) it is the paper's eq. 4 on the ranks of
``cand_intensity``.

Around eq. 4 the cost also holds the database's junction cost (smoothness), a penalty for frames
used in the last few choices (the dance never loops one clip), and a seeded, tiny random term for
reproducible tie-breaking. When nothing is allowed (no transitions, a segment without candidates)
the choice is free among a shortlist of the best by eq. 4, ranked by posture distance to the pose
that is shown: the engine never freezes. The same free choice is tried when no allowed candidate
fits the user (misses the target by more than a quarter of the scale), and where a segment's own
candidates cannot reach the target (inside it, or as the free choice at its start), the library's
nearest are borrowed at a cost for the rate their length forces on it.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

from ..database import SongDatabase
from .settings import EngineSettings
from .timewarp import anchored_beats

_FALLBACK_FLAG_COST = 0.3   # a transition kept only because nothing was under the threshold
# Per unit of |log rate| when a candidate plays in a foreign segment (borrowed: warped to this
# segment's length). Chosen on bench_dance's tuning set (ten GTZAN clips x both libraries): 4, 2,
# 1, 0.5 and 0 gave an intensity-change correlation of 0.55, 0.58, 0.58, 0.60 and 0.60 (modern, where
# segments lack energetic candidates: 0.51, 0.57, 0.57, 0.62, 0.62) and a worst pair of 2.52x,
# 2.52x, 2.52x, 2.37x and 2.51x random real dance. 2 keeps the borrowed clips within 0.7-1.03 of
# their own speed in those takes, where 1 played some at half of it for the same correlation.
_RATE_PENALTY = 2.0
_TIE_NOISE = 1e-6
_FITS = 0.25               # an eq.-4 miss up to this much still "fits" (else a free choice is tried)
_POP_COST = 1.0            # a switch whose blend would outrun the library's own joint speed
_BLEND_SHOWS = 0.5          # share of a blend's posture offset that shows in the window's W
_NEAR_WIDTH = 128           # a free choice looks at the 2 x this candidates nearest the target
_PRICED_FIRST = 24         # the shortlist prices its cheapest this many first (see Selector._shortlist)
_CARRY_COST = 0.5           # per unit of |log d| beyond eq. 6's trim band (d carrying what the library lacks)


@dataclass(frozen=True)
class Choice:
    """The outcome of one selection: candidate, its eq.-4 cost and how it was found."""

    candidate: int
    cost: float
    how: str               # "transition", "fallback", "switch", "keep", "start"
    intensity: float | None = None   # forecast motion intensity over the next window, [0, 1]
    d: float = 1.0         # displacement factor to play it with


@dataclass(frozen=True)
class Window:
    """What the next decision window will show, for eq. 4 to score what is actually played.

    Attributes
    ----------
    effort_of : callable
        ``effort_of(candidates (n,)) -> ((n,), (n,))``: each candidate's mean Weight Effort (eq. 1,
        rad/s, in music time, i.e. after the time warp) over the frames it would play in the
        window, before displacement mapping, and the part of it that displacement leaves alone.
    d : float
        Eq. 6's factor for the user's change (the selector caps and trims it per candidate).
    seconds : float
        Length of the window: a switch's blend adds its posture offset, turned once, over it.
    d_now : float
        The displacement factor on screen now, which d ramps away from.
    """

    effort_of: Callable[[np.ndarray], np.ndarray]
    d: float = 1.0
    seconds: float = 1.0
    d_now: float = 1.0


class Selector:
    """Eq. 4 over the database's candidates, with memory of recent choices and a seeded RNG.

    Parameters
    ----------
    db : SongDatabase
    settings : EngineSettings
    seed : int
    """

    def __init__(self, db: SongDatabase, settings: EngineSettings, seed: int = 0):
        self.db = db
        self.settings = settings
        self.rng = np.random.default_rng(seed)
        self._noise = _TIE_NOISE * self.rng.random(1 << 14)
        self._noise_at = 0
        costs = np.asarray(db.trans_cost, dtype=np.float64)
        positive = costs[costs > 0]
        self._trans_scale = float(np.median(positive)) if len(positive) else 1.0
        self._starts = np.asarray(db.cand_start, dtype=np.int64)
        self._frames = np.asarray(db.cand_frames, dtype=np.int64)
        self._stops = self._starts + self._frames
        self.recent: deque[tuple[int, int]] = deque(maxlen=max(settings.recent_count, 1))
        # Per candidate, how many of the recent choices' frames it overlaps, kept up to date by
        # the changes of ``recent`` (+1 / -1 and the interval), which catch_up() applies.
        self._overlaps = np.zeros(db.num_candidates, dtype=np.int64)
        self._changes: list[tuple[int, int, int]] = []
        self._cursor = 0   # candidates of the first change already applied
        self.rhythm_misfit = np.zeros(db.num_candidates)
        self.violent = np.zeros(db.num_candidates, dtype=bool)
        self.d_cap = np.full(db.num_candidates, np.inf)
        self._window: Window | None = None
        self.joint_weights = np.full(len(db.parents), 1.0 / max(len(db.parents), 1))
        self._pricing: np.ndarray | None = None
        self._swing: np.ndarray | None = None
        self._speed_limit = np.inf
        self._offsets = np.asarray(db.segment_cand_offsets, dtype=np.int64)
        self._stored_measure = True   # motion intensity is the stored W (see set_effort)
        self._use_effort(np.asarray(db.pool_weight_effort, dtype=np.float64), np.zeros(len(db.pool_weight_effort)),
                         np.asarray(db.cand_intensity, dtype=np.float64))
        self._refresh_static()

    def _use_effort(self, effort: np.ndarray, fixed: np.ndarray, cand_effort: np.ndarray) -> None:
        """Measure motion intensity by ``effort`` per pool frame ``(P,)`` (of which displacement
        leaves ``fixed`` alone), each candidate's mean of it being ``cand_effort`` ``(C,)``."""
        db = self.db
        self.effort_sum = np.concatenate([[0.0], np.cumsum(effort)])
        self.fixed_sum = np.concatenate([[0.0], np.cumsum(fixed)])
        self.intensity = rank_intensity(cand_effort)
        self._effort_range = window_effort_range(self.effort_sum, self._starts, self._frames, db.fps,
                                                 _bar_seconds(db))
        # Each segment's candidates sorted by intensity: a free choice looks only at those near
        # the target (2 x _NEAR_WIDTH of them), so its cost does not grow with the library.
        order = np.argsort(cand_effort, kind="stable")
        self._all_sorted = (order, cand_effort[order])
        self._sorted = []
        for s in range(db.num_segments):
            cands = np.arange(self._offsets[s], self._offsets[s + 1])
            order = np.argsort(cand_effort[cands], kind="stable")
            self._sorted.append((cands[order], cand_effort[cands][order]))

    def set_violent_frames(self, violent: np.ndarray) -> None:
        """Penalize candidates holding any of the pool's most violent frames ``(P,)`` bool."""
        counts = np.concatenate([[0], np.cumsum(violent)])
        held = counts[self._starts + self._frames] - counts[self._starts + 1]
        self.violent = held > 0
        self._refresh_static()

    def set_unscaled_effort(self, fixed: np.ndarray, joint_weights: np.ndarray) -> None:
        """Measure motion intensity by the stored W: per pool frame ``(P,)`` the part of it that
        displacement mapping does not scale, and eq. 1's joint weights ``(J,)``, which price a
        blend's posture offset in W."""
        if not self._stored_measure:
            db = self.db
            self._use_effort(np.asarray(db.pool_weight_effort, dtype=np.float64), fixed,
                             np.asarray(db.cand_intensity, dtype=np.float64))
            self._stored_measure = True
        self.fixed_sum = np.concatenate([[0.0], np.cumsum(np.asarray(fixed, dtype=np.float64))])
        self.joint_weights = np.asarray(joint_weights, dtype=np.float64)
        self._pricing = None

    def set_effort(self, effort: np.ndarray, fixed: np.ndarray, joint_weights: np.ndarray) -> None:
        """Measure motion intensity by ``effort`` per pool frame ``(P,)`` instead (the engine's
        blend, :func:`~appliance.engine.engine.blended_effort`): the part of it displacement does
        not scale ``fixed`` ``(P,)`` and its joint weights ``(J,)``."""
        effort = np.asarray(effort, dtype=np.float64)
        sums = np.concatenate([[0.0], np.cumsum(effort)])
        cand_effort = (sums[self._stops] - sums[self._starts]) / np.maximum(self._frames, 1)
        self._use_effort(effort, np.asarray(fixed, dtype=np.float64), cand_effort)
        self._stored_measure = False
        self.joint_weights = np.asarray(joint_weights, dtype=np.float64)
        self._pricing = None

    def set_speed_caps(self, caps: np.ndarray) -> None:
        """Largest d per candidate ``(C,)`` that keeps its fastest joint under the library's limit."""
        self.d_cap = np.asarray(caps, dtype=np.float64)
        self._refresh_static()

    def set_motion_beats(self, beats: np.ndarray, snap_fraction: float | None = None) -> None:
        """Rate each candidate by how many of its segment's beats its time warp will anchor.

        ``beats`` are the pool's motion beats (sorted, fractional pool frames). The misfit is the
        share of the segment's beats that :func:`~appliance.engine.timewarp.build_warp` leaves
        without a motion beat on them (0 = every beat gets one), from the very walk the warp makes
        (rate bound and all), for every candidate at once when the engine starts.
        """
        db = self.db
        settings = self.settings if snap_fraction is None else replace(self.settings, beat_snap_fraction=snap_fraction)
        music = np.asarray(db.beats, dtype=np.float64)
        segments = np.asarray(db.segments, dtype=np.float64)
        offsets = np.asarray(db.segment_cand_offsets, dtype=np.int64)
        misfit = np.ones(db.num_candidates) * (len(music) > 0)
        if len(music) >= 2 and len(beats):
            period = float(np.median(np.diff(music)))
            for s, (m0, m1) in enumerate(segments):
                cands = slice(offsets[s], offsets[s + 1])
                wanted = int(np.searchsorted(music, m1) - np.searchsorted(music, m0, side="right"))
                hits = anchored_beats(m0, m1, self._starts[cands], self._frames[cands], beats, music, settings, period)
                misfit[cands] = 1.0 - np.minimum(hits / max(wanted, 1), 1.0)
        self.rhythm_misfit = misfit
        self._refresh_static()

    def set_rhythm_misfit(self, misfit: np.ndarray) -> None:
        """The misfit ``(C,)`` :meth:`set_motion_beats` would compute, as the database stores it."""
        self.rhythm_misfit = np.asarray(misfit, dtype=np.float64)
        self._refresh_static()

    # ----------------------------------------------------------------- eq. 4
    def target(self, current_intensity: float, user_change: float, user_level: float) -> float:
        """The motion intensity eq. 4 aims at (with the optional pull to the user's level)."""
        aim = current_intensity + self.settings.alpha * user_change
        aim += self.settings.anchor * (user_level - aim)
        return min(max(float(aim), 0.0), 1.0)

    def eq4_cost(self, candidates: np.ndarray, target: float) -> np.ndarray:
        """``|I_mc^l - target|`` for candidates ``(n,)``, plus the weighted rhythm misfit."""
        return np.abs(self.intensity[candidates] - target) + self._static[candidates]

    def motion_rank(self, effort: np.ndarray) -> np.ndarray:
        """Weight Effort over a window (rad/s) ``(n,)`` on the motion's scale (see
        :func:`window_effort_range`): 0 calm, 1 energetic, beyond for the library's wildest or
        stillest 5 % (not clipped, so eq. 4 sees an overshoot as a miss)."""
        low, high = self._effort_range
        return (effort - low) * (1.0 / (high - low))

    def effort_at_rank(self, rank: float) -> float:
        """The window Weight Effort (rad/s) at ``rank`` in [0, 1]: the inverse of :meth:`motion_rank`."""
        low, high = self._effort_range
        return low + rank * (high - low)

    def forecast(self, candidates: np.ndarray, target: float,
                 window: Window | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Eq. 4 on what will be seen: cost, forecast intensity and d per candidate ``(n,)``.

        Without a window this is the paper's eq. 4 on the candidates' mean intensity. With one, a
        candidate's intensity is the rank of its Weight Effort over the next window (after the time
        warp) once displaced by its d: eq. 6's factor, capped by the candidate's speed limit and
        trimmed by up to ``d_trim`` towards the target. Displacement mapping scales the joints'
        deviations, hence their angular speeds, by about d, all but the root's: a displaced window
        has W = fixed + d * (W - fixed). What eq. 4 scores is then what ``eval`` measures.
        """
        self._window = window
        if window is None:
            ranks = self.intensity[candidates]
            d = np.minimum(1.0, self.d_cap[candidates])
            return np.abs(ranks - target) + self._static[candidates], ranks, d
        s = self.settings
        effort, fixed = window.effort_of(candidates)
        scaled = np.maximum(effort - fixed, 1e-9)
        cap = self._capped[candidates]
        # d ramps to its new value (time constant d_ramp_s): over the window the motion shows
        # d_now * lag + d * (1 - lag) on average.
        lag = 0.0
        if s.d_ramp_s > 0.0 and window.seconds > 0.0:
            ratio = s.d_ramp_s / window.seconds
            lag = ratio * (1.0 - math.exp(-1.0 / ratio))
        carry = 0.0
        if s.d_trim > 0.0:
            wanted = ((self.effort_at_rank(target) - fixed) / scaled - lag * window.d_now) / (1.0 - lag)
            d = np.minimum(np.maximum(wanted, s.d_min), cap)
            # Within d / (1 + d_trim) .. d * (1 + d_trim) of eq. 6's d the trim is free. Beyond it d
            # carries an intensity the library lacks where the visitor asks for it (a calm library,
            # an energetic visitor: eq. 6's d returns to 1 once the visitor stays energetic), up to
            # d_max and the candidate's speed cap, at a cost per unit of |log d| past the band, so
            # that a candidate which has the intensity itself is still preferred.
            low, high = window.d / (1.0 + s.d_trim), window.d * (1.0 + s.d_trim)
            carry = _CARRY_COST * np.log(np.maximum(np.maximum(d / high, low / d), 1.0))
        else:
            d = np.minimum(max(window.d, s.d_min), cap)
        ranks = self.motion_rank(fixed + (lag * window.d_now + (1.0 - lag) * d) * scaled)
        return np.abs(ranks - target) + self._static[candidates] + carry, ranks, d

    def _refresh_static(self) -> None:
        """The parts of a candidate's cost that do not depend on the moment, summed once."""
        self._static = (self.settings.rhythm_weight * self.rhythm_misfit
                        + self.settings.violent_penalty * self.violent)
        self._capped = np.minimum(self.d_cap, self.settings.d_max)   # d's largest with the speed cap

    # ----------------------------------------------------------------- choices
    def at_boundary(self, current: int, next_segment: int, target: float, shown: np.ndarray,
                    frame_of, window: Window | None = None) -> Choice:
        """The candidate to play in ``next_segment`` after ``current``.

        ``shown`` is the pose at the junction ``(J, 4)``, or a function giving it, and
        ``frame_of(candidates) -> pool frames`` each candidate's frame at that moment; both are
        used only when no transition is allowed. ``window``: see :meth:`forecast`.
        """
        allowed = self._allowed(current, next_segment)
        if allowed is not None:
            targets, costs, flags = allowed
            eq4, ranks, d = self.forecast(targets, target, window)
            total = (eq4 + self.settings.transition_weight / self._trans_scale * costs
                     + _FALLBACK_FLAG_COST * flags + self._recent_cost(targets))
            best = self._argmin(total)
            choice = Choice(int(targets[best]), float(total[best]), "transition", float(ranks[best]), float(d[best]))
            if window is None or abs(ranks[best] - target) <= _FITS or shown is None:
                return choice
            # No allowed candidate fits the user: a free choice with a blend, if it fits better
            # by more than what leaving the database's connectivity costs.
            free = self.free(next_segment, target, shown() if callable(shown) else shown, frame_of,
                             how="fallback", window=window)
            return free if free.cost + _FALLBACK_FLAG_COST < choice.cost else choice
        return self.free(next_segment, target, shown() if callable(shown) else shown, frame_of, how="fallback",
                         window=window)

    def within_segment(self, current: int, segment: int, target: float, shown: np.ndarray,
                       frame_of, window: Window | None = None) -> Choice:
        """Carry on with ``current`` or switch to another candidate of the same segment (bar/beat)."""
        near = self._near(segment, target)
        pool = np.concatenate([[current], near[near != current]])
        eq4, ranks, d = self.forecast(pool, target, window)
        extra = None
        if window is not None and np.abs(ranks - target).min() > _FITS:
            pool, eq4, ranks, d, extra = self._borrow(pool, eq4, ranks, d, segment, target, window)
        keep = Choice(current, float(eq4[0]), "keep", float(ranks[0]), float(d[0]))
        if len(pool) == 1:
            return keep
        # Posture only adds cost: when even the cheapest by eq. 4 cannot beat carrying on, stop here.
        recent = self._recent_cost(pool[1:])
        cost = eq4[1:] + recent if extra is None else eq4[1:] + recent + extra[1:]
        if cost.min() + self.settings.switch_hysteresis >= keep.cost:
            return keep
        best = self._shortlist(pool[1:], cost, recent, ranks[1:], d[1:], shown, frame_of, "switch",
                               target if window is not None else None,
                               beat=keep.cost - self.settings.switch_hysteresis)
        return keep if best is None else best   # a best is under keep's cost less the hysteresis

    def free(self, segment: int, target: float, shown: np.ndarray, frame_of, how: str,
             pool: np.ndarray | None = None, window: Window | None = None) -> Choice:
        """Best of a shortlist by eq. 4 + posture distance to ``shown`` + recent use."""
        rate_cost = 0.0
        if pool is None:
            pool = self._near(segment, target)
        own = len(pool) > 0
        if not own:  # a segment without candidates: borrow any, penalizing a foreign rate
            pool = np.arange(self.db.num_candidates)
            rate_cost = self._rate_cost(pool, segment)
        eq4, ranks, d = self.forecast(pool, target, window)
        if own and window is not None and np.abs(ranks - target).min() > _FITS:
            # As inside a segment: none of its own fits, so the library's nearest are offered too.
            pool, eq4, ranks, d, rate_cost = self._borrow(pool, eq4, ranks, d, segment, target, window)
        recent = self._recent_cost(pool)
        return self._shortlist(pool, eq4 + recent + rate_cost, recent, ranks, d, shown, frame_of, how,
                               target if window is not None else None)

    def _borrow(self, pool: np.ndarray, eq4: np.ndarray, ranks: np.ndarray, d: np.ndarray, segment: int,
                target: float, window: Window):
        """``pool (n,)`` and its forecast (``eq4``, ``ranks``, ``d``) with the library's candidates
        nearest ``target`` from other segments appended, and the extra cost ``(n + m,)`` of each:
        0 for the segment's own, for a borrowed one the rate this segment's length forces on it."""
        borrowed = self._near_all(target)
        borrowed = borrowed[(borrowed < self._offsets[segment]) | (borrowed >= self._offsets[segment + 1])]
        if not len(borrowed):
            return pool, eq4, ranks, d, np.zeros(len(pool))
        more = self.forecast(borrowed, target, window)
        eq4, ranks, d = (np.concatenate([a, b]) for a, b in zip((eq4, ranks, d), more))
        extra = np.concatenate([np.zeros(len(pool)), self._rate_cost(borrowed, segment)])
        return np.concatenate([pool, borrowed]), eq4, ranks, d, extra

    def _shortlist(self, pool: np.ndarray, cost: np.ndarray, recent: np.ndarray, ranks: np.ndarray,
                   d: np.ndarray, shown: np.ndarray, frame_of, how: str, target: float | None = None,
                   beat: float = math.inf) -> Choice | None:
        """The best of the ``shortlist`` cheapest once the posture distance to ``shown`` is added.

        Only a total under ``beat`` is of use to the caller (carrying on costs that much): the
        candidates whose cost alone reaches it are not priced, and None is returned when every
        priced total reaches it.

        With a forecast window, the blend from ``shown`` is priced in eq. 4 too: it turns each
        joint through its posture offset once, and the window's Weight Effort shows about half of
        that turn (it adds to the motion's own angular velocity as a vector, not in line with it).
        """
        # Frames just danced are never picked again while anything else is left: their posture is
        # the nearest by construction, so soft costs alone would let one clip loop.
        fresh = recent == 0.0
        pool_size = int(fresh.sum())
        if 0 < pool_size < len(pool):
            cost = np.where(fresh, cost, np.inf)
        else:
            pool_size = len(pool)
        # The shortlist in order of cost: one sort of the pool (a few hundred) costs less than
        # picking the cheapest and then sorting them, two calls a decision pays cold.
        short = np.argsort(cost)[:min(self.settings.shortlist, pool_size)]
        cost, ranks = cost[short], ranks[short]
        # Posture, pop and blend only ever add to a cost, so a candidate whose cost alone exceeds
        # the best total found (by more than the tie-breaking noise) cannot be picked: the
        # cheapest _PRICED_FIRST are priced first, then only the rest that could still win (often
        # none: a second call is what a cold decision pays most for). In cost order both are a
        # run of the shortlist; the pick is the one pricing all of it gives.
        total, shown_ranks = np.full(len(short), np.inf), ranks.copy()
        bounded = beat < math.inf   # free choices pass no bound: they always return a choice
        usable = int(np.searchsorted(cost, beat)) if bounded else len(short)   # cost < beat
        if usable == 0:
            return None
        head = min(_PRICED_FIRST, usable)
        total[:head], shown_ranks[:head] = self._priced(pool[short[:head]], cost[:head], ranks[:head], shown,
                                                        frame_of, target)
        end = min(int(np.searchsorted(cost, total[:head].min() + _TIE_NOISE, side="right")), usable)
        if end > head:
            total[head:end], shown_ranks[head:end] = self._priced(pool[short[head:end]], cost[head:end],
                                                                  ranks[head:end], shown, frame_of, target)
        pick = self._argmin(total)
        if bounded and total[pick] >= beat:
            return None
        best = int(short[pick])
        return Choice(int(pool[best]), float(total[pick]), how, float(shown_ranks[pick]), float(d[best]))

    def _priced(self, candidates: np.ndarray, cost: np.ndarray, ranks: np.ndarray, shown: np.ndarray, frame_of,
                target: float | None) -> tuple[np.ndarray, np.ndarray]:
        """``cost (n,)`` of ``candidates (n,)`` plus their posture distance to ``shown``, the pop
        test of their blend and (with a target) the blend's turn in eq. 4; and their forecast
        intensity ``ranks (n,)`` with that turn: ``(total (n,), ranks (n,))``."""
        # The pool's float32 angles, widened once: both products below are float64 and would each
        # widen them again (a mixed-type product costs twice the float64 one at this size).
        angles = posture_angles(shown, self.db.pool_rotations[frame_of(candidates)]).astype(np.float64)
        # One product gives the mean posture angle, the blend's eq. 1 weighted turn and (with the
        # swing matrix) how far the blend carries each point below a joint.
        product = _single_threaded_product(angles, self._pricing_matrix())
        pose, turn = product[:, 0], product[:, 1]
        total = cost + self.settings.pose_weight * pose
        if self._swing is not None:
            # A blend this short that swings a limb faster than the library ever moves is a pop:
            # such candidates are taken only when nothing else is left.
            swing = product[:, 2:].max(axis=1) * (1.5 / max(self.settings.blend_s, 1e-6))
            total = total + _POP_COST * (swing > self._speed_limit)
        window = self._window
        if window is not None and target is not None:
            low, high = self._effort_range
            blend_s = max(self.settings.blend_s, 1e-6)
            moved = ranks + turn * (_BLEND_SHOWS * min(blend_s, window.seconds) / blend_s / window.seconds / (high - low))
            # A blend's turn is no dance: it may spoil a fit, never make one (else the wildest
            # posture jump would look like the way to an energetic target).
            total += np.maximum(np.abs(moved - target) - np.abs(ranks - target), 0.0)
            ranks = moved
        return total, ranks

    def set_swing(self, parents: np.ndarray, rest: np.ndarray, speed_limit: float) -> None:
        """How far each joint's turn carries each point below it, for the pop test of a blend.

        ``rest (J, 3)`` are the rest positions; a turn of joint a by theta moves a point p below it
        by about theta * |p - p_a|, and a point moves with the sum over its ancestors. The blend's
        peak speed is 1.5 / blend_s times that (smoothstep). Kept as a ``(J - 1, J)`` matrix (the
        root is re-aligned anyway). ``speed_limit``: the library's 99.9th percentile joint speed,
        per second.
        """
        carry = np.zeros((len(parents), len(parents)))
        for j in range(len(parents)):
            a = int(parents[j])
            while a >= 0:
                carry[a, j] = float(np.linalg.norm(rest[j] - rest[a]))
                a = int(parents[a])
        self._swing = carry[1:][:, _undominated(parents, carry[1:])]
        self._speed_limit = float(speed_limit)
        self._pricing = None

    def _pricing_matrix(self) -> np.ndarray:
        """``(J - 1, 2 + K)``: a mean over the joints but the root, their eq. 1 weights, then the
        swing matrix's K columns (none before :meth:`set_swing`)."""
        if self._pricing is None:
            joints = len(self.joint_weights) - 1
            columns = [np.full((joints, 1), 1.0 / max(joints, 1)), self.joint_weights[1:, None]]
            if self._swing is not None:
                columns.append(self._swing)
            self._pricing = np.ascontiguousarray(np.concatenate(columns, axis=1))
        return self._pricing

    def first(self, segment: int, level: float) -> Choice:
        """The opening candidate: the one nearest the user's level (neutral without a sensor)."""
        pool = self.db.segment_candidates(segment)
        rate_cost = 0.0
        if len(pool) == 0:
            pool = np.arange(self.db.num_candidates)
            rate_cost = self._rate_cost(pool, segment)
        total = self.eq4_cost(pool, level) + rate_cost
        best = self._argmin(total)
        return Choice(int(pool[best]), float(total[best]), "start")

    # ----------------------------------------------------------------- memory
    def remember(self, candidate: int) -> None:
        start = int(self._starts[candidate])
        if len(self.recent) == self.recent.maxlen:
            self._changes.append((-1, *self.recent[0]))   # the oldest choice drops out
        self.recent.append((start, start + int(self._frames[candidate])))
        self._changes.append((1, *self.recent[-1]))

    def forget(self) -> None:
        self.recent.clear()
        self._overlaps[:] = 0
        self._changes.clear()
        self._cursor = 0

    @property
    def behind(self) -> bool:
        """Whether changes of the recent choices wait for :meth:`catch_up`."""
        return bool(self._changes)

    def catch_up(self, budget: int | None = None) -> None:
        """Apply the changes of the recent choices to the per-candidate overlap counts, going
        through at most ``budget`` candidates (default: all of every change). The engine spends a
        budget on each frame after a decision rather than a pass over every candidate in the next
        decision (where the same comparison for each pool looked at cost more than this for all);
        a 90 s song's 34k candidates take a few frames per change."""
        count = len(self._starts)
        while self._changes and (budget is None or budget > 0):
            sign, first, stop = self._changes[0]
            lo = self._cursor
            hi = count if budget is None else min(lo + budget, count)
            overlap = (self._starts[lo:hi] < stop) & (self._stops[lo:hi] > first)
            if sign > 0:
                self._overlaps[lo:hi] += overlap
            else:
                self._overlaps[lo:hi] -= overlap
            if budget is not None:
                budget -= hi - lo
            self._cursor = hi if hi < count else 0
            if hi == count:
                del self._changes[0]

    def update_settings(self, settings: EngineSettings) -> None:
        self.settings = settings
        self._refresh_static()
        if self.recent.maxlen != max(settings.recent_count, 1):
            kept = deque(self.recent, maxlen=max(settings.recent_count, 1))
            self.forget()
            self._changes.extend((1, first, stop) for first, stop in kept)
            self.recent = kept

    # ----------------------------------------------------------------- helpers
    def _near_all(self, target: float) -> np.ndarray:
        """The library's candidates nearest ``target`` in mean intensity, whatever their segment."""
        return self._nearest(*self._all_sorted, target)

    def _near(self, segment: int, target: float) -> np.ndarray:
        """The segment's candidates nearest ``target`` in intensity (2 x _NEAR_WIDTH of them)."""
        return self._nearest(*self._sorted[segment], target)

    def _nearest(self, cands: np.ndarray, values: np.ndarray, target: float) -> np.ndarray:
        """The window of ``cands`` (sorted by ``values``) centred on ``target``'s intensity."""
        width = _NEAR_WIDTH
        if len(cands) <= 2 * width:
            return cands
        middle = int(np.searchsorted(values, self.effort_at_rank(target)))
        lo = min(max(middle - width, 0), len(cands) - 2 * width)
        return cands[lo:lo + 2 * width]

    def _allowed(self, current: int, next_segment: int):
        targets, costs, flags = self.db.transitions(current)
        if len(targets) == 0:
            return None
        offsets = self.db.segment_cand_offsets
        inside = (targets >= offsets[next_segment]) & (targets < offsets[next_segment + 1])
        if not inside.any():
            return None
        return (np.asarray(targets[inside], dtype=np.int64), np.asarray(costs[inside], dtype=np.float64),
                np.asarray(flags[inside], dtype=np.float64))

    def _recent_cost(self, candidates: np.ndarray) -> np.ndarray:
        if not self.recent or self.settings.recent_count == 0 or self.settings.recent_penalty == 0.0:
            return np.zeros(len(candidates))
        if self._changes:
            self.catch_up()
        return self.settings.recent_penalty * (self._overlaps[candidates] > 0)

    def _rate_cost(self, candidates: np.ndarray, segment: int) -> np.ndarray:
        m0, m1 = self.db.segments[segment]
        natural = self._frames[candidates] / self.db.fps * np.asarray(self.db.cand_scale)[candidates]
        return _RATE_PENALTY * np.abs(np.log(np.maximum(natural, 1e-3) / max(m1 - m0, 1e-3)))

    def _argmin(self, cost: np.ndarray) -> int:
        """Index of the least cost; exact ties broken by a seeded, tiny noise (reproducible)."""
        n = len(cost)
        if n > len(self._noise):
            return int(np.argmin(cost + _TIE_NOISE * self.rng.random(n)))
        # A fixed table read from a moving start: one slice instead of a call to the generator.
        start = self._noise_at % (len(self._noise) - n + 1)
        self._noise_at += 7919
        return int(np.argmin(cost + self._noise[start:start + n]))


def _undominated(parents: np.ndarray, carry: np.ndarray) -> np.ndarray:
    """Columns ``(K,)`` of the swing matrix ``carry (J - 1, J)`` that can hold its largest product.

    A joint none of whose ancestors is further from it than from one of its children can never
    swing further than that child (the turns are angles, never negative, and the child also turns
    with the joint itself), so its column cannot hold the maximum: dropping it leaves the result
    as it was and the product small (a quarter of the columns with 100 joints, under the size at
    which the BLAS starts threads, which cost more than they save on a box that is busy dancing).
    """
    parents = np.asarray(parents, dtype=np.int64)
    keep = np.ones(carry.shape[1], dtype=bool)
    for child in range(len(parents)):
        joint = int(parents[child])
        if joint >= 0 and keep[joint] and np.all(carry[:, child] >= carry[:, joint]):
            keep[joint] = False
    return np.flatnonzero(keep)


# OpenBLAS hands a matrix product of more than 4 * 65536 multiply-adds to several threads; for the
# shortlist's pop test (64 x 99 x 43 on the 100-joint skeleton) waking them costs twice the product.
_BLAS_THREADS_FROM = 4 * 65536


def _single_threaded_product(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a @ b`` for ``a (n, k)``, ``b (k, m)``, in row blocks each under the BLAS's threading size."""
    rows = max(1, _BLAS_THREADS_FROM // max(a.shape[1] * b.shape[1], 1))
    if len(a) <= rows:
        return a @ b
    return np.concatenate([a[lo:lo + rows] @ b for lo in range(0, len(a), rows)])


def rank_intensity(values: np.ndarray) -> np.ndarray:
    """Values ``(C,)`` mapped to their rank in [0, 1] (ties share the mean rank)."""
    if len(values) < 2:
        return np.full(len(values), 0.5)
    order = np.argsort(values, kind="stable")
    ranks = np.empty(len(values))
    ranks[order] = np.arange(len(values))
    # Equal intensities get one rank: average over each run of ties.
    sorted_values = values[order]
    _, first, counts = np.unique(sorted_values, return_index=True, return_counts=True)
    mean_rank = first + (counts - 1) / 2.0
    ranks[order] = np.repeat(mean_rank, counts)
    return ranks / (len(values) - 1)


def posture_angles(shown: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """Rotation angle (radians) of each joint but the root between ``shown (J, 4)`` and each of
    ``poses (n, J, 4)``: ``(n, J - 1)``."""
    # Each joint's 4-vector dot as one product with a column of ones: the same sums as einsum's
    # (bit for bit), at two thirds of its cost on a shortlist of 64 poses of 100 joints.
    dots = np.abs((poses[:, 1:] * shown[1:].astype(poses.dtype)) @ np.ones(4, dtype=poses.dtype))
    return 2.0 * np.arccos(np.minimum(dots, 1.0, out=dots), out=dots)


def window_effort_range(effort_sum: np.ndarray, starts: np.ndarray, frames: np.ndarray, fps: float,
                        window_s: float, samples_per_candidate: int = 8,
                        percentiles: tuple[float, float] = (5.0, 95.0)) -> tuple[float, float]:
    """The Weight Effort (rad/s) of a calm and of an energetic window of the library: the motion's 0 and 1.

    Eq. 4 matches a change of the motion's intensity against ``alpha`` times a change of the
    user's (on [0, 1], spread by the adaptive range). The motion's scale is linear in W, so that
    eq. 4's differences stay proportional to differences of W (a rank scale would squeeze the
    ends), from the 5th to the 95th percentile of the mean W over windows of ``window_s`` taken
    from every candidate (``samples_per_candidate`` evenly spaced in each).

    Parameters
    ----------
    effort_sum : np.ndarray [shape=(P + 1,)]
        Cumulative sum of the pool's W, starting at 0.
    starts, frames : np.ndarray [shape=(C,)]
        The candidates' first pool frame and length.

    Returns
    -------
    (float, float)
        W at motion intensity 0 and 1 (the second always above the first).
    """
    if len(starts) == 0:
        return 0.0, 1.0
    length = np.clip(np.round(window_s * fps), 1, np.maximum(frames, 1)).astype(np.int64)
    room = np.maximum(frames - length, 0)
    first = starts[:, None] + np.round(np.linspace(0.0, 1.0, samples_per_candidate)[None, :] * room[:, None]).astype(np.int64)
    values = (effort_sum[first + length[:, None]] - effort_sum[first]) / length[:, None]
    low, high = (float(v) for v in np.percentile(values.ravel(), percentiles))
    return low, max(high, low + 1e-6 * max(abs(low), 1.0))


def _bar_seconds(db: SongDatabase) -> float:
    """The song's typical bar (a decision window at ``switch_at = "bar"``), seconds."""
    beats = np.asarray(db.beats, dtype=np.float64)
    if len(beats) < 2:
        return 2.0
    in_bar = np.asarray(db.beat_in_bar)
    downbeats = beats[in_bar == 1] if len(in_bar) == len(beats) else beats[:0]
    if len(downbeats) > 1:
        return float(np.median(np.diff(downbeats)))
    return 4.0 * float(np.median(np.diff(beats)))
