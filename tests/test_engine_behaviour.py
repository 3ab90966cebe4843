"""The engine as the daemon drives it: continuity, determinism, fallback, sensor loss, settings."""

from __future__ import annotations

import numpy as np
import pytest

from appliance.database import SongDatabase
from appliance.engine import DECISION_LOG_LENGTH, DanceEngine, EngineSettings, PoseFrame
from appliance.errors import ConfigError
from engine_fixtures import real_database, synthetic_database


@pytest.fixture(scope="module")
def synthetic_db(tmp_path_factory) -> SongDatabase:
    return SongDatabase.load(synthetic_database(tmp_path_factory.mktemp("db") / "syn.dbx"))


@pytest.fixture(scope="module")
def stranded_db(tmp_path_factory) -> SongDatabase:
    """No transitions at all: every boundary is a fallback."""
    path = tmp_path_factory.mktemp("db") / "stranded.dbx"
    return SongDatabase.load(synthetic_database(path, with_transitions=False, segments=6))


@pytest.fixture(scope="module")
def salsa_db(tmp_path_factory, shared_data) -> SongDatabase:
    files = sorted((shared_data / "mocap" / "cmu_60_61_salsa").glob("*.bvh"))[:2]
    path = tmp_path_factory.mktemp("db") / "salsa.dbx"
    return SongDatabase.load(real_database(path, files, seconds=16.0, max_frames=1200, stride=20))


def calm_energetic_calm(seconds: float, rate: float = 100.0, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.arange(int(seconds * rate)) / rate
    sigma = np.where((t > seconds / 3) & (t < 2 * seconds / 3), 1.0, 0.04)
    accel = np.array([0.0, 1.0, 0.0]) + rng.normal(size=(len(t), 3)) * sigma[:, None]
    return np.column_stack([t, accel])


def alternating(seconds: float, every_s: float = 2.0, rate: float = 100.0, seed: int = 0) -> np.ndarray:
    """Calm and energetic in turn, ``every_s`` each (the visitor keeps changing: many switches)."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(seconds * rate)) / rate
    sigma = np.where((t // every_s) % 2 == 1, 1.0, 0.04)
    accel = np.array([0.0, 1.0, 0.0]) + rng.normal(size=(len(t), 3)) * sigma[:, None]
    return np.column_stack([t, accel])


def run(db, seconds, fps=60.0, samples=None, settings=None, seed=0):
    engine = DanceEngine(db, settings=settings or EngineSettings(), seed=seed)
    if samples is None:
        engine.set_sensor_present(False)
    frames, fed = [], 0
    for k in range(int(seconds * fps)):
        t = k / fps
        if samples is not None:
            upto = int(np.searchsorted(samples[:, 0], t, side="right"))
            engine.push_samples(samples[fed:upto])
            fed = upto
        frames.append(engine.frame(t))
    return engine, frames


def test_frames_have_the_promised_shape(synthetic_db):
    engine, frames = run(synthetic_db, 1.0)
    f = frames[-1]
    assert isinstance(f, PoseFrame)
    joints = len(synthetic_db.parents)
    assert f.rotations.shape == (joints, 4) and f.root.shape == (3,) and f.positions.shape == (joints, 3)
    assert 0.0 <= f.user_intensity <= 1.0 and 0.0 <= f.motion_intensity <= 1.0
    assert isinstance(f.clip, str) and f.d > 0
    np.testing.assert_allclose(np.linalg.norm(f.rotations, axis=1), 1.0, atol=1e-9)


def test_same_inputs_give_the_same_dance(salsa_db):
    samples = calm_energetic_calm(16.0)
    a, frames_a = run(salsa_db, 16.0, samples=samples)
    b, frames_b = run(salsa_db, 16.0, samples=samples)
    assert list(a.decisions) == list(b.decisions)
    for fa, fb in zip(frames_a, frames_b):
        np.testing.assert_array_equal(fa.positions, fb.positions)


def test_dance_is_continuous_across_every_switch(salsa_db):
    # Decisions at every beat and a visitor who keeps changing: many switches, inside segments and
    # at their ends, to look across.
    engine, frames = run(salsa_db, 16.0, fps=120.0, samples=alternating(16.0),
                         settings=EngineSettings(switch_at="beat"))
    positions = np.stack([f.positions for f in frames])
    steps = np.linalg.norm(np.diff(positions, axis=0), axis=2).max(axis=1)
    library = np.asarray(salsa_db.pool_rotations)  # the library's own motion at its frame rate
    skeleton = salsa_db.skeleton(library[:1200].astype(np.float64), np.asarray(salsa_db.pool_root[:1200], dtype=np.float64))
    own = np.linalg.norm(np.diff(skeleton.world_positions(), axis=0), axis=2).max(axis=1) * salsa_db.fps / 120.0
    assert steps.max() <= np.percentile(own, 99.9) * 1.5
    switches = [d["t"] for d in engine.decisions if d["how"] in ("transition", "switch", "fallback")]
    assert len(switches) >= 3
    # The root never jumps across the floor: the largest horizontal root step stays a walking step.
    roots = np.stack([f.root for f in frames])
    floor_steps = np.linalg.norm(np.diff(roots[:, [0, 2]], axis=0), axis=1)
    assert floor_steps.max() * 120.0 < 3.0 * 1.0   # under 3 m/s for a metre-scale skeleton


def test_a_switch_inside_a_segment_is_prepared_before_its_bar_and_plays_on_it(salsa_db, monkeypatch):
    # A bar's decision comes _INSIDE_LEAD_S early; the segment it switches to is prepared on the
    # frames after it, not inside the decision, and starts on the very frame that reaches the bar.
    from appliance.engine import engine as engine_module

    prepared, deciding = [], [False]
    prepare, decide = DanceEngine._prepare, DanceEngine._decide

    def counted_prepare(self, *args, **kwargs):
        prepared.append(deciding[0])
        return prepare(self, *args, **kwargs)

    def flagged_decide(self, *args, **kwargs):
        deciding[0] = True
        try:
            decide(self, *args, **kwargs)
        finally:
            deciding[0] = False

    monkeypatch.setattr(DanceEngine, "_prepare", counted_prepare)
    monkeypatch.setattr(DanceEngine, "_decide", flagged_decide)
    # Scheduled decisions only: a reaction to the visitor comes on the beat itself, not a lead before.
    engine, frames = run(salsa_db, 32.0, samples=alternating(32.0, every_s=1.0),   # the 16 s song twice
                         settings=EngineSettings(switch_at="beat", switch_hysteresis=0.0, react_change=0.0))
    beats, period = np.asarray(salsa_db.beats), float(salsa_db.segments[-1][1])
    switches = [d for d in engine.decisions if d["how"] == "switch" and d["kind"] == "beat"]
    assert len(switches) >= 3
    lead = engine_module._INSIDE_LEAD_S
    for d in switches:
        loop = (d["t"] + lead) // period * period
        bar = loop + beats[np.argmin(np.abs(loop + beats - (d["t"] + lead)))]
        assert abs(bar - d["t"] - lead) < 1e-6   # decided a lead before a beat
        # The candidate it chose is on screen from the first frame at or after that beat, not before.
        first = next(i for i, f in enumerate(frames) if f.t >= bar - 1e-9)
        assert frames[first].candidate == d["candidate"] and frames[first - 1].candidate != d["candidate"]
    # No switch inside a segment was prepared inside its decision (a segment's start is, once).
    assert prepared.count(True) <= 1 and prepared.count(False) >= len(switches)


def test_fallback_never_freezes_nor_loops_one_clip(stranded_db):
    engine, frames = run(stranded_db, 24.0 * 2, fps=30.0)
    how = [d["how"] for d in engine.decisions if d["kind"] == "segment"]
    assert how and all(h == "fallback" for h in how)
    chosen = [d["candidate"] for d in engine.decisions if d["kind"] == "segment"]
    assert all(a != b for a, b in zip(chosen, chosen[1:]))
    ranges = [(d["start_frame"], d["start_frame"] + d["frames"]) for d in engine.decisions if d["kind"] == "segment"]
    for previous, current in zip(ranges, ranges[1:]):
        assert not (current[0] < previous[1] and current[1] > previous[0])   # no replay of the frames just used
    positions = np.stack([f.positions for f in frames])
    moving = np.linalg.norm(np.diff(positions, axis=0), axis=2).max(axis=1)
    window = 15  # half a second
    still = np.convolve(moving < 1e-6, np.ones(window), mode="valid")
    assert still.max() < window    # never half a second without motion


def test_user_intensity_steers_the_motion(salsa_db):
    engine, _ = run(salsa_db, 16.0, samples=calm_energetic_calm(16.0))
    rows = [d for d in engine.decisions if d["how"] != "start"]
    t = np.array([d["t"] for d in rows])
    aim = np.array([d["target"] for d in rows])
    energetic = (t > 16 / 3 + 1.0) & (t < 2 * 16 / 3 + 0.5)
    assert aim[energetic].mean() > aim[~energetic].mean() + 0.2
    d = np.array([d["d"] for d in rows])
    assert d.max() > 1.0 and d.min() < 1.0


def test_sensor_loss_goes_neutral(synthetic_db):
    engine = DanceEngine(synthetic_db, settings=EngineSettings(neutral_intensity=0.3))
    engine.push_samples(calm_energetic_calm(3.0))
    engine.frame(0.0)
    engine.set_sensor_present(False)
    frame = engine.frame(1.0)
    assert frame.user_intensity == pytest.approx(0.3)


def test_decision_log_is_bounded_and_restart_keeps_dancing(synthetic_db):
    engine = DanceEngine(synthetic_db, settings=EngineSettings(switch_at="beat"))
    assert engine.decisions.maxlen == DECISION_LOG_LENGTH
    seen = []
    engine.on_decision = seen.append
    last = None
    for k in range(0, 60 * 20):  # 20 s of an 8 s song: it loops on its own
        last = engine.frame(k / 60.0)
    assert len(seen) > 20
    before = last.positions.copy()
    engine.restart(0.0)
    again = engine.frame(0.0)
    # Restarting blends from the pose shown: no jump at the restart.
    assert np.abs(again.positions - before).max() < 1e-6 + 0.05 * np.ptp(before)


def test_live_settings_are_validated(synthetic_db):
    engine = DanceEngine(synthetic_db)
    engine.update_settings(alpha=2.0, switch_at="segment")
    assert engine.settings.alpha == 2.0
    with pytest.raises(ConfigError, match="beta"):
        engine.update_settings(beta=-1.0)
    with pytest.raises(ConfigError, match="did you mean 'margin_s'"):
        engine.update_settings(margins=0.5)
    engine.frame(0.5)


def test_all_settings_at_once_as_the_daemon_sends_them(synthetic_db):
    engine = DanceEngine(synthetic_db)
    engine.frame(0.0)
    wanted = EngineSettings(warp_keys="keyframes", beat_snap_fraction=0.2, switch_at="beat").as_dict()
    engine.update_settings(**wanted)
    assert engine.settings.as_dict() == wanted
    np.testing.assert_array_equal(engine._keyframes, np.sort(synthetic_db.pool_keyframes))
    for k in range(1, 120):
        engine.frame(k / 60.0)
    engine.recalibrate()
    assert engine.frame(2.1).user_intensity == pytest.approx(engine.settings.neutral_intensity)


def test_memory_stays_flat_over_a_long_run(synthetic_db):
    import tracemalloc
    from collections import deque

    engine = DanceEngine(synthetic_db, settings=EngineSettings(switch_at="beat"))
    engine.decisions = deque(maxlen=32)   # the bound under test, small enough to fill quickly
    rng = np.random.default_rng(3)

    def play(start_s: float, seconds: float, fps: float = 10.0) -> None:
        for k in range(int(seconds * fps)):
            t = start_s + k / fps
            engine.push_samples(np.array([[t, *rng.normal(0.0, 0.3, 3)]]))
            engine.frame(t)

    play(0.0, 30.0)
    tracemalloc.start()
    before = tracemalloc.get_traced_memory()[0]
    play(30.0, 150.0)        # 15 passes of the looping 8 s song, about 300 decisions
    grown = tracemalloc.get_traced_memory()[0] - before
    tracemalloc.stop()
    assert len(engine.decisions) == 32
    assert grown < 64 * 1024, f"memory grew by {grown} bytes"


@pytest.mark.parametrize("changes", [
    {"max_warp": 0.1}, {"max_warp": 0.4, "beat_snap_fraction": 0.3},
    {"blend_s": 0.2, "window_min_s": 2.0}, {"range_low_pct": 30.0, "range_tau_s": 20.0, "switch_at": "beat"},
    {"beat_ease": 0.3}, {"plain_share": 1.0}, {"plain_share": 0.4},
])
def test_a_live_settings_change_leaves_the_engine_as_a_fresh_one(synthetic_db, changes):
    """update_settings re-derives all a fresh engine derives: same speed caps, costs, schedule, frames."""
    live = DanceEngine(synthetic_db)
    live.update_settings(**changes)
    fresh = DanceEngine(synthetic_db, settings=EngineSettings().updated(**changes))
    np.testing.assert_array_equal(live._d_cap, fresh._d_cap)
    np.testing.assert_array_equal(live.selector._static, fresh.selector._static)
    np.testing.assert_array_equal(live._schedule, fresh._schedule)
    np.testing.assert_array_equal(live.user._prior, fresh.user._prior)
    samples = calm_energetic_calm(6.0)
    fed = 0
    for k in range(int(6.0 * 30)):
        t = k / 30.0
        upto = int(np.searchsorted(samples[:, 0], t, side="right"))
        live.push_samples(samples[fed:upto])
        fresh.push_samples(samples[fed:upto])
        fed = upto
        a, b = live.frame(t), fresh.frame(t)
        np.testing.assert_array_equal(a.positions, b.positions)
    assert list(live.decisions) == list(fresh.decisions)


def test_a_live_max_warp_change_moves_the_speed_caps(salsa_db):
    engine = DanceEngine(salsa_db)
    before = engine._d_cap.copy()
    engine.update_settings(max_warp=0.5)
    assert (engine._d_cap <= before).all() and (engine._d_cap < before).any()
    np.testing.assert_array_equal(engine._d_cap, DanceEngine(salsa_db, EngineSettings(max_warp=0.5))._d_cap)


def test_how_many_seams_the_pool_has_does_not_change_the_dance(salsa_db):
    """Selection prices speed against the library's own motion, not against the seams between the
    clips stored in its pool: a pool of a few long takes (whose steps with the seams read as the
    motion's own limit) dances as this one of many short clips does."""
    from dataclasses import replace

    limits = np.asarray(salsa_db.pool_step_limits)
    assert limits[1] > 1.2 * limits[0]   # the seams do raise this pool's percentile
    seamless = replace(salsa_db, arrays={**salsa_db.arrays, "pool_step_limits": np.array([limits[0], limits[0]])})
    samples = calm_energetic_calm(12.0)
    engines = [DanceEngine(db) for db in (salsa_db, seamless)]
    np.testing.assert_array_equal(engines[0]._d_cap, engines[1]._d_cap)
    np.testing.assert_array_equal(engines[0].selector._static, engines[1].selector._static)
    # A cap at the motion's limit itself would hold an energetic candidate's d near 1: these let d
    # carry an energetic visitor on the fast candidates as on the others.
    assert np.median(engines[0]._d_cap) > 2.0
    fed = 0
    for k in range(int(12.0 * 30)):
        t = k / 30.0
        upto = int(np.searchsorted(samples[:, 0], t, side="right"))
        for engine in engines:
            engine.push_samples(samples[fed:upto])
        fed = upto
        a, b = (engine.frame(t) for engine in engines)
        np.testing.assert_array_equal(a.positions, b.positions)
    assert list(engines[0].decisions) == list(engines[1].decisions)


def test_no_displayed_joint_outruns_the_library_even_when_the_pose_asked_for_swaps_a_leg(salsa_db):
    """The last stage holds a frame back: a knee turned half round in one frame is shown gradually."""
    from appliance.motion import quaternions as quat

    engine, frames = run(salsa_db, 1.0)
    last = frames[-1]
    cap = 0.97 * engine._limit * salsa_db.fps / 60.0
    knee = salsa_db.joint_names.index("rShin") if "rShin" in salsa_db.joint_names else len(salsa_db.parents) // 2
    swapped = last.rotations.copy()
    swapped[knee] = quat.qmul(quat.from_axis_angle(np.array([1.0, 0.0, 0.0]), np.pi * 0.9), swapped[knee])
    shown = [engine._govern(last.t + k / 60.0, swapped, last.root)[2] for k in range(1, 40)]
    steps = np.linalg.norm(np.diff(np.concatenate([[last.positions], shown]), axis=0), axis=2).max(axis=1)
    assert steps.max() <= cap * 1.0001 and engine.governed_frames > 3
    wanted = engine.kinematics.positions(swapped, last.root)
    assert np.abs(shown[-1] - wanted).max() < 1e-6   # and it catches up


def _dance_of(engine: DanceEngine, seconds: float = 6.0) -> tuple[list[np.ndarray], list[dict]]:
    samples = calm_energetic_calm(seconds)
    engine.push_samples(samples)
    return [engine.frame(k / 30.0).positions for k in range(int(seconds * 30))], list(engine.decisions)


def test_the_plain_measure_and_back_leaves_the_engine_as_a_fresh_one(synthetic_db):
    """From the plain mean joint speed back to eq. 1's W, live: the same as an engine that never left."""
    live = DanceEngine(synthetic_db, EngineSettings(plain_share=1.0))
    live.update_settings(plain_share=0.0)
    fresh = DanceEngine(synthetic_db)
    np.testing.assert_array_equal(live.selector.intensity, fresh.selector.intensity)
    np.testing.assert_array_equal(live.selector.effort_sum, fresh.selector.effort_sum)
    a, b = _dance_of(live), _dance_of(fresh)
    np.testing.assert_array_equal(np.array(a[0]), np.array(b[0]))
    assert a[1] == b[1]


def test_plain_speeds_are_the_mean_joint_speed_and_a_seam_is_no_motion():
    """Two ranges side by side in the pool, a joint turning at 2 rad/s in both but 90 degrees apart
    across the seam: every frame reads 2 rad/s over two joints (1 rad/s mean), the seam's too."""
    from types import SimpleNamespace

    from appliance.engine.engine import blended_effort, plain_speeds
    from appliance.motion import quaternions as quat

    fps, omega = 50.0, 2.0
    frames = np.arange(8)
    angle = omega * frames / fps + np.where(frames >= 4, np.pi / 2, 0.0)   # the seam after frame 3
    rotations = np.tile(np.array([1.0, 0.0, 0.0, 0.0], dtype=np.float32), (8, 2, 1))
    rotations[:, 1] = quat.from_axis_angle(np.broadcast_to([0.0, 1.0, 0.0], (8, 3)), angle)
    db = SimpleNamespace(pool_rotations=rotations, fps=fps, cand_start=np.array([0, 4, 5]),
                         cand_frames=np.array([4, 4, 2]), parents=np.array([-1, 0]),
                         pool_weight_effort=np.full(8, 3.0))
    mean, root = plain_speeds(db)
    np.testing.assert_allclose(mean, omega / 2, rtol=1e-5)
    np.testing.assert_array_equal(root, 0.0)
    pool = {"pool_mean_speed": mean, "pool_root_speed": root, "pool_fixed_effort": np.full(8, 0.5),
            "joint_weights": np.array([0.2, 0.8])}
    effort, fixed, weights = blended_effort(db, pool, 0.25)
    np.testing.assert_allclose(effort, 0.75 * 3.0 + 0.25 * omega / 2, rtol=1e-5)
    np.testing.assert_allclose(fixed, 0.75 * 0.5)
    np.testing.assert_allclose(weights, [0.75 * 0.2 + 0.125, 0.75 * 0.8 + 0.125])
