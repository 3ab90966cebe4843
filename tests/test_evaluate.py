"""``dancebox-build eval``: the measures on known inputs, then the command on a real render."""

from __future__ import annotations

import json

import numpy as np
import pytest

from appliance.cli import main as dancebox
from offline_tools.cli import main as dancebox_build
from offline_tools.evaluate import beat_alignment, foot_skating, kinematic_beats
from engine_fixtures import synthetic_database


def test_beat_alignment_known_answers():
    beats = np.arange(1.0, 9.0, 0.5)
    assert beat_alignment(beats, beats, 0.05) == pytest.approx(1.0)
    assert beat_alignment(beats, beats + 0.05, 0.05) == pytest.approx(np.exp(-0.5))
    # Half the beats matched exactly, the others far away.
    half = beat_alignment(beats, beats[::2], 0.05)
    assert half == pytest.approx(0.5 + 0.5 * np.exp(-0.5 ** 2 / (2 * 0.05 ** 2)), abs=1e-12)
    assert beat_alignment(beats, np.zeros(0), 0.05) == 0.0


def test_kinematic_beats_are_the_stillest_moments():
    fps, period = 60.0, 0.5
    t = np.arange(int(6 * fps)) / fps
    # A joint swinging sinusoidally stops at the extremes: every half period, at t = k * 0.25 + 0.125.
    x = np.sin(2 * np.pi * t / period)
    positions = np.zeros((len(t), 2, 3))
    positions[:, 1, 0] = x
    found = kinematic_beats(positions, fps)
    expected = np.arange(0.125, 5.9, 0.25)
    inner = found[(found > 0.3) & (found < 5.6)]
    nearest = np.min(np.abs(inner[:, None] - expected[None, :]), axis=1)
    assert len(inner) >= 18 and nearest.max() <= 1.5 / fps


def test_foot_skating_is_zero_for_planted_feet_and_grows_with_sliding():
    fps = 60.0
    frames = 120
    positions = np.zeros((frames, 2, 3))
    positions[:, 1, 1] = 0.0   # a foot on the floor
    assert foot_skating(positions, fps, [1], 1.0) == 0.0
    positions[:, 1, 0] = np.arange(frames) * 0.2 / fps   # sliding at 0.2 heights per second
    assert foot_skating(positions, fps, [1], 1.0) == pytest.approx(0.2, rel=1e-6)


def test_eval_command_scores_a_render(tmp_path, capsys):
    db = synthetic_database(tmp_path / "song.dbx")
    dance, log = tmp_path / "dance.bvh", tmp_path / "log.jsonl"
    rng = np.random.default_rng(0)
    t = np.arange(800) / 100.0
    sigma = np.where((t > 2.5) & (t < 5.5), 0.9, 0.03)
    g = np.array([0.0, 1.0, 0.0]) + rng.normal(size=(len(t), 3)) * sigma[:, None]
    from appliance.sensors import recording
    from offline_tools.sensor_take import make_take

    header, records = make_take(np.clip(g, -3, 3), "csv", 100.0)
    recording.write_take(tmp_path / "take.jsonl", header, records)
    take = f"replay://{tmp_path / 'take.jsonl'}"
    assert dancebox(["render", "--db", str(db), "--sensor", take, "--out", str(dance), "--log", str(log),
                     "--set", "switch_at=beat"]) == 0
    capsys.readouterr()
    assert dancebox_build(["eval", "--db", str(db), "--dance", str(dance), "--sensor", take,
                           "--log", str(log), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["sigma_s"] == 0.05 and 0.0 <= report["beat_alignment"] <= 1.0
    assert report["baseline_random"]["excerpts"] > 0
    assert report["joint_jump_max"] > 0 and report["library_joint_step_p999"] > 0
    assert report["response"]["windows"] >= 4
    assert report["response"]["pearson_lag1"] is None or -1.0 <= report["response"]["pearson_lag1"] <= 1.0


def test_eval_refuses_a_dance_of_another_skeleton(tmp_path, capsys, salsa_bvh):
    db = synthetic_database(tmp_path / "song.dbx")
    assert dancebox_build(["eval", "--db", str(db), "--dance", str(salsa_bvh)]) == 2
    assert "joints" in capsys.readouterr().err


def test_the_response_is_measured_by_weight_effort_and_by_plain_mean_joint_speed():
    """A dance whose only change with the visitor is in a finger: eq. 1 gives fingers no weight, so
    its Weight Effort does not follow the visitor, while the plain mean joint angular speed (an
    outside scorer's measure, every joint alike) follows a bar later."""
    from types import SimpleNamespace

    from appliance.motion import Motion
    from appliance.motion import quaternions as quat
    from engine_fixtures import BODY
    from offline_tools.evaluate import intensity_response

    rng = np.random.default_rng(3)
    fps, bar_s, bars = 60.0, 2.0, 14
    lively = rng.random(bars) < 0.5                       # the visitor, bar by bar
    body_speed = rng.uniform(0.8, 1.2, bars)              # the body, on its own (rad/s)
    finger_speed = np.concatenate([[0.0], np.where(lively[:-1], 12.0, 0.5)])   # a bar behind
    t = np.arange(int(bars * bar_s * fps)) / fps
    bar = np.minimum((t // bar_s).astype(int), bars - 1)
    skeleton = BODY + [("left_index1", 9, (0.05, 0, 0))]
    rotations = np.tile(np.array([1.0, 0, 0, 0]), (len(t), len(skeleton), 1))
    body_angle = np.cumsum(body_speed[bar]) / fps          # a steady turn: its speed is exact
    finger_angle = np.cumsum(finger_speed[bar]) / fps
    for j in range(1, len(BODY)):
        rotations[:, j] = quat.from_axis_angle(np.broadcast_to([0.0, 0.0, 1.0], (len(t), 3)), body_angle)
    rotations[:, -1] = quat.from_axis_angle(np.broadcast_to([1.0, 0.0, 0.0], (len(t), 3)), finger_angle)
    dance = Motion(joint_names=[n for n, _, _ in skeleton], parents=np.array([p for _, p, _ in skeleton]),
                   offsets=np.array([o for _, _, o in skeleton], dtype=float), rotations=rotations,
                   root_translation=np.tile([0.0, 0.95, 0.0], (len(t), 1)), frame_time=1.0 / fps,
                   end_site_parents=np.array([len(skeleton) - 1]), end_site_offsets=np.array([[0.03, 0, 0]]))
    beats = np.arange(0.0, bars * bar_s, bar_s / 4)
    db = SimpleNamespace(beats=beats, beat_in_bar=np.tile([1, 2, 3, 4], bars))
    ts = np.arange(int(bars * bar_s * 100)) / 100.0
    sigma = np.where(lively[np.minimum((ts // bar_s).astype(int), bars - 1)], 1.0, 0.03)
    samples = np.column_stack([ts, rng.normal(size=len(ts)) * sigma, 1.0 + rng.normal(size=len(ts)) * sigma,
                               rng.normal(size=len(ts)) * sigma])
    response = intensity_response(db, dance, 0.0, samples, None)
    assert response["windows_from"] == "bars" and response["windows"] == bars
    assert response["pearson_lag1_mean_speed"] > 0.9
    assert response["pearson_lag1_bars_mean_speed"] == pytest.approx(response["pearson_lag1_mean_speed"])
    assert abs(response["pearson_lag1"]) < 0.5
