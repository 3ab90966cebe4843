"""Foot lock (appliance/engine/foot_contact.py): planted feet pinned, lifted feet untouched, no pops.

Known-answer synthetic walks on a small biped (sliding stance foot, swinging foot), the IK against
forward kinematics, joint finding on four naming conventions, and the engine on real salsa mocap
with the lock on and off, scored with ``dancebox-build eval``'s own skating measure.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import pytest

from appliance.database import SongDatabase
from appliance.engine import DanceEngine, EngineSettings
from appliance.engine.foot_contact import EASE_S, FootLock, find_legs
from appliance.errors import ConfigError
from appliance.motion import Motion
from appliance.motion import quaternions as quat
from appliance.motion.skeleton import split_side
from engine_fixtures import real_database

FPS = 60.0
LEG = {"daz": ("hip", "{s}Thigh", "{s}Shin", "{s}Foot", None),
       "cc": ("CC_Base_Hip", "CC_Base_{S}_Thigh", "CC_Base_{S}_Calf", "CC_Base_{S}_Foot", "CC_Base_{S}_ToeBase"),
       "mixamo": ("mixamorig:Hips", "mixamorig:{Side}UpLeg", "mixamorig:{Side}Leg", "mixamorig:{Side}Foot",
                  "mixamorig:{Side}ToeBase"),
       "cmu": ("Hips", "{Side}UpLeg", "{Side}Leg", "{Side}Foot", "{Side}ToeBase")}
HIP_Y = 0.93   # the legs below are 0.45 + 0.43 long, the ankle 0.05 over the floor


def biped(convention: str = "cc") -> Motion:
    """A root, two legs (thigh, shin, foot, toe if the convention has one) and a head, one rest frame."""
    root, thigh, shin, foot, toe = LEG[convention]
    names, parents, offsets, ends = [root], [-1], [[0.0, 0.0, 0.0]], []
    for s, side, x in (("l", "Left", 0.1), ("r", "Right", -0.1)):
        fmt = dict(s=s, S=s.upper(), Side=side)
        base = len(names)
        names += [thigh.format(**fmt), shin.format(**fmt), foot.format(**fmt)]
        parents += [0, base, base + 1]
        offsets += [[x, 0.0, 0.0], [0.0, -0.45, 0.02], [0.0, -0.43, -0.02]]
        if toe:
            names.append(toe.format(**fmt))
            parents.append(base + 2)
            offsets.append([0.0, -0.04, 0.12])
        else:
            ends.append((base + 2, [0.0, -0.04, 0.12]))   # the toe tip as an End Site
    names.append("head" if convention == "daz" else root.replace("Hips", "Head").replace("Hip", "Head"))
    parents.append(0)
    offsets.append([0.0, 0.75, 0.0])
    joints = len(names)
    return Motion(joint_names=names, parents=np.array(parents), offsets=np.array(offsets),
                  rotations=np.tile([1.0, 0, 0, 0], (1, joints, 1)), root_translation=np.array([[0, HIP_Y, 0.0]]),
                  frame_time=1.0 / FPS, end_site_parents=np.array([joints - 1] + [p for p, _ in ends]),
                  end_site_offsets=np.array([[0.0, 0.12, 0.0]] + [o for _, o in ends]))


def rot(axis: str, angle) -> np.ndarray:
    vector = {"x": [1.0, 0, 0], "y": [0, 1.0, 0], "z": [0, 0, 1.0]}[axis]
    return quat.from_axis_angle(np.array(vector), np.asarray(angle, dtype=np.float64))


def walk(skeleton: Motion, seconds: float = 4.0) -> tuple[Motion, np.ndarray]:
    """The left foot sways sideways on the floor while standing (a slide) and swings up between;
    the right leg stands still. Returns the motion and the left foot's stance mask ``(F,)``."""
    t = np.arange(int(seconds * FPS)) / FPS
    swing = ((t % 1.8) >= 1.0)                        # 1 s of stance, 0.8 s of swing
    phase = np.where(swing, ((t % 1.8) - 1.0) / 0.8, 0.0)
    legs = find_legs(skeleton)
    left = next(leg for leg in legs if leg.side == "left")
    rotations = np.tile([1.0, 0, 0, 0], (len(t), len(skeleton.parents), 1))
    sway = rot("z", 0.08 * np.sin(2 * np.pi * t / 1.8))            # the engine-made slide
    lift = rot("x", -0.9 * np.sin(np.pi * phase))                   # hip flexes forward
    rotations[:, left.thigh] = quat.qmul(sway, lift)
    rotations[:, left.shin] = rot("x", 1.5 * np.sin(np.pi * phase))  # knee bends back
    root = np.tile([0.0, HIP_Y, 0.0], (len(t), 1))
    return replace(skeleton, rotations=rotations, root_translation=root), ~swing


def locked(motion: Motion, lock: FootLock) -> Motion:
    rotations, roots = motion.rotations.copy(), motion.root_translation.copy()
    for k in range(motion.num_frames):
        rotations[k], roots[k] = lock.apply(k / motion.fps, motion.rotations[k], motion.root_translation[k])
    return replace(motion, rotations=rotations, root_translation=roots)


def horizontal_speed(positions: np.ndarray, joint: int) -> np.ndarray:
    return np.linalg.norm(np.diff(positions[:, joint, [0, 2]], axis=0), axis=1) * FPS


def lock_for(skeleton: Motion) -> FootLock:
    floor = skeleton.world_positions()[0, [leg.contact for leg in find_legs(skeleton)], 1].min()
    return FootLock(skeleton, 1.8, floor)


# ================================================================================ contacts, pins
@pytest.mark.parametrize("convention", ["cc", "daz"])
def test_sliding_stance_foot_is_pinned(convention):
    skeleton = biped(convention)
    motion, stance = walk(skeleton)
    lock = lock_for(skeleton)
    contact = next(leg for leg in lock.legs if leg.side == "left").contact
    before = horizontal_speed(motion.world_positions(), contact)
    after = horizontal_speed(locked(motion, lock).world_positions(), contact)
    inside = stance[1:] & stance[:-1]
    assert before[inside].mean() > 0.1   # the synthetic slide is there
    assert after[inside].mean() < 0.2 * before[inside].mean()


def test_foot_in_the_air_is_untouched():
    skeleton = biped()
    motion, _ = walk(skeleton)
    jump = replace(motion, root_translation=motion.root_translation + [0.0, 0.3, 0.0])  # both feet up
    lock = lock_for(skeleton)
    for k in range(jump.num_frames):
        rotations, root = lock.apply(k / FPS, jump.rotations[k], jump.root_translation[k])
        assert np.array_equal(rotations, jump.rotations[k]) and np.array_equal(root, jump.root_translation[k])
    assert lock.planted == [False, False]


def test_swinging_leg_is_left_alone_once_the_release_has_faded():
    skeleton = biped()
    motion, _ = walk(skeleton)
    lock = lock_for(skeleton)
    left = next(leg for leg in lock.legs if leg.side == "left")
    out, planted, last_planted = motion.rotations.copy(), [], -np.inf
    for k in range(motion.num_frames):
        out[k], _ = lock.apply(k / FPS, motion.rotations[k], motion.root_translation[k])
        last_planted = k / FPS if lock.planted[0] else last_planted
        planted.append(k / FPS - last_planted > EASE_S + 1.0 / FPS)
    settled = np.array(planted)
    assert settled.sum() > 30   # the swings, after the release has faded
    for j in (left.thigh, left.shin, left.foot):
        dots = np.abs(np.einsum("fk,fk->f", out[settled, j], motion.rotations[settled, j]))
        assert np.abs(dots - 1.0).max() < 1e-9


def test_no_pop_at_contact_start_or_end():
    skeleton = biped()
    motion, _ = walk(skeleton)
    out = locked(motion, lock_for(skeleton)).world_positions()
    raw = motion.world_positions()
    step_raw = np.linalg.norm(np.diff(raw, axis=0), axis=2).max()
    step_out = np.linalg.norm(np.diff(out, axis=0), axis=2).max(axis=1)
    # Every joint's largest per-frame step stays near the animation's own (no snap to a pin).
    assert step_out.max() < 1.2 * step_raw
    # And the correction itself changes smoothly: its per-frame change is a small share of a step.
    correction = np.linalg.norm(np.diff(out - raw, axis=0), axis=2)
    assert correction.max() < 0.5 * step_raw


def test_time_jump_starts_afresh():
    skeleton = biped()
    motion, _ = walk(skeleton)
    lock = lock_for(skeleton)
    locked(motion, lock)
    rotations, root = lock.apply(100.0, motion.rotations[0], motion.root_translation[0])
    assert np.array_equal(root, motion.root_translation[0]) and np.array_equal(rotations, motion.rotations[0])


# ================================================================================ the IK
@pytest.mark.parametrize("bend", [0.0, 0.6])
def test_two_joint_ik_puts_the_foot_on_target_and_keeps_its_orientation(bend):
    skeleton = biped("cc")
    pose = skeleton.rotations[0].copy()
    legs = find_legs(skeleton)
    for leg in legs:
        pose[leg.thigh] = rot("x", -bend / 2)
        pose[leg.shin] = rot("x", bend)
        pose[leg.foot] = rot("x", -bend / 2)
    lock = lock_for(skeleton)
    root = np.array([0.0, HIP_Y, 0.0])
    world_q, world_p = lock._forward(pose[lock._joints].tolist(), root.tolist())
    out = pose.copy()
    shift = (0.04, -0.05)   # 6 cm forward-left: a straight leg must bend to reach back
    for leg in legs:
        lock._reach(leg, world_q, world_p, shift, out)
    before = replace(skeleton, rotations=pose[None], root_translation=root[None])
    after = replace(skeleton, rotations=out[None], root_translation=root[None])
    p0, p1 = before.world_positions()[0], after.world_positions()[0]
    r0, r1 = before.world_rotations()[0], after.world_rotations()[0]
    for leg in legs:
        assert np.allclose(p1[leg.foot] - p0[leg.foot], [shift[0], 0.0, shift[1]], atol=2e-3)
        assert np.allclose(p1[leg.contact] - p0[leg.contact], [shift[0], 0.0, shift[1]], atol=2e-3)
        assert abs(abs(float(np.dot(r0[leg.foot], r1[leg.foot]))) - 1.0) < 1e-9
        # The knee stays in front of the hip-ankle line (where the toes point), never bends backwards.
        line = p1[leg.foot] - p1[leg.thigh]
        knee = p1[leg.shin] - p1[leg.thigh]
        assert (knee - line * np.dot(knee, line) / np.dot(line, line))[2] > -1e-9
        assert np.isclose(np.linalg.norm(p1[leg.shin] - p1[leg.thigh]), np.linalg.norm(skeleton.offsets[leg.shin]))


@pytest.mark.parametrize("convention", sorted(LEG))
def test_legs_found_on_every_naming_convention(convention):
    skeleton = biped(convention)
    legs = find_legs(skeleton)
    names = skeleton.joint_names
    assert [leg.side for leg in legs] == ["left", "right"]
    for leg in legs:
        assert all(split_side(names[j])[0] == leg.side for j in (leg.thigh, leg.shin, leg.foot, leg.contact))
        assert skeleton.parents[leg.foot] == leg.shin and skeleton.parents[leg.shin] == leg.thigh
        assert leg.contact == (leg.foot if convention == "daz" else leg.foot + 1)
        assert np.linalg.norm(leg.toe_offset) > 0.05


def test_skeleton_without_legs_is_left_alone():
    skeleton = biped()
    armless = replace(skeleton, joint_names=[f"j{k}" for k in range(len(skeleton.joint_names))])
    lock = FootLock(armless, 1.8, 0.0)
    assert lock.legs == []
    pose = skeleton.rotations[0]
    assert lock.apply(0.0, pose, np.zeros(3))[0] is pose


def test_per_frame_cost_is_small():
    skeleton = biped()
    motion, _ = walk(skeleton)
    lock = lock_for(skeleton)
    costs = []
    for k in range(motion.num_frames):
        started = time.thread_time()
        lock.apply(k / FPS, motion.rotations[k], motion.root_translation[k])
        costs.append(time.thread_time() - started)
    assert np.median(costs) < 0.5e-3   # the bench measures the real figure (~0.1 ms); this catches a blow-up


# ================================================================================ in the engine
def test_setting_is_a_switch():
    assert EngineSettings().foot_lock is True
    assert EngineSettings.from_mapping({"foot_lock": False}).foot_lock is False
    with pytest.raises(ConfigError, match="foot_lock"):
        EngineSettings.from_mapping({"foot_lock": "yes"})


@pytest.fixture(scope="module")
def salsa_db(tmp_path_factory, shared_data) -> SongDatabase:
    files = sorted((shared_data / "mocap" / "cmu_60_61_salsa").glob("*.bvh"))[:3]
    path = tmp_path_factory.mktemp("db") / "salsa.dbx"
    return SongDatabase.load(real_database(path, files, seconds=24.0, max_frames=1500, stride=20))


def _render(db: SongDatabase, foot_lock: bool, seconds: float = 24.0) -> Motion:
    engine = DanceEngine(db, EngineSettings(foot_lock=foot_lock), seed=0)
    rng = np.random.default_rng(0)
    t = np.arange(int(seconds * 100)) / 100.0
    sigma = np.where((t > seconds / 3) & (t < 2 * seconds / 3), 1.0, 0.05)
    engine.push_samples(np.column_stack([t, np.array([0.0, 1.0, 0.0]) + rng.normal(size=(len(t), 3)) * sigma[:, None]]))
    frames = [engine.frame(k / FPS) for k in range(int(seconds * FPS))]
    dance = db.skeleton(np.stack([f.rotations for f in frames]), np.stack([f.root for f in frames]))
    return replace(dance, frame_time=1.0 / FPS)


def test_engine_dance_skates_no_more_than_the_library(salsa_db):
    from offline_tools.evaluate import evaluate

    free = evaluate(salsa_db, _render(salsa_db, False), baseline="none")
    pinned = evaluate(salsa_db, _render(salsa_db, True), baseline="none")
    assert pinned["foot_skating_ratio"] <= 1.0
    assert pinned["foot_skating_ratio"] < 0.8 * free["foot_skating_ratio"]
    assert pinned["joint_jump_max"] <= max(free["joint_jump_max"], pinned["library_joint_step_p999"])
    assert pinned["beat_alignment"] >= free["beat_alignment"] - 0.05


class _Recording:
    """Wraps the engine's foot lock and keeps every pose it is given and gives back."""

    def __init__(self, lock: FootLock):
        self.lock, self.given, self.shown = lock, [], []

    def apply(self, t, rotations, root):
        out = self.lock.apply(t, rotations, root)
        self.given.append((np.array(rotations, dtype=np.float64), np.array(root, dtype=np.float64)))
        self.shown.append((np.array(out[0], dtype=np.float64), np.array(out[1], dtype=np.float64)))
        return out


@pytest.fixture(scope="module")
def one_clip_db(tmp_path_factory, shared_data) -> SongDatabase:
    """The robustness suite's case: one Daz clip (no toe joint), a 48 kHz FLAC song, the real builder."""
    import variants as V
    from offline_tools.build import BuildSettings, build_database
    from offline_tools.candidates import CandidateSettings

    root = tmp_path_factory.mktemp("one_clip")
    mp = pytest.MonkeyPatch()
    mp.setenv("DANCEBOX_CACHE", str(root / "cache"))
    library = root / "daz"
    library.mkdir()
    motion = V.source_clips(shared_data, "daz")[0]
    V.save_bvh(motion, library / f"{motion.name}.bvh")
    song = V.write_song_variant("stereo_48k_flac", shared_data, root / "songs").path
    settings = BuildSettings(candidates=replace(CandidateSettings(), max_per_segment=60))
    build_database(song, [str(library)], root / "song.dbx", settings)
    mp.undo()
    return SongDatabase.load(root / "song.dbx")


@pytest.mark.parametrize("which", ["one_clip_db", "salsa_db"])
def test_the_lock_never_adds_a_joint_jump(which, request):
    """On real capture, per frame, what the lock changes moves every joint by a small share of the
    library's own 99.9th percentile step, and the dance has no more frames over it than unlocked."""
    from offline_tools.evaluate import evaluate, library_motion_stats

    db = request.getfixturevalue(which)
    seconds = 10.0
    # On the capture's own timing: the beat clock plays the stretches between beats up to 1.4x
    # faster, the lock's leg correction grows with the speed it is given (0.4 % over the largest
    # unlocked step on the one-clip library), and what is shown of it is the governor's to hold.
    engine = DanceEngine(db, EngineSettings(foot_lock=True, beat_ease=0.0), seed=0)
    recording = engine.foot_lock = _Recording(engine.foot_lock)
    for k in range(int(seconds * FPS)):
        engine.frame(k / FPS)

    def positions(poses):
        rotations, roots = (np.stack(x) for x in zip(*poses))
        return db.skeleton(rotations, roots).world_positions()

    given, shown = positions(recording.given), positions(recording.shown)
    p999 = library_motion_stats(db, FPS)["step_p999"]
    # Per joint and frame, the lock may add at most 0.4 of the library's step to the motion it is
    # given. Holding a planted foot against fast motion takes a larger correction (the knee bends
    # where the animation swung it), but that correction slows the joint down and adds nothing.
    given_step = np.linalg.norm(np.diff(given, axis=0), axis=2)
    shown_step = np.linalg.norm(np.diff(shown, axis=0), axis=2)
    added = (shown_step - given_step).max()
    assert added < 0.4 * p999, f"the lock speeds a joint up by {added / p999:.2f} x the library's p99.9 in a frame"
    assert np.abs(shown - given).max() > 0.01 * recording.lock.height   # it did correct something
    dance = lambda poses: replace(db.skeleton(*(np.stack(x) for x in zip(*poses))), frame_time=1.0 / FPS)  # noqa: E731
    free, pinned = (evaluate(db, dance(p), baseline="none") for p in (recording.given, recording.shown))
    assert pinned["frames_over_library_p999"] <= free["frames_over_library_p999"]
    assert pinned["joint_jump_max"] <= max(free["joint_jump_max"], p999)
    assert pinned["foot_skating_ratio"] <= 1.0
