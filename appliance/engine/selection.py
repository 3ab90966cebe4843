"""Selection of the next motion segment (METHOD.md eq. 4) with a graceful fallback.

Eq. 4 picks, among the candidates allowed to follow the current one, the candidate whose change
of motion intensity best follows the user's change of intensity::

    l* = argmin_l | (I_mc^l(N+1) - I_m(N)) - alpha * (I_usr(N) - I_usr(N-1)) |

written here as ``|I_mc^l - target|`` with ``target = I_m(N) + alpha * dI_usr``, optionally pulled by
``anchor`` towards the user's absolute level. Intensities are on [0, 1]: the user's from the
adaptive range, the motion's as the rank of ``cand_intensity`` among all the database's candidates
(so both are spread evenly over [0, 1] and alpha = 1 means "as much more as the user").

Around eq. 4 the cost also holds the database's junction cost (smoothness), a penalty for frames
used in the last few choices (the dance never loops one clip), and a seeded, tiny random term for
reproducible tie-breaking. When nothing is allowed (no transitions, a segment without candidates)
the choice is free among a shortlist of the best by eq. 4, ranked by posture distance to the pose
that is shown: the engine never freezes.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from ..database import SongDatabase
from .settings import EngineSettings

_FALLBACK_FLAG_COST = 0.3   # a transition kept only because nothing was under the threshold
_RATE_PENALTY = 4.0         # per unit of |log rate| when a candidate plays in a foreign segment
_TIE_NOISE = 1e-6


@dataclass(frozen=True)
class Choice:
    """The outcome of one selection: candidate, its eq.-4 cost and how it was found."""

    candidate: int
    cost: float
    how: str               # "transition", "fallback", "switch", "keep", "start"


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
        self.intensity = rank_intensity(np.asarray(db.cand_intensity, dtype=np.float64))
        costs = np.asarray(db.trans_cost, dtype=np.float64)
        positive = costs[costs > 0]
        self._trans_scale = float(np.median(positive)) if len(positive) else 1.0
        self._starts = np.asarray(db.cand_start, dtype=np.int64)
        self._frames = np.asarray(db.cand_frames, dtype=np.int64)
        self.recent: deque[tuple[int, int]] = deque(maxlen=max(settings.recent_count, 1))
        self.rhythm_misfit = np.zeros(db.num_candidates)
        self.violent = np.zeros(db.num_candidates, dtype=bool)
        self._refresh_static()
        # Each segment's candidates sorted by intensity: a free choice looks only at those near
        # the target (a window of 4 shortlists), so its cost does not grow with the library.
        offsets = np.asarray(db.segment_cand_offsets, dtype=np.int64)
        self._sorted = []
        for s in range(db.num_segments):
            cands = np.arange(offsets[s], offsets[s + 1])
            order = np.argsort(self.intensity[cands], kind="stable")
            self._sorted.append((cands[order], self.intensity[cands][order]))

    def set_violent_frames(self, violent: np.ndarray) -> None:
        """Penalize candidates holding any of the pool's most violent frames ``(P,)`` bool."""
        counts = np.concatenate([[0], np.cumsum(violent)])
        held = counts[self._starts + self._frames] - counts[self._starts + 1]
        self.violent = held > 0
        self._refresh_static()

    def set_motion_beats(self, beats: np.ndarray, snap_fraction: float = 0.45) -> None:
        """Rate each candidate by how many of its segment's beats the time warp can hit.

        A music beat is "reachable" when one of the candidate's motion beats (sorted pool frames),
        mapped onto the segment at the candidate's rate, lies within ``snap_fraction`` of a beat
        period of it: the warp then moves it onto the beat. The misfit is the share of the
        segment's beats left unreached (0 = every beat gets a motion beat). Vectorized over all
        candidates at once, when the engine starts.
        """
        db = self.db
        music = np.asarray(db.beats, dtype=np.float64)
        segments = np.asarray(db.segments, dtype=np.float64)
        owner = np.repeat(np.arange(len(segments)), np.diff(np.asarray(db.segment_cand_offsets)))
        per_segment = np.searchsorted(music, segments[:, 1]) - np.searchsorted(music, segments[:, 0], side="right")
        lo = np.searchsorted(beats, self._starts)
        hi = np.searchsorted(beats, self._starts + self._frames)
        counts = hi - lo
        if len(music) < 2 or counts.sum() == 0:
            self.rhythm_misfit = np.ones(db.num_candidates) * (len(music) > 0)
            self._refresh_static()
            return
        cand = np.repeat(np.arange(len(counts)), counts)
        first = np.repeat(lo - np.concatenate([[0], np.cumsum(counts)[:-1]]), counts)
        frame = beats[np.arange(len(cand)) + first]
        m0, m1 = segments[owner[cand], 0], segments[owner[cand], 1]
        when = m0 + (frame - self._starts[cand]) / np.maximum(self._frames[cand] - 1, 1) * (m1 - m0)
        right = np.clip(np.searchsorted(music, when), 1, len(music) - 1)
        nearest = np.where(np.abs(music[right - 1] - when) <= np.abs(music[right] - when), right - 1, right)
        period = np.median(np.diff(music))
        close = (np.abs(music[nearest] - when) <= snap_fraction * period) & (music[nearest] > m0) & (music[nearest] < m1)
        pairs = np.unique(cand[close].astype(np.int64) * (len(music) + 1) + nearest[close])
        hits = np.bincount(pairs // (len(music) + 1), minlength=db.num_candidates)
        wanted = np.maximum(per_segment[owner], 1)
        self.rhythm_misfit = 1.0 - np.minimum(hits / wanted, 1.0)
        self._refresh_static()

    # ----------------------------------------------------------------- eq. 4
    def target(self, current_intensity: float, user_change: float, user_level: float) -> float:
        """The motion intensity eq. 4 aims at (with the optional pull to the user's level)."""
        aim = current_intensity + self.settings.alpha * user_change
        aim += self.settings.anchor * (user_level - aim)
        return float(np.clip(aim, 0.0, 1.0))

    def eq4_cost(self, candidates: np.ndarray, target: float) -> np.ndarray:
        """``|I_mc^l - target|`` for candidates ``(n,)``, plus the weighted rhythm misfit."""
        return np.abs(self.intensity[candidates] - target) + self._static[candidates]

    def _refresh_static(self) -> None:
        """The parts of a candidate's cost that do not depend on the moment, summed once."""
        self._static = (self.settings.rhythm_weight * self.rhythm_misfit
                        + self.settings.violent_penalty * self.violent)

    # ----------------------------------------------------------------- choices
    def at_boundary(self, current: int, next_segment: int, target: float, shown: np.ndarray,
                    frame_of) -> Choice:
        """The candidate to play in ``next_segment`` after ``current``.

        ``shown`` is the pose at the junction ``(J, 4)``, or a function giving it, and
        ``frame_of(candidates) -> pool frames`` each candidate's frame at that moment; both are
        used only when no transition is allowed.
        """
        allowed = self._allowed(current, next_segment)
        if allowed is not None:
            targets, costs, flags = allowed
            total = (self.eq4_cost(targets, target)
                     + self.settings.transition_weight * costs / self._trans_scale
                     + _FALLBACK_FLAG_COST * flags + self._recent_cost(targets))
            best = self._argmin(total)
            return Choice(int(targets[best]), float(total[best]), "transition")
        return self.free(next_segment, target, shown() if callable(shown) else shown, frame_of, how="fallback")

    def within_segment(self, current: int, segment: int, target: float, shown: np.ndarray,
                       frame_of) -> Choice:
        """Carry on with ``current`` or switch to another candidate of the same segment (bar/beat)."""
        keep_cost = float(self.eq4_cost(np.array([current]), target)[0])
        others = self._near(segment, target)
        others = others[others != current]
        if len(others) == 0:
            return Choice(current, keep_cost, "keep")
        # Posture only adds cost: when even the cheapest by eq. 4 cannot beat carrying on, stop here.
        if (self.eq4_cost(others, target) + self._recent_cost(others)).min() + self.settings.switch_hysteresis >= keep_cost:
            return Choice(current, keep_cost, "keep")
        best = self.free(segment, target, shown, frame_of, how="switch", pool=others)
        if best.cost + self.settings.switch_hysteresis < keep_cost:
            return best
        return Choice(current, keep_cost, "keep")

    def free(self, segment: int, target: float, shown: np.ndarray, frame_of, how: str,
             pool: np.ndarray | None = None) -> Choice:
        """Best of a shortlist by eq. 4 + posture distance to ``shown`` + recent use."""
        rate_cost = 0.0
        if pool is None:
            pool = self._near(segment, target)
        if len(pool) == 0:  # a segment without candidates: borrow any, penalizing a foreign rate
            pool = np.arange(self.db.num_candidates)
            rate_cost = self._rate_cost(pool, segment)
        cost = self.eq4_cost(pool, target) + self._recent_cost(pool) + rate_cost
        keep = min(self.settings.shortlist, len(pool))
        short = np.argpartition(cost, keep - 1)[:keep] if keep < len(pool) else np.arange(len(pool))
        short_cands = pool[short]
        posture = posture_distance(shown, np.asarray(self.db.pool_rotations[frame_of(short_cands)]))
        total = cost[short] + self.settings.pose_weight * posture
        best = self._argmin(total)
        return Choice(int(short_cands[best]), float(total[best]), how)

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
        self.recent.append((start, start + int(self._frames[candidate])))

    def forget(self) -> None:
        self.recent.clear()

    def update_settings(self, settings: EngineSettings) -> None:
        self.settings = settings
        self._refresh_static()
        if self.recent.maxlen != max(settings.recent_count, 1):
            self.recent = deque(self.recent, maxlen=max(settings.recent_count, 1))

    # ----------------------------------------------------------------- helpers
    def _near(self, segment: int, target: float) -> np.ndarray:
        """The segment's candidates nearest ``target`` in intensity (4 shortlists of them)."""
        cands, values = self._sorted[segment]
        width = 4 * self.settings.shortlist
        if len(cands) <= 2 * width:
            return cands
        middle = int(np.searchsorted(values, target))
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
        lo = self._starts[candidates]
        hi = lo + self._frames[candidates]
        used = np.zeros(len(candidates), dtype=bool)
        for start, stop in self.recent:
            used |= (lo < stop) & (hi > start)
        return self.settings.recent_penalty * used

    def _rate_cost(self, candidates: np.ndarray, segment: int) -> np.ndarray:
        m0, m1 = self.db.segments[segment]
        natural = self._frames[candidates] / self.db.fps * np.asarray(self.db.cand_scale)[candidates]
        return _RATE_PENALTY * np.abs(np.log(np.maximum(natural, 1e-3) / max(m1 - m0, 1e-3)))

    def _argmin(self, cost: np.ndarray) -> int:
        return int(np.argmin(cost + _TIE_NOISE * self.rng.random(len(cost))))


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


def posture_distance(shown: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """Mean rotation angle (radians) between ``shown (J, 4)`` and each of ``poses (n, J, 4)``.

    The root joint is left out: its heading is re-aligned at a switch anyway.
    """
    dots = np.abs(np.einsum("jk,njk->nj", shown[1:].astype(poses.dtype), poses[:, 1:]))
    return 2.0 * np.arccos(np.minimum(dots, 1.0)).mean(axis=1)
