"""The engine's equations on small known inputs: eq. 2, eq. 4, eqs. 5-6, the warp, the blend, FK."""

from __future__ import annotations

import numpy as np
import pytest

from appliance.database import SongDatabase
from appliance.engine import EngineSettings, ForwardKinematics, UserIntensity
from appliance.engine import _quat
from appliance.engine.blending import Blend, RootAlignment
from appliance.engine.displacement import SegmentLine, displace, target_d
from appliance.engine.selection import Selector, posture_angles, rank_intensity
from appliance.engine.timewarp import build_warp
from appliance.errors import ConfigError
from appliance.motion import load_bvh
from appliance.motion import quaternions as quat
from engine_fixtures import synthetic_database


@pytest.fixture(scope="module")
def synthetic_db(tmp_path_factory) -> SongDatabase:
    return SongDatabase.load(synthetic_database(tmp_path_factory.mktemp("db") / "syn.dbx"))


def random_rotations(rng, shape) -> np.ndarray:
    return quat.qnormalize(rng.normal(size=shape + (4,)))


# ------------------------------------------------------------------------------ eq. 4
def test_eq4_picks_the_candidate_whose_change_follows_the_user(synthetic_db):
    settings = EngineSettings(anchor=0.0, transition_weight=0.0, recent_penalty=0.0)
    selector = Selector(synthetic_db, settings, seed=0)
    current = int(synthetic_db.segment_candidates(0)[0])
    targets, _, _ = synthetic_db.transitions(current)
    chosen = set()
    for user_change in (-0.4, 0.0, 0.3, 0.8):
        aim = selector.target(selector.intensity[current], user_change, user_level=0.5)
        choice = selector.at_boundary(current, 1, aim, None, None)
        # Brute force eq. 4 over the allowed candidates (the aim is clipped to the [0, 1] scale).
        cost = np.abs((selector.intensity[targets] - selector.intensity[current]) - settings.alpha * user_change)
        if 0.0 < selector.intensity[current] + user_change < 1.0:
            assert choice.candidate in targets[cost <= cost.min() + 1e-12], user_change
        assert choice.candidate in targets
        assert choice.how == "transition"
        chosen.add(choice.candidate)
    assert len(chosen) >= 3   # different changes of the user pick different candidates


def test_eq4_target_and_anchor():
    settings = EngineSettings(alpha=2.0, anchor=0.0)
    assert Selector.target.__get__(_FakeSelector(settings))(0.3, 0.1, 0.9) == pytest.approx(0.5)
    pulled = Selector.target.__get__(_FakeSelector(EngineSettings(alpha=1.0, anchor=0.5)))(0.2, 0.0, 1.0)
    assert pulled == pytest.approx(0.6)


class _FakeSelector:
    def __init__(self, settings):
        self.settings = settings


def test_rank_intensity_spreads_over_unit_interval():
    ranks = rank_intensity(np.array([5.0, 1.0, 3.0, 3.0, 10.0]))
    assert ranks.min() == 0.0 and ranks.max() == 1.0
    assert ranks[2] == ranks[3]
    assert ranks[1] < ranks[2] < ranks[0] < ranks[4]


# ------------------------------------------------------------------------------ eqs. 5-6
def wobbly_motion(rng, frames: int, joints: int, deviation: float = 1.2) -> np.ndarray:
    """Rotations ``(F, J, 4)`` that wander up to ``deviation`` radians off a geodesic."""
    ends = random_rotations(rng, (2, joints))
    u = np.linspace(0, 1, frames)[:, None]
    line = quat.slerp(np.broadcast_to(ends[0], (frames, joints, 4)), np.broadcast_to(ends[1], (frames, joints, 4)), u)
    wander = rng.normal(size=(frames, joints, 3))
    wander *= (deviation * rng.uniform(0, 1, (frames, joints, 1)) / np.linalg.norm(wander, axis=-1, keepdims=True))
    wander[[0, -1]] = 0.0
    return quat.qmul(line, quat.qexp(wander))


def wobbly_segment(seed: int, frames: int = 11, joints: int = 6):
    """A wobbly motion segment, a random root path ``(F, 3)``, its straight line and the fractions ``u``."""
    rng = np.random.default_rng(seed)
    motion = wobbly_motion(rng, frames, joints)
    root = rng.normal(size=(frames, 3))
    return motion, root, SegmentLine.between(motion[0], motion[-1], root[0], root[-1]), np.linspace(0, 1, frames)


def test_eq6_d_one_returns_motion_unchanged_and_d_zero_the_straight_line():
    frames, root, line, u = wobbly_segment(1)
    same, same_root = displace(frames, root, u, line, 1.0)
    np.testing.assert_array_equal(same, frames)
    np.testing.assert_array_equal(same_root, root)
    flat, flat_root = displace(frames, root, u, line, 0.0)
    expected = quat.slerp(np.broadcast_to(frames[0], frames.shape), np.broadcast_to(frames[-1], frames.shape), u[:, None])
    # Every joint but the root (the body's orientation is left as captured) lies on its line.
    assert np.allclose(np.abs(np.sum(flat[:, 1:] * expected[:, 1:], axis=-1)), 1.0, atol=1e-9)
    assert np.allclose(np.abs(np.sum(flat[:, 0] * frames[:, 0], axis=-1)), 1.0, atol=1e-9)
    np.testing.assert_allclose(flat_root, root[0] + u[:, None] * (root[-1] - root[0]), atol=1e-12)


def test_eq6_scales_the_roots_bounce_but_never_enlarges_its_travel_over_the_floor():
    frames, root, line, u = wobbly_segment(4)
    straight = root[0] + u[:, None] * (root[-1] - root[0])
    _, larger = displace(frames, root, u, line, 2.0)
    np.testing.assert_allclose(larger[:, 1], straight[:, 1] + 2.0 * (root[:, 1] - straight[:, 1]), atol=1e-12)
    np.testing.assert_allclose(larger[:, [0, 2]], root[:, [0, 2]], atol=1e-12)   # Y is up
    _, calmer = displace(frames, root, u, line, 0.8)
    np.testing.assert_allclose(calmer, straight + 0.8 * (root - straight), atol=1e-12)


def test_eq6_keeps_the_segment_ends_and_scales_the_deviation():
    rng = np.random.default_rng(2)
    frames = wobbly_motion(rng, 9, 4, deviation=1.4)
    line = SegmentLine.between(frames[0], frames[-1], np.zeros(3), np.zeros(3))
    u = np.linspace(0, 1, 9)
    big, _ = displace(frames, np.zeros((9, 3)), u, line, 1.5)
    for k in (0, -1):
        assert np.allclose(np.abs(np.sum(big[k] * frames[k], axis=-1)), 1.0, atol=1e-9)
    along, _ = line.at(u)
    angle_before = quat.qangle(quat.qmul(quat.qconj(along), frames))
    angle_after = quat.qangle(quat.qmul(quat.qconj(along), big))
    np.testing.assert_allclose(angle_after[:, 1:], 1.5 * angle_before[:, 1:], atol=1e-9)


def test_eq6_stays_continuous_where_the_deviation_wraps_at_pi():
    # A joint turning through pi away from its line: log flips the axis there; the result must not.
    angles = np.linspace(np.pi - 0.2, np.pi + 0.2, 41)
    frames = np.repeat(quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), angles)[:, None, :], 2, axis=1)
    line = SegmentLine.between(quat.identity((2,)), quat.identity((2,)), np.zeros(3), np.zeros(3))
    out, _ = displace(frames, np.zeros((41, 3)), np.linspace(0, 1, 41), line, 1.6)
    steps = quat.qangle(quat.qmul(quat.qconj(out[:-1]), out[1:]))
    assert steps.max() < 0.05
    # And with d = 0.5 no joint turns more than twice as fast as captured, even near pi.
    angles = np.linspace(0.0, 2 * np.pi, 401)
    frames = np.repeat(quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), angles)[:, None, :], 2, axis=1)
    out, _ = displace(frames, np.zeros((401, 3)), np.linspace(0, 1, 401), line, 0.5)
    steps = quat.qangle(quat.qmul(quat.qconj(out[:-1]), out[1:]))[:, 1]
    assert steps.max() <= 2.0 * (angles[1] - angles[0])


def test_fast_single_pose_path_matches_the_batch_path():
    rng = np.random.default_rng(3)
    frames = wobbly_motion(rng, 5, 7)
    root = rng.normal(size=(5, 3))
    line = SegmentLine.between(frames[0], frames[-1], root[0], root[-1])
    batch, batch_root = displace(frames, root, np.linspace(0, 1, 5), line, 0.6)
    one, one_root = displace(frames[2], root[2], 0.5, line, 0.6)
    assert np.allclose(np.abs(np.sum(one * batch[2], axis=-1)), 1.0, atol=1e-9)
    np.testing.assert_allclose(one_root, batch_root[2], atol=1e-12)


def test_eq6_factor_threshold_gain_and_clamp():
    s = EngineSettings(beta=2.0, threshold=0.1, d_min=0.5, d_max=1.5)
    assert target_d(0.05, s) == 1.0
    assert target_d(-0.05, s) == 1.0
    assert target_d(0.2, s) == pytest.approx(1.4)
    assert target_d(-0.2, s) == pytest.approx(0.6)   # a clear drop calms the motion
    assert target_d(0.9, s) == 1.5 and target_d(-0.9, s) == 0.5


def test_fast_quaternions_match_the_general_ones():
    rng = np.random.default_rng(4)
    a, b = random_rotations(rng, (8,)), random_rotations(rng, (8,))
    np.testing.assert_allclose(_quat.qmul(a, b), quat.qmul(a, b), atol=1e-12)
    v = rng.normal(size=(8, 3))
    np.testing.assert_allclose(_quat.qexp(v), quat.qexp(v), atol=1e-12)
    np.testing.assert_allclose(_quat.qlog(a), quat.qlog(a), atol=1e-12)
    near = quat.qnormalize(a + 0.01 * rng.normal(size=a.shape))
    mid = _quat.nlerp(a, near, 0.5)
    assert np.all(quat.qangle(quat.qmul(quat.qconj(mid), quat.slerp(a, near, 0.5))) < 1e-4)


# ------------------------------------------------------------------------------ time warp
def test_warp_moves_keyframes_onto_nearby_beats_within_the_rate_bound():
    settings = EngineSettings(max_warp=0.12, beat_snap_fraction=0.3)
    fps, m0, m1 = 60.0, 10.0, 14.0
    frames = int((m1 - m0) * fps) + 1
    beats = np.arange(8.0, 16.0, 0.5)
    # Keyframes 3 frames (50 ms) after each beat.
    keyframes = np.array([int(round((b - m0) * fps)) + 3 for b in beats if m0 < b < m1 - 0.1])
    times, src = build_warp(m0, m1, frames, keyframes, beats, settings)
    assert times[0] == m0 and times[-1] == m1 and src[0] == 0 and src[-1] == frames - 1
    assert np.all(np.diff(times) > 0) and np.all(np.diff(src) > 0)
    rates = np.diff(src) / np.diff(times) / ((frames - 1) / (m1 - m0))
    assert np.all(np.abs(rates - 1.0) <= 0.12 + 1e-9)
    landed = np.interp(keyframes, src, times)
    on_beat = np.min(np.abs(landed[:, None] - beats[None, :]), axis=1)
    assert np.median(on_beat) < 0.005          # keyframes now sit on the beats
    before = np.min(np.abs((m0 + keyframes / fps)[:, None] - beats[None, :]), axis=1)
    assert np.median(before) == pytest.approx(0.05, abs=1e-6)


def test_warp_leaves_far_keyframes_alone_and_never_exceeds_the_bound():
    settings = EngineSettings(max_warp=0.05)
    beats = np.arange(0.0, 4.0, 0.5)
    keyframes = np.array([15, 40, 47, 120, 180])   # irregular, some impossible to reach
    times, src = build_warp(0.0, 4.0, 241, keyframes, beats, settings)
    rates = np.diff(src) / np.diff(times) / 60.0
    assert np.all(np.abs(rates - 1.0) <= 0.05 + 1e-9)
    assert np.all(np.diff(times) > 0) and np.all(np.diff(src) > 0)
    no_keys = build_warp(0.0, 4.0, 241, np.array([], dtype=int), beats, settings)
    np.testing.assert_array_equal(no_keys[1], [0.0, 240.0])


# ------------------------------------------------------------------------------ blending
def test_blend_starts_at_the_shown_pose_and_ends_at_the_incoming():
    rng = np.random.default_rng(5)
    shown, incoming = random_rotations(rng, (6,)), random_rotations(rng, (6,))
    blend = Blend.between(2.0, 0.4, shown, np.ones(3), incoming, np.zeros(3))
    at_start, root_start = blend.apply(2.0, incoming, np.zeros(3))
    assert np.allclose(np.abs(np.sum(at_start * shown, axis=-1)), 1.0, atol=1e-9)
    np.testing.assert_allclose(root_start, np.ones(3))
    after, root_after = blend.apply(2.5, incoming, np.zeros(3))
    np.testing.assert_array_equal(after, incoming)
    weights = [blend.weight(t) for t in np.linspace(2.0, 2.4, 21)]
    assert weights[0] == 1.0 and weights[-1] == 0.0 and np.all(np.diff(weights) <= 0)


def _root_yaw(rotations: np.ndarray) -> float:
    return float(quat.yaw_of(rotations[0]))


def test_a_large_turn_about_the_vertical_fades_at_the_turn_speed_the_rest_with_the_blend():
    rng = np.random.default_rng(15)
    incoming = random_rotations(rng, (5,))
    incoming[0] = quat.from_axis_angle(np.array([1.0, 0, 0]), np.array(0.3))   # a tilted root, heading 0
    shown = random_rotations(rng, (5,))
    turn = np.radians(120.0)
    shown[0] = quat.qmul(quat.yaw_quaternion(np.array(turn)), quat.from_axis_angle(np.array([0, 0, 1.0]), np.array(0.2)))
    speed = np.radians(45.0)
    blend = Blend.between(1.0, 0.4, shown, np.ones(3), incoming, np.zeros(3), turn_speed=speed)
    start, _ = blend.apply(1.0, incoming, np.zeros(3))
    assert np.allclose(np.abs(np.sum(start * shown, axis=-1)), 1.0, atol=1e-9)   # no pop at the switch
    # The blend's end: every joint but the root's heading is the incoming pose's ...
    after, root = blend.apply(1.4, incoming, np.zeros(3))
    assert np.allclose(np.abs(np.sum(after[1:] * incoming[1:], axis=-1)), 1.0, atol=1e-9)
    unturned = quat.qmul(quat.yaw_quaternion(np.array(-_root_yaw(after))), after[0])
    assert abs(float(np.sum(unturned * incoming[0]))) == pytest.approx(1.0, abs=1e-9)
    # ... and the heading is still on its way, at 45 deg/s on average (1.5x at the most).
    # (the turn of the offset about the vertical: the heading's 120 deg, give or take the tilts')
    assert abs(blend.yaw) == pytest.approx(turn, abs=np.radians(3.0))
    duration = blend.turn_duration
    assert duration == pytest.approx(abs(blend.yaw) / speed)
    assert not blend.done(1.4) and blend.done(1.0 + duration)
    times = np.linspace(1.0, 1.0 + duration, 401)
    yaws = np.unwrap([_root_yaw(blend.apply(t, incoming, np.zeros(3))[0]) for t in times])
    assert yaws[0] == pytest.approx(turn, abs=1e-9) and yaws[-1] == pytest.approx(0.0, abs=1e-9)
    assert np.all(np.diff(yaws) <= 1e-12)
    assert np.max(-np.diff(yaws) / np.diff(times)) <= 1.05 * 1.5 * speed
    np.testing.assert_allclose(root, np.ones(3) * blend.weight(1.4, duration))   # the root's place goes with it
    end, end_root = blend.apply(1.0 + duration + 0.01, incoming, np.zeros(3))
    np.testing.assert_array_equal(end, incoming)
    np.testing.assert_array_equal(end_root, np.zeros(3))


def test_a_small_turn_fades_with_the_blend():
    rng = np.random.default_rng(16)
    incoming = random_rotations(rng, (4,))
    shown = incoming.copy()
    shown[0] = quat.qmul(quat.yaw_quaternion(np.array(np.radians(10.0))), incoming[0])
    blend = Blend.between(0.0, 0.4, shown, np.zeros(3), incoming, np.zeros(3), turn_speed=np.radians(45.0))
    assert blend.turn_duration == 0.0 and blend.done(0.4)
    np.testing.assert_array_equal(blend.apply(0.41, incoming, np.zeros(3))[0], incoming)


def test_root_alignment_carries_heading_and_floor_position_on():
    yaw = quat.yaw_quaternion(np.array(0.8))
    incoming_rot = quat.qmul(quat.yaw_quaternion(np.array(-1.1)), quat.from_axis_angle(np.array([1.0, 0, 0]), np.array(0.2)))
    align = RootAlignment.matching(yaw, np.array([3.0, 0.9, -2.0]), incoming_rot, np.array([-5.0, 1.0, 7.0]))
    rotations = np.tile(incoming_rot, (2, 1))
    turned, root = align.apply(rotations, np.array([-5.0, 1.0, 7.0]))
    assert quat.yaw_of(turned[0]) == pytest.approx(0.8, abs=1e-9)
    np.testing.assert_allclose(root, [3.0, 1.0, -2.0], atol=1e-9)   # height kept, floor matched
    np.testing.assert_array_equal(turned[1], rotations[1])


# ------------------------------------------------------------------------------ eq. 2
def _take(rng, seconds, rate, sigma, t0=0.0, gravity=(0.0, 1.0, 0.0)):
    t = t0 + np.arange(int(seconds * rate)) / rate
    accel = np.asarray(gravity) + rng.normal(0.0, sigma, (len(t), 3))
    return np.column_stack([t, accel])


def test_user_intensity_orders_calm_and_energetic_and_ignores_gravity_direction():
    rng = np.random.default_rng(6)
    ui = UserIntensity(EngineSettings())
    ui.push(_take(rng, 10, 100, 0.03, gravity=(0.0, 0.0, 1.0)))   # still, lying flat
    calm = ui.window_intensity(10.0, 2.0)
    ui.push(_take(rng, 10, 100, 0.8, t0=10.0))
    energetic = ui.window_intensity(20.0, 2.0)
    assert energetic > calm + 0.5
    # A remote turned slowly by 90 degrees without shaking stays calm (gravity is tracked).
    t = 20.0 + np.arange(1000) / 100
    angle = np.linspace(0, np.pi / 2, len(t))
    turn = np.column_stack([t, np.sin(angle), np.cos(angle), np.zeros(len(t))])
    ui.push(turn + np.column_stack([np.zeros(len(t)), rng.normal(0, 0.03, (len(t), 3))]))
    assert ui.window_intensity(30.0, 2.0) < 0.35 < energetic - 0.4


def test_adaptive_range_lets_a_gentle_and_a_vigorous_user_span_the_control():
    """A vigorous user spans the whole control; a user ten times gentler (whose liveliest is what
    the device prior calls calm) still moves it by half, not over all of it: calm reads calm."""
    spans = []
    for scale in (0.1, 1.0):
        rng = np.random.default_rng(7)
        ui = UserIntensity(EngineSettings(range_tau_s=60.0))
        levels, t = [], 0.0
        for cycle in range(6):
            for sigma in (0.1 * scale, 1.0 * scale):
                ui.push(_take(rng, 4, 100, sigma, t0=t))
                t += 4
                levels.append(ui.window_intensity(t, 2.0))
        spans.append((min(levels[-4:]), max(levels[-4:])))
    (gentle_low, gentle_high), (low, high) = spans
    assert low < 0.25 and high > 0.75
    assert gentle_low < 0.25 and 0.4 < gentle_high - gentle_low and gentle_high < high


def test_user_intensity_is_neutral_without_sensor_or_samples():
    s = EngineSettings(neutral_intensity=0.4)
    ui = UserIntensity(s)
    assert ui.window_intensity(5.0, 2.0) == 0.4
    ui.push(_take(np.random.default_rng(0), 5, 100, 1.0))
    ui.present = False
    assert ui.window_intensity(5.0, 2.0) == 0.4 and ui.meter(5.0) == 0.4
    ui.present = True
    assert ui.window_intensity(5.0, 2.0) != 0.4
    assert ui.window_intensity(60.0, 2.0) == 0.4      # the remote went silent


# ------------------------------------------------------------------------------ settings
def test_settings_refuse_bad_values_naming_key_and_range():
    with pytest.raises(ConfigError, match=r"margin_s: -1 is outside \[0.05, 5.0\]"):
        EngineSettings(margin_s=-1)
    with pytest.raises(ConfigError, match="switch_at: 'bars' is not one of bar, beat, segment"):
        EngineSettings(switch_at="bars")
    with pytest.raises(ConfigError, match="did you mean 'alpha'"):
        EngineSettings.from_mapping({"alpah": 1.0})
    with pytest.raises(ConfigError) as caught:
        EngineSettings.from_mapping({"beta": float("nan"), "recent_count": 2.5, "gravity": "off"}, where="dancebox.toml")
    assert len(caught.value.problems) == 3 and "dancebox.toml" in str(caught.value)
    assert EngineSettings().updated(alpha=2.0).alpha == 2.0


# ------------------------------------------------------------------------------ kinematics
def test_forward_kinematics_matches_the_motion_core(salsa_bvh, modern_bvh):
    for path in (salsa_bvh, modern_bvh):
        motion = load_bvh(path).slice(100, 104)
        fk = ForwardKinematics(motion.parents, motion.offsets)
        expected = motion.world_positions()
        for f in range(motion.num_frames):
            got = fk.positions(motion.rotations[f], motion.root_translation[f])
            np.testing.assert_allclose(got, expected[f], atol=1e-6 * np.abs(expected).max())


def test_batched_forward_kinematics_matches_the_motion_core(salsa_bvh, modern_bvh):
    # The batch form (rotations and translations apart, no world rotation for leaves) must place
    # every joint, leaves included, where the motion core does, on both skeleton families.
    for path in (salsa_bvh, modern_bvh):
        motion = load_bvh(path).slice(100, 140)
        fk = ForwardKinematics(motion.parents, motion.offsets)
        expected = motion.world_positions()
        got = fk.positions_batch(motion.rotations, motion.root_translation)
        np.testing.assert_allclose(got, expected, atol=1e-6 * np.abs(expected).max())


# ------------------------------------------------------------------------------ eq. 4 on the window seen
def test_eq4_forecast_scores_the_window_as_played_and_trims_d_towards_the_target(synthetic_db):
    from appliance.engine.selection import Window

    settings = EngineSettings(d_trim=0.25, d_min=0.5, d_max=1.6, d_ramp_s=0.0)
    selector = Selector(synthetic_db, settings, seed=0)
    cands = np.arange(6)
    effort = np.array([0.2, 0.5, 1.1, 1.35, 2.0, 3.0])
    fixed = 0.25 * effort                                  # the root's share, which d leaves alone
    window = Window(lambda c: (effort[c], fixed[c]), d=1.0)
    target = float(selector.motion_rank(np.array([1.2]))[0])
    cost, ranks, d = selector.forecast(cands, target, window)
    # Displaced W = fixed + d * (W - fixed), d within d_min .. d_max.
    np.testing.assert_allclose(ranks, selector.motion_rank(fixed + d * (effort - fixed)))
    assert np.all(d >= 0.5 - 1e-12) and np.all(d <= 1.6 + 1e-12)
    assert abs(float(selector.effort_at_rank(ranks[2])) - 1.2) < 1e-9        # 1.1 trimmed up onto 1.2
    assert abs(float(selector.effort_at_rank(ranks[3])) - 1.2) < 1e-9        # 1.35 trimmed down onto 1.2
    assert int(np.argmin(cost - selector._static[cands])) in (2, 3)
    # Within eq. 6's d / 1.25 .. d * 1.25 the trim is free; beyond it d carries the intensity the
    # candidate lacks (0.5 -> 1.2 wants d 3.2: capped at 1.6), paying per unit of |log d|.
    free = np.abs(ranks - target)
    inside = (d >= 1.0 / 1.25 - 1e-12) & (d <= 1.25 + 1e-12)
    np.testing.assert_allclose((cost - selector._static[cands] - free)[inside], 0.0, atol=1e-12)
    assert d[1] == 1.6 and cost[1] - selector._static[1] - free[1] > 0.0
    assert ranks[1] > selector.motion_rank(np.array([fixed[1] + 1.25 * (effort[1] - fixed[1])]))[0]
    # The motion's scale is linear in W (eq. 4's differences stay differences of W), 0 and 1 at
    # a calm and an energetic window of the library.
    low, high = selector.effort_at_rank(0.0), selector.effort_at_rank(1.0)
    assert 0.0 <= low < high
    np.testing.assert_allclose(selector.motion_rank(np.array([low, 0.5 * (low + high), high])), [0.0, 0.5, 1.0])


def test_a_segment_end_whose_own_candidates_cannot_reach_the_visitor_borrows_from_the_library(synthetic_db):
    from appliance.engine.selection import Window

    selector = Selector(synthetic_db, EngineSettings(), seed=0)
    segment = 1
    own = np.asarray(synthetic_db.segment_candidates(segment))
    calm, lively = selector.effort_at_rank(0.0), selector.effort_at_rank(1.0)

    def effort_of(cands):
        # This segment's candidates are all calm over the window, the others lively; all of it the
        # part displacement leaves alone, so no d can carry what a candidate lacks.
        effort = np.where(np.isin(cands, own), calm, lively)
        return effort, effort.copy()

    starts = np.asarray(synthetic_db.cand_start)
    shown = np.asarray(synthetic_db.pool_rotations[starts[own[0]]], dtype=np.float64)
    window = Window(effort_of, d=1.0, seconds=2.0)
    lively_choice = selector.free(segment, 1.0, shown, lambda c: starts[c], how="fallback", window=window)
    assert lively_choice.candidate not in own
    assert lively_choice.intensity == pytest.approx(1.0, abs=0.25)
    # Borrowing costs the rate the segment's length forces on a foreign candidate: when the
    # segment's own candidates fit, the choice stays among them.
    calm_choice = selector.free(segment, 0.0, shown, lambda c: starts[c], how="fallback", window=window)
    assert calm_choice.candidate in own


def test_joint_weights_are_read_back_from_the_databases_weight_effort(synthetic_db):
    from appliance.engine.engine import unscaled_effort

    fixed, alpha = unscaled_effort(synthetic_db)
    # The fixture's W is the plain sum of joint speeds: every alpha is 1, the root's term its speed.
    np.testing.assert_allclose(alpha, 1.0, atol=0.15)
    assert fixed.shape == (len(synthetic_db.pool_rotations),) and np.all(fixed >= 0.0)


# ------------------------------------------------------------------------------ motion beats and the warp
def test_stops_are_placed_between_frames_where_the_speed_is_least():
    from appliance.engine.engine import _stop_times

    f = np.arange(40, dtype=np.float64)
    true_minimum = 17.3
    smooth = (f - true_minimum) ** 2 + 1.0                  # smooth[f] is the step from f - 1 to f
    found = _stop_times(smooth, np.array([17]))
    assert found[0] == pytest.approx(true_minimum - 0.5, abs=1e-9)


def test_warp_is_monotone_through_its_anchors_and_its_rate_never_jumps():
    from appliance.engine.timewarp import Warp

    times = np.array([0.0, 1.0, 1.5, 3.0, 4.0])
    frames = np.array([0.0, 55.0, 90.0, 170.0, 240.0])
    warp = Warp(times, frames)
    np.testing.assert_allclose([warp(t) for t in times], frames)
    t = np.linspace(0.0, 4.0, 4001)
    f = np.array([warp(x) for x in t])
    assert np.all(np.diff(f) > 0)
    rate = np.diff(f) / np.diff(t)
    assert np.abs(np.diff(rate)).max() < 0.5                # continuous: no step at the anchors
    # A piecewise-linear map through the same anchors steps its rate by 15 frames/s at t = 1.
    linear = np.diff(np.interp(t, times, frames)) / np.diff(t)
    assert np.abs(np.diff(linear)).max() > 10.0


def test_warp_snaps_keyframes_on_the_warp_built_so_far():
    # Every keyframe lies 0.2 beat late and the lateness grows: judged on the straight line, the
    # last ones would be too far; judged on the warp that already moved the first ones, all land.
    settings = EngineSettings(max_warp=0.25, beat_snap_fraction=0.3)
    fps, m0, m1 = 60.0, 0.0, 8.0
    frames = int((m1 - m0) * fps) + 1
    beats = np.arange(0.5, 8.0, 0.5)
    keyframes = np.array([(b + 0.1 + 0.012 * i) * fps for i, b in enumerate(beats[:-1])])
    times, src = build_warp(m0, m1, frames, keyframes, beats, settings)
    assert len(times) - 2 >= len(keyframes) - 1


# ------------------------------------------------------------------------------ the adaptive range's cold start
def test_fresh_adaptive_range_starts_from_a_hand_held_prior():
    from appliance.engine.user_intensity import PRIOR_CALM_G2, PRIOR_ENERGETIC_G2

    ui = UserIntensity(EngineSettings())
    assert ui.normalize(np.log10(PRIOR_CALM_G2)) == pytest.approx(0.0, abs=0.05)
    assert ui.normalize(np.log10(PRIOR_ENERGETIC_G2)) == pytest.approx(1.0, abs=0.05)
    # The first seconds of a calm take (a gently swayed remote) read calm, not energetic.
    rng = np.random.default_rng(11)
    ui.push(_take(rng, 3, 100, 0.15))
    assert ui.window_intensity(3.0, 2.0) < 0.35


def test_eq4_forecast_counts_the_ramp_of_d_over_the_window(synthetic_db):
    from appliance.engine.selection import Window

    selector = Selector(synthetic_db, EngineSettings(d_trim=0.0, d_ramp_s=0.5, d_min=0.5, d_max=2.0), seed=0)
    effort, fixed = np.array([1.0]), np.array([0.0])
    # d asked to go from 1 to 1.5 over a 1 s window with a 0.5 s time constant: on average the
    # window shows 1 + 0.5 * (1 - 0.5 * (1 - e^-2)).
    _, ranks, d = selector.forecast(np.array([0]), 0.5, Window(lambda c: (effort, fixed), d=1.5, seconds=1.0, d_now=1.0))
    shown = 1.0 + 0.5 * (1.0 - 0.5 * (1.0 - np.exp(-2.0)))
    assert d[0] == pytest.approx(1.5)
    assert selector.effort_at_rank(float(ranks[0])) == pytest.approx(shown)


def test_anchored_beats_counts_what_build_warp_anchors_for_every_candidate():
    from appliance.engine.timewarp import anchored_beats

    rng = np.random.default_rng(21)
    settings = EngineSettings()
    beats = np.cumsum(rng.uniform(0.4, 0.6, 40))
    keyframes = np.sort(rng.uniform(0, 3000, 400))      # motion beats of a whole pool, fractional
    m0, m1 = float(beats[3]) - 0.1, float(beats[30]) + 0.2
    starts = rng.integers(0, 2000, 50)
    frames = rng.integers(int((m1 - m0) * 60 * 0.92), int((m1 - m0) * 60 * 1.08), 50)
    counts = anchored_beats(m0, m1, starts, frames, keyframes, beats, settings)
    for start, length, count in zip(starts, frames, counts):
        lo, hi = np.searchsorted(keyframes, [start, start + length])
        times, _ = build_warp(m0, m1, int(length), keyframes[lo:hi] - start, beats, settings)
        assert count == len(times) - 2
    assert counts.max() > 5


def test_only_clear_dips_of_the_speed_count_as_stops():
    from appliance.engine.engine import _clear_stops

    t = np.linspace(0.0, 4.0, 401)
    speed = 1.0 + np.cos(2 * np.pi * t)              # clear stops (speed 0) at t = 0.5, 1.5, 2.5, 3.5
    speed -= 0.05 * np.exp(-((t - 1.0) / 0.02) ** 2)  # a notch in a peak: a shallow dip at t = 1
    minima = np.flatnonzero((speed[1:-1] < speed[:-2]) & (speed[1:-1] <= speed[2:])) + 1
    kept = _clear_stops(speed, minima)
    assert len(minima) > len(kept)
    np.testing.assert_allclose(t[kept], [0.5, 1.5, 2.5, 3.5], atol=0.011)



def test_a_switch_whose_blend_would_swing_a_limb_faster_than_the_library_is_a_last_resort(synthetic_db):
    selector = Selector(synthetic_db, EngineSettings(pose_weight=0.0, blend_s=0.3), seed=0)
    joints = len(synthetic_db.parents)
    rest = ForwardKinematics(synthetic_db.parents, synthetic_db.offsets).positions(
        np.tile([1.0, 0.0, 0.0, 0.0], (joints, 1)), np.zeros(3))
    selector.set_swing(synthetic_db.parents, rest, speed_limit=1.0)
    pool = np.asarray(synthetic_db.segment_candidates(0))[:8]
    frames = np.asarray(synthetic_db.cand_start)[pool]
    poses = np.asarray(synthetic_db.pool_rotations[frames], dtype=np.float64)
    shown = poses[0]
    swing = (posture_angles(shown, poses) @ selector._swing).max(axis=1) * 1.5 / 0.3
    assert swing[0] == pytest.approx(0.0, abs=1e-6) and swing.max() > 0.0
    selector._speed_limit = 0.5 * swing.max()   # a library slower than half of these swings
    # The gentle ones are dearer by eq. 4, yet every popping one ends up dearer still.
    cost = np.where(swing > selector._speed_limit, 0.0, 0.5)
    choice = selector._shortlist(pool, cost, np.zeros(len(pool)), np.zeros(len(pool)), np.ones(len(pool)),
                                 shown, lambda c: np.asarray(synthetic_db.cand_start)[c], "switch")
    assert swing[list(pool).index(choice.candidate)] <= selector._speed_limit


def test_the_shortlist_picks_what_pricing_every_candidate_picks(synthetic_db):
    """It prices the posture of only the candidates that can still win: the pick, its total and
    its forecast must be those of pricing the whole shortlist, whatever the costs."""
    selector = Selector(synthetic_db, EngineSettings(pose_weight=2.0, blend_s=0.3), seed=0)
    joints = len(synthetic_db.parents)
    rest = ForwardKinematics(synthetic_db.parents, synthetic_db.offsets).positions(
        np.tile([1.0, 0.0, 0.0, 0.0], (joints, 1)), np.zeros(3))
    selector.set_swing(synthetic_db.parents, rest, speed_limit=1.0)
    pool = np.arange(synthetic_db.num_candidates)
    frame_of = lambda c: np.asarray(synthetic_db.cand_start)[c]   # noqa: E731
    rng = np.random.default_rng(3)
    ranks = rng.random(len(pool))
    for _ in range(40):   # costs closer than the posture terms, and far apart
        shown = np.asarray(synthetic_db.pool_rotations[int(rng.integers(len(synthetic_db.pool_rotations)))],
                           dtype=np.float64)
        cost = 10.0 ** rng.uniform(-2.0, 0.5) * rng.random(len(pool))
        choice = selector._shortlist(pool, cost, np.zeros(len(pool)), ranks, np.ones(len(pool)), shown, frame_of,
                                     "switch")
        short = np.argpartition(cost, min(selector.settings.shortlist, len(pool)) - 1)[:selector.settings.shortlist]
        total, _ = selector._priced(pool[short], cost[short], ranks[short], shown, frame_of, None)
        assert choice.candidate == pool[short][np.argmin(total)]
        assert choice.cost == pytest.approx(total.min(), abs=1e-12)
        # Under a bound (what carrying on costs) it is the same pick when that beats the bound,
        # and nothing when no total does.
        for beat in (total.min() - 1e-3, total.min(), total.min() + 1e-3, float(np.quantile(total, 0.2))):
            bounded = selector._shortlist(pool, cost, np.zeros(len(pool)), ranks, np.ones(len(pool)), shown,
                                          frame_of, "switch", beat=beat)
            if total.min() >= beat:
                assert bounded is None
            else:
                assert (bounded.candidate, bounded.cost) == (choice.candidate, choice.cost)
    # Without a bound (a free choice, which must never leave the dance without a segment) there is
    # always a pick, even when nothing is priced finite.
    stuck = selector._shortlist(pool, np.full(len(pool), np.inf), np.zeros(len(pool)), ranks, np.ones(len(pool)),
                                shown, frame_of, "fallback")
    assert stuck is not None and stuck.candidate in pool


def test_the_memory_of_recent_choices_is_the_overlap_with_the_last_ones(synthetic_db):
    """Kept as per-candidate counts updated a change at a time: the cost must be what comparing
    every candidate with the last ``recent_count`` choices gives, also once choices drop out."""
    selector = Selector(synthetic_db, EngineSettings(recent_count=3, recent_penalty=0.7), seed=0)
    starts, frames = np.asarray(synthetic_db.cand_start), np.asarray(synthetic_db.cand_frames)
    everyone = np.arange(synthetic_db.num_candidates)

    def brute(last):
        hit = np.zeros(len(everyone), dtype=bool)
        for c in last:
            hit |= (starts < starts[c] + frames[c]) & (starts + frames > starts[c])
        return 0.7 * hit

    chosen = [int(c) for c in np.random.default_rng(1).choice(everyone, 8, replace=False)]
    for k, c in enumerate(chosen):
        selector.remember(c)
        if k % 2:
            selector.catch_up(50)   # part of a change, as the engine does on each frame between decisions
        np.testing.assert_array_equal(selector._recent_cost(everyone), brute(chosen[max(k - 2, 0):k + 1]))
    assert brute(chosen[-3:]).any() and not selector.behind
    selector.update_settings(EngineSettings(recent_count=2, recent_penalty=0.7))
    np.testing.assert_array_equal(selector._recent_cost(everyone), brute(chosen[-2:]))
    selector.forget()
    assert not selector._recent_cost(everyone).any()


def test_the_device_prior_keeps_a_calm_visitor_low_and_an_energetic_one_high():
    """The range starts from the device prior and keeps it: a minute and a half of calm reads calm."""
    rng = np.random.default_rng(5)
    calm = UserIntensity(EngineSettings())
    calm.push(_take(rng, 90, 100, 0.15))
    levels = [calm.window_intensity(t, 1.0) for t in np.arange(2.0, 90.0, 1.0)]
    assert np.mean(levels[-30:]) < 0.35 and calm.meter(90.0) < 0.4
    lively = UserIntensity(EngineSettings())
    lively.push(_take(rng, 2, 100, 1.2))
    assert lively.window_intensity(1.5, 1.0) > 0.8   # in the first bar already


def test_the_decision_log_rounds_to_six_decimals_and_keeps_what_is_not_finite():
    """The log's rounding (``round(x * 1e6) / 1e6``, not Python's decimal-string ``round(x, 6)``)
    stays within half a millionth, prints as the short decimal, and passes an infinite cost (every
    candidate priced out) through instead of raising."""
    from appliance.engine.engine import _round6

    rng = np.random.default_rng(5)
    for x in np.concatenate([rng.uniform(-3.0, 3.0, 2000), rng.uniform(-1e4, 1e4, 200), [0.0, 1.0, 0.1234565]]):
        rounded = _round6(float(x))
        assert abs(rounded - x) <= 5e-7 + 1e-12 * abs(x)
        assert abs(rounded - round(float(x), 6)) <= 1.01e-6
        assert rounded == float(f"{rounded:.6f}")   # the 6-decimal number itself, not a neighbour
    assert _round6(float("inf")) == float("inf") and _round6(float("-inf")) == float("-inf")
    assert np.isnan(_round6(float("nan")))
