"""Connectivity: identical junction poses cost ~0 whatever the yaw and position; every candidate has a way on."""

from __future__ import annotations

import numpy as np

from appliance.motion import load_bvh, to_y_up
from appliance.motion import quaternions as quat
from appliance.motion.motion import forward_kinematics
from offline_tools.connectivity import ConnectivitySettings, connect, junction_features, pairwise_costs


def features_of(motion, frames, scale=1.0):
    rot = motion.rotations[frames]
    pos = forward_kinematics(rot, motion.root_translation[frames], motion.offsets, motion.parents)
    prev = forward_kinematics(motion.rotations[frames - 1], motion.root_translation[frames - 1],
                              motion.offsets, motion.parents)
    return junction_features(pos, prev, rot[:, 0], motion.fps, np.full(len(frames), scale), 170.0, 0.1)


def turned(motion, yaw, shift):
    """The whole take turned about the vertical and moved across the floor."""
    q = quat.yaw_quaternion(np.array(yaw))
    rotations = motion.rotations.copy()
    rotations[:, 0] = quat.qmul(q, rotations[:, 0])
    moved = motion.slice(0, motion.num_frames)
    moved.rotations = rotations
    moved.root_translation = quat.qrot(q, motion.root_translation) + np.array(shift)
    return moved


def test_same_pose_connects_at_zero_cost_regardless_of_yaw_and_position(modern_bvh):
    motion = to_y_up(load_bvh(modern_bvh))
    frames = np.array([20, 60, 120, 180])
    a = features_of(motion, frames)
    b = features_of(turned(motion, 2.0, [300.0, 0.0, -80.0]), frames)
    cost = pairwise_costs(a, b)
    assert np.abs(np.diag(cost)).max() < 1e-3
    off_diagonal = cost[~np.eye(len(frames), dtype=bool)]
    assert off_diagonal.min() > 0.01  # different poses do differ
    # Height is kept: raising the dancer is a different posture.
    raised = features_of(turned(motion, 0.0, [0.0, 30.0, 0.0]), frames)
    assert np.diag(pairwise_costs(a, raised)).min() > 0.01


def test_velocity_counts_and_scales_with_music_time(modern_bvh):
    motion = to_y_up(load_bvh(modern_bvh))
    frames = np.array([60])
    assert pairwise_costs(features_of(motion, frames, 1.0), features_of(motion, frames, 1.1))[0, 0] > 1e-4


def test_every_candidate_has_a_way_on(rng=np.random.default_rng(3)):
    sizes = [40, 1, 30, 25]
    ends = [rng.normal(size=(n, 12)).astype(np.float32) for n in sizes]
    starts = [rng.normal(size=(n, 12)).astype(np.float32) for n in sizes]
    starts[1][0] = ends[0][5]  # one exact junction
    settings = ConnectivitySettings(threshold=1.0, max_per_candidate=5, chunk_rows=7)
    t = connect(ends, starts, settings)
    total = sum(sizes)
    assert len(t.offsets) == total + 1 and t.offsets[-1] == t.count
    counts = np.diff(t.offsets)
    assert (counts[: total - sizes[-1]] >= 1).all()  # all but the last segment's
    assert (counts[total - sizes[-1]:] == 0).all()
    assert counts.max() <= 5
    first = np.concatenate([[0], np.cumsum(sizes)])
    for c in range(total - sizes[-1]):
        s = np.searchsorted(first, c, side="right") - 1
        lo, hi = t.offsets[c], t.offsets[c + 1]
        targets = t.target[lo:hi]
        assert ((targets >= first[s + 1]) & (targets < first[s + 2])).all()
        assert np.all(np.diff(t.cost[lo:hi]) >= 0)
        cost_row = pairwise_costs(ends[s][c - first[s]][None], starts[s + 1])[0]
        if (cost_row < 1.0).any():
            assert not t.fallback[lo:hi].any() and (t.cost[lo:hi] < 1.0).all()
        else:  # nothing under the threshold: the nearest one, marked
            assert hi - lo == 1 and t.fallback[lo] == 1
            assert t.target[lo] == first[s + 1] + np.argmin(cost_row)
    assert t.fallback.any() and not t.fallback.all()
    exact = t.offsets[5]
    assert t.target[exact] == first[1] and t.cost[exact] < 1e-3
