"""The dancer faces the viewer: the turn at joins and between them, and the camera's gentle follow."""

from __future__ import annotations

import math

import numpy as np
import pytest

from appliance.database import SongDatabase
from appliance.display.camera import CameraFollow
from appliance.engine import DanceEngine
from appliance.engine.blending import RootAlignment
from appliance.engine.facing import best_turn, facing_yaw, side_joints, turned, wrap
from appliance.motion import Motion
from appliance.motion import quaternions as quat
from engine_fixtures import build_test_database, drifting_clip, real_database


def test_a_turn_about_a_planted_foot_leaves_that_foot_where_it_is():
    align = RootAlignment.matching(np.array([1.0, 0, 0, 0]), np.array([0.3, 1.0, 0.2]),
                                   np.array([math.cos(0.4), 0, math.sin(0.4), 0]), np.array([2.0, 1.0, -1.0]))
    foot = np.array([0.45, 0.0, 0.1])           # world floor point under the planted foot
    again = turned(align, math.radians(70), foot)
    # A point of the incoming segment that align puts on the foot is put there by the turned one too.
    local = np.linalg.solve(align.matrix, foot - align.target) + align.pivot
    assert np.allclose(again.matrix @ (local - again.pivot) + again.target, foot)
    # ... and the heading turned by 70 degrees.
    yaw = lambda q: math.atan2(2 * (q[1] * q[3] + q[0] * q[2]), 1 - 2 * (q[1] ** 2 + q[2] ** 2))  # noqa: E731
    assert math.degrees(wrap(yaw(again.turn) - yaw(align.turn))) == pytest.approx(70.0)


def test_best_turn_minimises_the_mean_angle_from_the_viewer_within_its_limit():
    headings = np.radians([100.0, 110.0, 120.0])
    assert math.degrees(best_turn(headings, math.radians(180))) == pytest.approx(-110.0, abs=8.0)
    assert math.degrees(best_turn(headings, math.radians(45))) == pytest.approx(-45.0)
    # A whole spin: no turn helps, none is made.
    assert best_turn(np.linspace(-math.pi, math.pi, 72, endpoint=False), math.radians(90)) == 0.0


def test_facing_is_read_from_the_body_left_right_line():
    # Left thigh at +X, right at -X: facing +Z (0); turned a quarter left about Y: facing +X (90 deg).
    positions = np.array([[0, 1, 0], [0.1, 0.9, 0], [-0.1, 0.9, 0]], dtype=float)
    assert float(facing_yaw(positions, [1], [2])) == pytest.approx(0.0)
    quarter = positions @ np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]], dtype=float).T   # +90 deg about Y
    assert math.degrees(float(facing_yaw(quarter, [1], [2]))) == pytest.approx(90.0)


def test_the_camera_follows_slowly_and_the_short_way_round():
    camera = CameraFollow()
    for _ in range(30):  # one second towards a dancer turned 170 degrees
        camera.update(math.radians(170), 1 / 30)
    assert 0 < math.degrees(camera.azimuth) <= 15.0 + 1e-6      # at most 15 degrees per second
    back = CameraFollow(math.radians(170))
    back.update(math.radians(-170), 1.0)
    assert math.degrees(back.azimuth) > 170 or math.degrees(back.azimuth) < -170   # through 180, not 0


@pytest.fixture(scope="module")
def salsa_db(tmp_path_factory, shared_data):
    files = sorted((shared_data / "mocap" / "cmu_60_61_salsa").glob("60_*.bvh"))[:4]
    return SongDatabase.load(real_database(tmp_path_factory.mktemp("facing") / "salsa.dbx", files, seconds=40.0))


def _mean_angle(db, steer: bool, seconds: float = 40.0) -> tuple[float, DanceEngine]:
    engine = DanceEngine(db)
    engine.facing.enabled = steer
    left, right = side_joints(db.skeleton())
    angles = [abs(float(wrap(facing_yaw(engine.frame(k / 30).positions, left, right))))
              for k in range(int(seconds * 30))]
    return math.degrees(float(np.mean(angles))), engine


def test_the_engine_keeps_a_salsa_dancer_facing_the_viewer(salsa_db):
    free, _ = _mean_angle(salsa_db, steer=False)
    steered, engine = _mean_angle(salsa_db, steer=True)
    assert engine.facing.turns, "no join turned the dancer"
    assert steered < 45.0 and steered < free - 10.0, (free, steered)


def test_a_dance_whose_heading_drifts_is_kept_facing_the_viewer_without_pops(tmp_path):
    # Every clip turns the same way: the root alignment of each switch carries the heading on, so
    # left alone the dancer goes round and round (mean angle near 90 degrees).
    motions = [drifting_clip(start, rate) for start, rate in ((0, 25), (60, 20), (120, 30), (-90, 15))]
    bounds = np.arange(13) * 2.0
    beats = np.arange(0.25, bounds[-1], 0.5)
    path = build_test_database(tmp_path / "drift.dbx", motions, beats, np.stack([bounds[:-1], bounds[1:]], axis=1),
                               stride=20, song="drifting")
    db = SongDatabase.load(path)
    free, _ = _mean_angle(db, steer=False, seconds=24.0)
    steered, engine = _mean_angle(db, steer=True, seconds=24.0)
    assert free > 60.0, free
    assert steered < 30.0, (free, steered)
    # Turning never moves a joint further in a frame than the clips themselves do (their 99.9th percentile).
    from offline_tools.evaluate import library_motion_stats

    limit = library_motion_stats(db, 30.0)["step_p999"]
    engine = DanceEngine(db)
    poses = np.array([engine.frame(k / 30).positions for k in range(24 * 30)])
    steps = np.linalg.norm(np.diff(poses, axis=0), axis=2).max(axis=1)
    assert steps.max() <= 1.05 * limit, (steps.max(), limit)
