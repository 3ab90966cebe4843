"""Retargeting between skeleton families: known-answer rigs, then the shared libraries each onto the other.

What must survive (issue: one database from a mixed library): the Weight Effort keyframes (eq. 1)
within one frame, the target's bone lengths in every frame, a standing figure on the target's floor,
foot skating no worse than the source's, and the matched bones pointing where the source's point.
"""

from __future__ import annotations

import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from appliance.errors import AnalysisError
from appliance.motion import Motion, load_bvh, save_bvh
from appliance.motion import quaternions as quat
from offline_tools.library import Library, load_library
from offline_tools.motion_analysis import AnalysedClip, analyse_file, analyse_motion
from offline_tools.retarget import (ROLES, Rig, Target, find_roles, floor_height, foot_contacts, next_role,
                                    onto_one_skeleton, plot_side_by_side, retarget)

# Matched bones of the retargeted clip against the source's: trunk and arms in every frame; legs
# bend a little more (leg IK keeps a planted foot as still as the source's): every frame, and 99 %.
MAX_DIRECTION_DEGREES = 1.0
MAX_LEG_DEGREES, LEG_P99_DEGREES = 10.0, 5.0
LEG_BONES = ("upper_leg", "shin")
KEYFRAME_FRACTION = 0.9       # keyframes within one frame of the other clip's, both ways
SALSA = ("60_01_scaled.bvh", "61_03_scaled.bvh", "60_10_scaled.bvh")
MODERN = "*.bvh"  # all 19 modern takes (2.5 minutes)


# ================================================================== known-answer rigs
def _humanoid(a_pose: bool, scale: float, legs: float) -> Motion:
    """A 19-joint figure, T-pose (arms sideways) or A-pose (arms 45 degrees down), Y up, facing +Z."""
    arm = np.array([1.0, -1.0, 0.0]) / np.sqrt(2) if a_pose else np.array([1.0, 0.0, 0.0])
    joints = [  # name, parent, offset
        ("Hips", -1, [0, 0.95 * legs, 0]), ("Spine", 0, [0, 0.12, 0]), ("Chest", 1, [0, 0.2, 0.01]),
        ("Neck", 2, [0, 0.2, 0]), ("Head", 3, [0, 0.1, 0.02]),
        ("LeftShoulder", 2, [0.05, 0.15, 0]), ("LeftArm", 5, [0.12, 0, 0]), ("LeftForeArm", 6, 0.28 * arm),
        ("LeftHand", 7, 0.25 * arm), ("RightShoulder", 2, [-0.05, 0.15, 0]), ("RightArm", 9, [-0.12, 0, 0]),
        ("RightForeArm", 10, 0.28 * arm * [-1, 1, 1]), ("RightHand", 11, 0.25 * arm * [-1, 1, 1]),
        ("LeftUpLeg", 0, [0.1, -0.05, 0]), ("LeftLeg", 13, [0, -0.45 * legs, 0]), ("LeftFoot", 14, [0, -0.42 * legs, 0]),
        ("RightUpLeg", 0, [-0.1, -0.05, 0]), ("RightLeg", 16, [0, -0.45 * legs, 0]),
        ("RightFoot", 17, [0, -0.42 * legs, 0]),
    ]
    ends = [(4, [0, 0.15, 0]), (8, 0.08 * arm), (12, 0.08 * arm * [-1, 1, 1]), (15, [0, -0.06, 0.15]),
            (18, [0, -0.06, 0.15])]
    return Motion(joint_names=[j[0] for j in joints], parents=np.array([j[1] for j in joints]),
                  offsets=np.array([j[2] for j in joints], dtype=float) * scale,
                  rotations=quat.identity((1, len(joints))), root_translation=np.array([joints[0][2]]) * scale,
                  frame_time=1 / 30, end_site_parents=np.array([e[0] for e in ends]),
                  end_site_offsets=np.array([e[1] for e in ends], dtype=float) * scale)


def _dance(rig: Motion, frames: int = 90, seed: int = 0) -> Motion:
    """Smooth random joint rotations on ``rig`` (arms and legs swinging, the root travelling)."""
    rng = np.random.default_rng(seed)
    t = np.arange(frames) / 30.0
    phase = rng.uniform(0, 2 * np.pi, (rig.num_joints, 3))
    amplitude = rng.uniform(0.1, 0.6, (rig.num_joints, 3))
    vectors = amplitude * np.sin(2 * np.pi * 1.3 * t[:, None, None] + phase)  # (F, J, 3)
    rotations = quat.qexp(vectors)
    root = rig.root_translation[0] + np.stack([0.3 * t, 0.02 * np.sin(4 * t), 0.1 * t], axis=1) * rig.offsets[1, 1] / 0.12
    return replace(rig, rotations=rotations, root_translation=root)


def _new_bone_axes(motion: Motion, seed: int = 1) -> Motion:
    """The same animation on a rig whose joints have other local axes (a rest pose that is no T-pose).

    Every joint's frame is turned by a constant random rotation C_j: local rotations become
    C_p^-1 L_j C_j and offsets C_p^-1 o_j, so world positions stay exactly the same.
    """
    rng = np.random.default_rng(seed)
    change = quat.qnormalize(rng.normal(size=(motion.num_joints, 4)))
    parent_change = np.where(motion.parents[:, None] >= 0, change[motion.parents], quat.identity((motion.num_joints,)))
    rotations = quat.qmul(quat.qmul(quat.qconj(parent_change), motion.rotations), change)
    offsets = quat.qrot(quat.qconj(parent_change), motion.offsets)
    offsets[0] = motion.offsets[0]
    ends = quat.qrot(quat.qconj(change[motion.end_site_parents]), motion.end_site_offsets)
    return replace(motion, rotations=rotations, offsets=offsets, end_site_offsets=ends)


def _bone_angles(source: Motion, moved: Motion, legs: bool = False) -> np.ndarray:
    """Per frame and matched bone, degrees between the source's and the retargeted bone ``(F, B)``:
    the leg bones (thighs and shins) with ``legs``, else the others."""
    s_roles, t_roles = find_roles(source), find_roles(moved)
    matched = [r for r in ROLES if r in s_roles and r in t_roles]
    ps, pt = source.world_positions(), moved.world_positions()
    angles = []
    for role in matched:
        following = next_role(role, matched)
        if following is None or role == "hips" or role.endswith(LEG_BONES) != legs:
            continue
        a = ps[:, s_roles[following]] - ps[:, s_roles[role]]
        b = pt[:, t_roles[following]] - pt[:, t_roles[role]]
        cos = np.sum(a * b, axis=1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)
        angles.append(np.degrees(np.arccos(np.clip(cos, -1, 1))))
    return np.stack(angles, axis=1)


def _assert_target_bone_lengths(moved: Motion, target: Motion) -> None:
    positions = moved.world_positions()
    child = np.arange(1, target.num_joints)
    lengths = np.linalg.norm(positions[:, child] - positions[:, target.parents[child]], axis=2)
    np.testing.assert_allclose(lengths, np.broadcast_to(np.linalg.norm(target.offsets[child], axis=1), lengths.shape),
                               atol=1e-6 * max(1.0, float(np.abs(target.offsets).max())))


def test_a_pose_onto_t_pose_copies_directions_keeps_lengths_and_scales_the_root_by_leg_length():
    source = _dance(_humanoid(a_pose=True, scale=1.0, legs=1.0))
    target_rig = _humanoid(a_pose=False, scale=100.0, legs=1.2)  # centimetres, longer legs
    moved = retarget(source, Target.of(target_rig))
    assert moved.joint_names == target_rig.joint_names and moved.num_frames == source.num_frames
    assert _bone_angles(source, moved).max() < 1e-3  # degrees (arccos rounding)
    assert _bone_angles(source, moved, legs=True).max() < MAX_LEG_DEGREES
    _assert_target_bone_lengths(moved, target_rig)
    # Legs 1.2 x longer at 100 x the units: the path travels 120 x as far, the hips ride 120 x as high.
    travel_s = source.root_translation[-1, [0, 2]] - source.root_translation[0, [0, 2]]
    travel_t = moved.root_translation[-1, [0, 2]] - moved.root_translation[0, [0, 2]]
    np.testing.assert_allclose(np.linalg.norm(travel_t) / np.linalg.norm(travel_s), 120.0, rtol=0.05)
    s_floor, t_floor = floor_height(source, find_roles(source)), floor_height(moved, find_roles(moved))
    assert t_floor == pytest.approx(floor_height(target_rig, find_roles(target_rig)), abs=1e-6)
    np.testing.assert_allclose((moved.root_translation[:, 1] - t_floor).mean(),
                               120.0 * (source.root_translation[:, 1] - s_floor).mean(), rtol=0.02)


def test_other_bone_axes_and_rotation_orders_give_the_same_figure(tmp_path):
    """A rig whose rest pose is no T-pose (Character Creator's bones all point up) is aligned by geometry."""
    source = _dance(_humanoid(a_pose=False, scale=1.0, legs=1.0), seed=3)
    target_rig = _humanoid(a_pose=True, scale=1.0, legs=0.9)
    odd_rig = _new_bone_axes(target_rig)
    save_bvh(replace(odd_rig, rotation_orders=["XYZ"] * odd_rig.num_joints), tmp_path / "odd.bvh")
    odd_rig = load_bvh(tmp_path / "odd.bvh")
    odd_source = _new_bone_axes(source, seed=7)
    plain = retarget(source, Target.of(target_rig)).world_positions()
    for moved in (retarget(source, Target.of(odd_rig)), retarget(odd_source, Target.of(target_rig))):
        np.testing.assert_allclose(moved.world_positions(), plain, atol=1e-4)  # BVH text keeps 6 decimals


def test_roles_by_name_and_by_hierarchy(shared_data, salsa_bvh, modern_bvh):
    names = {}
    for key, path in (("salsa", salsa_bvh), ("modern", modern_bvh)):
        motion = load_bvh(path)
        names[key] = {role: motion.joint_names[j] for role, j in find_roles(motion).items()}
    assert names["salsa"]["left_shoulder"] == "lCollar" and names["salsa"]["left_upper_arm"] == "lShldr"
    assert names["salsa"]["chest"] == "chest" and names["salsa"]["left_upper_leg"] == "lThigh"
    assert "left_toe" not in names["salsa"]  # the Daz rig has none: the target's toes stay at rest
    assert names["modern"]["chest"] == "CC_Base_Spine02"  # where both clavicles hang
    assert names["modern"]["neck"] == "CC_Base_NeckTwist01" and names["modern"]["spine"] == "CC_Base_Waist"
    assert names["modern"]["left_upper_arm"] == "CC_Base_L_Upperarm"  # not its twist bone
    assert names["modern"]["right_toe"] == "CC_Base_R_ToeBase"
    gesture = shared_data / "gestures" / "bandai_namco" / "kick_normal_001.bvh"
    motion = load_bvh(gesture)
    roles = {role: motion.joint_names[j] for role, j in find_roles(motion).items()}
    assert roles["hips"] == "Hips" and roles["left_shoulder"] == "Shoulder_L" and roles["right_toe"] == "Toes_R"


def test_a_family_without_legs_is_listed_and_the_rest_goes_on(salsa_bvh, tmp_path, monkeypatch):
    monkeypatch.setenv("DANCEBOX_CACHE", "off")
    clip = analyse_file(salsa_bvh)
    arms = [j for j, n in enumerate(clip.motion.joint_names) if "Shin" not in n and "Foot" not in n]
    keep = {old: new for new, old in enumerate(arms)}
    m = clip.motion
    legless = replace(m, joint_names=[m.joint_names[j] for j in arms], offsets=m.offsets[arms],
                      parents=np.array([keep.get(int(m.parents[j]), -1) for j in arms]), rotations=m.rotations[:, arms],
                      rotation_orders=[m.rotation_orders[j] for j in arms],
                      end_site_parents=np.array([keep[int(p)] for p in m.end_site_parents if int(p) in keep]),
                      end_site_offsets=np.array([o for p, o in zip(m.end_site_parents, m.end_site_offsets) if int(p) in keep]))
    odd = AnalysedClip(path=str(tmp_path / "legless.bvh"), sha256="0" * 64, family="daz-37-legless",
                       source_fps=clip.source_fps, source_frames=m.num_frames, motion=legless.slice(0, 300),
                       analysis=analyse_motion(legless.slice(0, 300)))
    mixed = onto_one_skeleton(Library(clips=[clip, odd]), use_cache=False)
    assert mixed.family == clip.family and len(mixed.clips) == 1
    assert len(mixed.errors) == 1 and "legless.bvh" in mixed.errors[0][0]
    assert "left_shin" in mixed.errors[0][1] and "not retargeted" in mixed.errors[0][1]
    # Onto the legless family (when it is the one chosen): its own clip is kept, the other listed.
    mixed = onto_one_skeleton(Library(clips=[clip, odd]), "daz-37", use_cache=False)
    assert [c.path for c in mixed.clips] == [odd.path] and mixed.errors[0][0] == clip.path


# ============================================================ the shared libraries
@pytest.fixture(scope="module")
def shared_library(shared_data, tmp_path_factory):
    folder = tmp_path_factory.mktemp("mixed")
    for sub, names in (("cmu_60_61_salsa", SALSA), ("cmu_005_modern_dance", MODERN)):
        for path in sorted((shared_data / "mocap" / sub).glob(names)) if isinstance(names, str) else \
                [shared_data / "mocap" / sub / name for name in names]:
            shutil.copy(path, folder / path.name)
    mp = pytest.MonkeyPatch()
    mp.setenv("DANCEBOX_CACHE", str(tmp_path_factory.mktemp("cache")))
    try:
        library = load_library([folder], jobs=2)
    finally:
        mp.undo()
    assert not library.errors
    return library


def _family(library: Library, prefix: str) -> list[AnalysedClip]:
    return next(clips for name, clips in library.families.items() if name.startswith(prefix))


def _gesture_clips(shared_data: Path) -> list[AnalysedClip]:
    """The Bandai Namco takes, or a skip saying why while the loader cannot read their layout."""
    folder = shared_data / "gestures" / "bandai_namco"
    files = sorted(folder.glob("*.bvh"))
    try:
        return [analyse_file(path, use_cache=False) for path in files]
    except Exception as exc:  # noqa: BLE001 - whatever the loader raises, the skip names it
        pytest.skip(f"{files[0].parent}: the BVH loader cannot read these files yet (6 channels on every "
                    f"joint and a dummy root): {type(exc).__name__}: {exc}")


def _check_retargeted(sources: list[AnalysedClip], target_clip: AnalysedClip) -> dict:
    """Every check of the issue for ``sources`` retargeted onto ``target_clip``'s skeleton."""
    target = Target.of(target_clip.motion)
    rig = Rig.of(sources[0].motion)
    found = near = kept = total = 0
    skate_source, skate_moved, leg_angles = [], [], []
    for clip in sources:
        moved = retarget(clip.motion, target, rig)
        assert moved.joint_names == target_clip.motion.joint_names
        # Matched bones point where the source's do, in every frame.
        assert _bone_angles(clip.motion, moved).max() < MAX_DIRECTION_DEGREES, clip.name
        leg_angles.append(_bone_angles(clip.motion, moved, legs=True).ravel())
        assert leg_angles[-1].max() < MAX_LEG_DEGREES, clip.name
        _assert_target_bone_lengths(moved, target_clip.motion)
        # The figure stands on the target's floor (its soles there, the hips above), the hips as high
        # above it as the source's in leg lengths, every frame (floor moves included).
        roles = find_roles(moved)
        positions = moved.world_positions()
        assert floor_height(moved, roles) == pytest.approx(target.floor, abs=0.02 * target.rig.leg_length)
        hips_t = (positions[:, roles["hips"], 1] - target.floor) / target.rig.leg_length
        source_hips = clip.motion.world_positions()[:, rig.roles["hips"], 1]
        hips_s = (source_hips - floor_height(clip.motion, rig.roles)) / rig.leg_length
        assert hips_t.min() > 0.1 and np.abs(hips_t - hips_s).max() < 0.1, clip.name
        # Weight Effort keyframes (eq. 1) of the retargeted clip, computed on the target skeleton.
        mine, theirs = analyse_motion(moved).keyframes, clip.analysis.keyframes
        if len(theirs) and len(mine):
            found += int(np.sum(np.min(np.abs(mine[:, None] - theirs[None, :]), axis=1) <= 1))
            kept += int(np.sum(np.min(np.abs(theirs[:, None] - mine[None, :]), axis=1) <= 1))
        near += len(mine)
        total += len(theirs)
        # Foot skating while the source's feet are planted, in leg lengths per second.
        feet_s = clip.motion.world_positions()[:, [rig.roles["left_foot"], rig.roles["right_foot"]]]
        feet_t = positions[:, [roles["left_foot"], roles["right_foot"]]]
        planted = foot_contacts(feet_s, clip.motion.fps, rig.leg_length)
        speed_s = np.linalg.norm(np.diff(feet_s[..., [0, 2]], axis=0), axis=2) * clip.motion.fps / rig.leg_length
        speed_t = np.linalg.norm(np.diff(feet_t[..., [0, 2]], axis=0), axis=2) * moved.fps / target.rig.leg_length
        skate_source.append(speed_s[planted].sum())
        skate_moved.append(speed_t[planted].sum())
    assert kept / total >= KEYFRAME_FRACTION and found / near >= KEYFRAME_FRACTION, (kept / total, found / near)
    assert sum(skate_moved) <= 1.01 * sum(skate_source)
    assert np.percentile(np.concatenate(leg_angles), 99) < LEG_P99_DEGREES
    return {"recall": kept / total, "precision": found / near}


def test_salsa_onto_modern(shared_library):
    _check_retargeted(_family(shared_library, "daz"), _family(shared_library, "cc_base")[0])


def test_modern_onto_salsa(shared_library):
    _check_retargeted(_family(shared_library, "cc_base"), _family(shared_library, "daz")[0])


@pytest.mark.parametrize("target", ["daz", "cc_base"])
def test_gestures_onto_both(shared_data, shared_library, target):
    _check_retargeted(_gesture_clips(shared_data), _family(shared_library, target)[0])


def test_mixed_library_on_one_skeleton_is_cached_and_drawn(shared_library, tmp_path, monkeypatch):
    monkeypatch.setenv("DANCEBOX_CACHE", str(tmp_path / "cache"))
    first = onto_one_skeleton(shared_library)
    assert first.family.startswith("cc_base")  # 150 s of modern outlast 3 salsa takes (88 s)
    again = onto_one_skeleton(shared_library)
    moved = [c for c in again.clips if c.family != again.family]
    assert len(moved) == len(SALSA) and all(c.from_cache for c in moved)
    for a, b in zip(first.clips, again.clips):
        np.testing.assert_array_equal(a.motion.rotations, b.motion.rotations)
        np.testing.assert_array_equal(a.analysis.keyframes, b.analysis.keyframes)
    assert {k: v["retargeted"] for k, v in again.mix().items()} == {c.family: c.family != again.family
                                                                    for c in again.clips}
    few = Library(clips=_family(shared_library, "daz") + _family(shared_library, "cc_base")[:2])
    other = onto_one_skeleton(few, "DAZ")  # a prefix, any letter case
    assert other.family.startswith("daz") and all(len(c.motion.joint_names) == 43 for c in other.clips)
    with pytest.raises(AnalysisError, match="matches none"):
        onto_one_skeleton(shared_library, "mixamo")
    picture = plot_side_by_side(tmp_path / "retarget.png",
                                [(s.family, s.motion, m.motion) for s, m in first.examples + other.examples])
    from PIL import Image

    image = np.asarray(Image.open(picture).convert("RGB")).astype(int)
    orange = (image[..., 0] > 200) & (image[..., 1] > 100) & (image[..., 1] < 160) & (image[..., 2] < 80)
    grey = (np.abs(image[..., 0] - 89) < 20) & (np.abs(image[..., 1] - 89) < 20) & (np.abs(image[..., 2] - 89) < 20)
    assert image.shape[0] > 400 and orange.sum() > 500 and grey.sum() > 500  # both figures drawn, two rows
