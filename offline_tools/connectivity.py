"""Stage 4: which candidate of music segment N may follow which candidate of segment N+1.

At the junction the last frame of candidate a is compared with the first frame of candidate b.
Both are described on the database skeleton by a feature vector of

- posture: joint positions relative to the root, turned so that the root faces +Z (the root's yaw
  and horizontal position removed: the engine re-aligns them at every transition), over the joints
  eq. 1 counts (fingers, twist bones and face left out), divided by the figure height;
- velocity: the same joints' world velocities in the root's heading frame, in figure heights per
  second of *music* time (source velocity x the candidate's time scale), times ``velocity_weight``
  seconds (0.1 s: a difference of 1 height/s weighs like an offset of 0.1 height).

The cost of a pair is the Euclidean distance of the two vectors divided by sqrt(joints): an RMS
per joint in figure heights. All pairs of two consecutive segments form one C_N x C_N+1 matrix,
computed in row chunks to bound memory. A pair is kept when its cost is under ``threshold`` (the
``max_per_candidate`` cheapest at most); a candidate with none keeps its nearest one, marked as a
fallback, so every candidate but those of the last segment has a way on.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from appliance.errors import AnalysisError
from appliance.motion import quaternions as quat


@dataclass(frozen=True)
class ConnectivitySettings:
    """Choices of the junction test.

    Attributes
    ----------
    threshold : float
        Maximum junction cost kept, in figure heights (RMS per joint).
    velocity_weight : float
        Seconds that convert a velocity difference into a position difference.
    max_per_candidate : int
        Most transitions kept from one candidate (the cheapest).
    chunk_rows : int
        Rows of the cost matrix computed at a time.
    """

    threshold: float = 0.08
    velocity_weight: float = 0.1
    max_per_candidate: int = 64
    chunk_rows: int = 2048

    def __post_init__(self) -> None:
        if self.threshold <= 0 or self.velocity_weight < 0 or self.max_per_candidate < 1 or self.chunk_rows < 1:
            raise AnalysisError(f"invalid connectivity settings: {self}")


@dataclass
class Transitions:
    """Ways on from every candidate; candidate c owns ``[offsets[c], offsets[c+1])``.

    Attributes
    ----------
    offsets : np.ndarray [shape=(C+1,), dtype=int64]
    target : np.ndarray [shape=(T,), dtype=int64]
        Global index of the following candidate (of the next segment), cheapest first.
    cost : np.ndarray [shape=(T,)]
    fallback : np.ndarray [shape=(T,), dtype=uint8]
        1 where nothing was under the threshold and the nearest was kept.
    """

    offsets: np.ndarray
    target: np.ndarray
    cost: np.ndarray
    fallback: np.ndarray

    @property
    def count(self) -> int:
        return len(self.target)


def junction_features(positions: np.ndarray, previous: np.ndarray, root_rotation: np.ndarray, fps: float,
                      scale: np.ndarray, height: float, velocity_weight: float) -> np.ndarray:
    """Feature vectors of junction frames (see the module docstring).

    Parameters
    ----------
    positions : np.ndarray [shape=(n, J, 3)]
        World joint positions (Y up) at the junction frames, root first.
    previous : np.ndarray [shape=(n, J, 3)]
        Positions one source frame earlier (for the velocity).
    root_rotation : np.ndarray [shape=(n, 4)]
        World rotation of the root at the junction frames.
    fps : float
        Source frame rate.
    scale : np.ndarray [shape=(n,)]
        Time scale of each candidate (music-time velocity = source velocity x scale).
    height : float
        Figure height, the unit of every distance.
    velocity_weight : float
        Seconds per unit of velocity difference.

    Returns
    -------
    np.ndarray [shape=(n, 6 * J)], float32, already divided by sqrt(J).
    """
    n, joints, _ = positions.shape
    unturn = quat.yaw_quaternion(-quat.yaw_of(root_rotation, up=1), up=1)[:, None, :]  # (n,1,4)
    relative = positions.copy()
    relative[..., 0] -= positions[:, :1, 0]
    relative[..., 2] -= positions[:, :1, 2]  # the root's height stays: a crouch is not a stand
    posture = quat.qrot(np.broadcast_to(unturn, (n, joints, 4)), relative) / height
    velocity = (positions - previous) * (fps * np.asarray(scale, dtype=float)[:, None, None])
    velocity = quat.qrot(np.broadcast_to(unturn, (n, joints, 4)), velocity) * (velocity_weight / height)
    feature = np.concatenate([posture.reshape(n, -1), velocity.reshape(n, -1)], axis=1)
    return (feature / np.sqrt(joints)).astype(np.float32)


def pairwise_costs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Euclidean distances ``(len(a), len(b))`` between feature rows, via one matrix product."""
    # float32 product: features are O(1) and costs of interest O(0.01-0.1), far above its rounding.
    a32, b32 = np.asarray(a, dtype=np.float32), np.asarray(b, dtype=np.float32)
    squared = (np.einsum("ij,ij->i", a32, a32)[:, None] + np.einsum("ij,ij->i", b32, b32)[None, :]
               - 2.0 * (a32 @ b32.T))
    return np.sqrt(np.maximum(squared, 0.0))


def _cheapest_under(cost: np.ndarray, threshold: float, limit: int
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per row, the entries under ``threshold`` (at most ``limit``, cheapest first), else the row's minimum.

    Returns ``rows, cols, costs, fallback`` sorted by row then cost. Only the few entries under the
    threshold are sorted, never whole rows.
    """
    rows, cols = np.nonzero(cost < threshold)
    values = cost[rows, cols]
    empty = np.ones(len(cost), dtype=bool)
    empty[rows] = False
    lonely = np.flatnonzero(empty)
    nearest = np.argmin(cost[lonely], axis=1) if len(lonely) else np.zeros(0, dtype=np.int64)
    rows = np.concatenate([rows, lonely])
    cols = np.concatenate([cols, nearest])
    values = np.concatenate([values, cost[lonely, nearest]])
    fallback = np.concatenate([np.zeros(len(values) - len(lonely), np.uint8), np.ones(len(lonely), np.uint8)])
    order = np.lexsort((values, rows))
    rows, cols, values, fallback = rows[order], cols[order], values[order], fallback[order]
    starts = np.searchsorted(rows, np.arange(len(cost)))
    keep = (np.arange(len(rows)) - starts[rows]) < limit
    return rows[keep], cols[keep], values[keep], fallback[keep]


def connect(ends: list[np.ndarray], starts: list[np.ndarray], settings: ConnectivitySettings = ConnectivitySettings()
            ) -> Transitions:
    """Transitions between the candidates of consecutive segments.

    Parameters
    ----------
    ends : list of np.ndarray [shape=(C_s, D)]
        Junction features of the last frame of each candidate of segment s, in candidate order.
    starts : list of np.ndarray [shape=(C_s, D)]
        Features of the first frame of each candidate of segment s.

    Returns
    -------
    Transitions
        Indexed by the global candidate index (segments in order, candidates in order).
    """
    sizes = [len(e) for e in ends]
    first = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    per_candidate = np.zeros(first[-1], dtype=np.int64)
    targets, costs, fallbacks = [], [], []
    for s in range(len(ends) - 1):
        if sizes[s] == 0:
            continue
        if sizes[s + 1] == 0:
            raise AnalysisError(f"music segment {s + 1} has no candidates: segment {s} cannot be connected")
        for lo in range(0, sizes[s], settings.chunk_rows):
            cost = pairwise_costs(ends[s][lo:lo + settings.chunk_rows], starts[s + 1])
            rows, cols, kept_cost, fallback = _cheapest_under(cost, settings.threshold, settings.max_per_candidate)
            per_candidate[first[s] + lo: first[s] + lo + len(cost)] = np.bincount(rows, minlength=len(cost))
            targets.append(first[s + 1] + cols)
            costs.append(kept_cost)
            fallbacks.append(fallback)
    offsets = np.concatenate([[0], np.cumsum(per_candidate)]).astype(np.int64)
    cat = (lambda parts, dtype: np.concatenate(parts).astype(dtype) if parts else np.zeros(0, dtype))
    return Transitions(offsets=offsets, target=cat(targets, np.int64), cost=cat(costs, np.float64),
                       fallback=cat(fallbacks, np.uint8))
