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


def junction_feature_rows(rotations: np.ndarray, root: np.ndarray, offsets: np.ndarray, parents: np.ndarray,
                          fps: float, scale: np.ndarray, height: float, velocity_weight: float
                          ) -> tuple[np.ndarray, np.ndarray]:
    """End and start features of candidates from their 4 junction frames, in one compiled pass.

    The same numbers as :func:`junction_features` on ``forward_kinematics`` of those frames (the end
    at the last frame, velocity from the one before; the start at the first frame, velocity from
    the one after), without a library's worth of temporary arrays.

    Parameters
    ----------
    rotations : np.ndarray [shape=(n, 4, K, 4)]
        Local rotations at frames last-1, last, first, first+1 of each candidate.
    root : np.ndarray [shape=(n, 4, 3)]
        Root positions (Y up) at those frames.
    offsets : np.ndarray [shape=(K, 3)]
    parents : np.ndarray [shape=(K,), dtype=int]
        The skeleton's joints (parents before children, -1 for the root).
    fps, scale, height, velocity_weight
        As for :func:`junction_features`.

    Returns
    -------
    ends, starts : np.ndarray [shape=(n, 6 * K)], float32
    """
    n, _, joints, _ = rotations.shape
    rotations = np.ascontiguousarray(rotations, dtype=np.float64)
    unturn = [quat.yaw_quaternion(-quat.yaw_of(rotations[:, f, 0], up=1), up=1) for f in (1, 2)]
    ends = np.empty((n, 6 * joints), dtype=np.float32)
    starts = np.empty((n, 6 * joints), dtype=np.float32)
    _kernels().junction_rows(rotations, np.ascontiguousarray(root, dtype=np.float64),
                             np.ascontiguousarray(offsets, dtype=np.float64), np.asarray(parents, dtype=np.int64),
                             unturn[0], unturn[1], fps * np.asarray(scale, dtype=float), float(height),
                             velocity_weight / height, float(np.sqrt(joints)), ends, starts)
    return ends, starts


def pairwise_costs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Euclidean distances ``(len(a), len(b))`` between feature rows, via one matrix product."""
    # float32 product: features are O(1) and costs of interest O(0.01-0.1), far above its rounding.
    a32, b32 = np.asarray(a, dtype=np.float32), np.asarray(b, dtype=np.float32)
    squared = (np.einsum("ij,ij->i", a32, a32)[:, None] + np.einsum("ij,ij->i", b32, b32)[None, :]
               - 2.0 * (a32 @ b32.T))
    return np.sqrt(np.maximum(squared, 0.0))


def _kernels():
    from .numba_guard import import_compiled

    return import_compiled("offline_tools._build_kernels")


def cheapest_under(a: np.ndarray, b: np.ndarray, threshold: float, limit: int
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per row of the costs ``pairwise_costs(a, b)``, the entries under ``threshold`` (at most ``limit``,
    cheapest first, equal costs by column), else the row's minimum, marked as a fallback.

    Only the matrix product is a whole ``(len(a), len(b))`` array: costs, the test and the few
    sorts happen row by row in one compiled pass (numpy's temporaries of a 1300 x 1300 block, its
    ``nonzero`` and its sort of every entry under the threshold cost ten times more).

    Returns
    -------
    rows, cols : np.ndarray [shape=(T,), dtype=int64]
        Sorted by row, then cost.
    costs : np.ndarray [shape=(T,), dtype=float32]
        The same bits as ``pairwise_costs``.
    fallback : np.ndarray [shape=(T,), dtype=uint8]
    """
    a32, b32 = np.asarray(a, dtype=np.float32), np.asarray(b, dtype=np.float32)
    products = np.ascontiguousarray(a32 @ b32.T)
    a_norms = np.einsum("ij,ij->i", a32, a32)
    b_norms = np.einsum("ij,ij->i", b32, b32)
    width = max(1, min(limit, len(b32)))
    cols = np.empty((len(a32), width), dtype=np.int64)
    costs = np.empty((len(a32), width), dtype=np.float32)
    fallback = np.empty(len(a32), dtype=np.uint8)
    counts = _kernels().cheapest_under(products, a_norms, b_norms, np.float32(threshold), width, cols, costs,
                                       fallback)
    kept = np.arange(width)[None, :] < counts[:, None]
    rows = np.repeat(np.arange(len(a32), dtype=np.int64), counts)
    return rows, cols[kept], costs[kept], np.repeat(fallback, counts)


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
            block = ends[s][lo:lo + settings.chunk_rows]
            rows, cols, kept_cost, fallback = cheapest_under(block, starts[s + 1], settings.threshold,
                                                             settings.max_per_candidate)
            per_candidate[first[s] + lo: first[s] + lo + len(block)] = np.bincount(rows, minlength=len(block))
            targets.append(first[s + 1] + cols)
            costs.append(kept_cost)
            fallbacks.append(fallback)
    offsets = np.concatenate([[0], np.cumsum(per_candidate)]).astype(np.int64)
    cat = (lambda parts, dtype: np.concatenate(parts).astype(dtype) if parts else np.zeros(0, dtype))
    return Transitions(offsets=offsets, target=cat(targets, np.int64), cost=cat(costs, np.float64),
                       fallback=cat(fallbacks, np.uint8))
