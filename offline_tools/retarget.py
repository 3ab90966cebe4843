"""Retargeting: a clip of one skeleton family played by another skeleton, keeping what eq. 1 measures.

A user's library mixes skeletons (CMU, Character Creator, Daz, game exports), while a database plays
one. Every clip of another family is moved onto the target skeleton before the build:

1. **Joints matched by role** (:func:`find_roles`): hips, spine, chest, neck, head, shoulders
   (clavicles), upper arms, forearms, hands, upper legs, shins, feet, toes. The roles
   :func:`appliance.motion.find_joint` knows come from it (names); the others from the hierarchy
   (the upper arm is the forearm's nearest dance ancestor, the chest is where both arms hang from,
   the neck the joint after the chest towards the head). Fingers, twist and share bones, face
   joints, and any role one skeleton lacks are left at rest (identity local rotation).
2. **Rest poses aligned** (:func:`reference_pose`): each skeleton is put into one canonical T-pose,
   Y up, facing +Z, left +X: the trunk straight up, arms out sideways, legs straight down, feet
   forward, with the hips, chest, head and hands also turned about their bones (left-right axis,
   eyes, index-to-pinky). Rest poses of any kind (T-pose, A-pose, Character Creator's all-bones-up
   rig) and any bone axes or rotation orders meet there, since only the joints' positions are read.
3. **World-space rotations copied**: each matched joint turns, in world space, by what the source
   joint turns away from its own canonical pose; then a small swing makes the bone towards the next
   matched joint point exactly where the source's does (the two skeletons may put intermediate
   joints, such as a second spine joint, differently). Joint speeds relative to the parent, which
   eq. 1 sums, are kept; bone lengths are the target's, because only rotations are written.
4. **Root path scaled by leg length** (thigh + shin + ankle chain): the hips' height above the floor
   and the horizontal path scale together, so the feet keep their contacts on the longer or shorter
   legs. The floor of each side is measured (lowest foot point), so a library whose floor is not at
   zero lands on the target's floor.

Retargeted clips are analysed again on the target skeleton (the database compares intensities of
all clips with the target's eq. 1 weights) and cached like the motion analysis, keyed by the source
file, the target's reference file and the settings: a warm build retargets nothing.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from appliance.errors import AnalysisError
from appliance.motion import Motion, find_joint
from appliance.motion import quaternions as quat

from .motion_analysis import (ENTRY_SUFFIX, AnalysedClip, MotionSettings, _read_entry, _write_entry, analyse_motion,
                              cache_dir, is_dance_joint)

RETARGET_VERSION = 2  # bump when the mapping changes, so cached retargeted clips are not reused

TRUNK = ("hips", "spine", "chest", "neck", "head")
ARM = ("shoulder", "upper_arm", "forearm", "hand")
LEG = ("upper_leg", "shin", "foot", "toe")
CHAINS = [TRUNK] + [tuple(f"{side}_{part}" for part in chain) for chain in (ARM, LEG) for side in ("left", "right")]
ROLES = tuple(role for chain in CHAINS for role in chain)
REQUIRED = ("hips", "head", "left_upper_arm", "left_forearm", "left_hand", "right_upper_arm", "right_forearm",
            "right_hand", "left_upper_leg", "left_shin", "left_foot", "right_upper_leg", "right_shin", "right_foot")

_X, _Y, _Z = np.eye(3)
_CANONICAL = {"hips": _Y, "spine": _Y, "chest": _Y, "neck": _Y, "head": _Y,
              "left_shoulder": _X, "left_upper_arm": _X, "left_forearm": _X, "left_hand": _X,
              "right_shoulder": -_X, "right_upper_arm": -_X, "right_forearm": -_X, "right_hand": -_X,
              "left_upper_leg": -_Y, "left_shin": -_Y, "left_foot": _Z, "left_toe": _Z,
              "right_upper_leg": -_Y, "right_shin": -_Y, "right_foot": _Z, "right_toe": _Z}


# ================================================================================== roles
def find_roles(motion: Motion) -> dict[str, int]:
    """Joint index per body role (:data:`ROLES`) the skeleton has; missing roles are left out."""
    roles: dict[str, int] = {}
    for role in ("hips", "head", "left_forearm", "right_forearm", "left_hand", "right_hand", "left_shin",
                 "right_shin", "left_foot", "right_foot", "left_toe", "right_toe"):
        try:
            roles[role] = find_joint(motion, role)
        except KeyError:
            pass
    parents = motion.parents
    for side in ("left", "right"):
        if f"{side}_forearm" in roles:
            roles[f"{side}_upper_arm"] = _dance_ancestor(motion, roles[f"{side}_forearm"])
        if f"{side}_shin" in roles:
            roles[f"{side}_upper_leg"] = _dance_ancestor(motion, roles[f"{side}_shin"])
    if "left_upper_arm" in roles and "right_upper_arm" in roles:
        left, right = int(parents[roles["left_upper_arm"]]), int(parents[roles["right_upper_arm"]])
        if left == right:  # arms straight from the chest, no clavicles
            roles["chest"] = left
        elif left >= 0 and parents[left] == parents[right]:
            roles["left_shoulder"], roles["right_shoulder"] = left, right
            roles["chest"] = int(parents[left])
    if "chest" in roles:
        trunk = _path(parents, roles["hips"], roles["chest"])
        if len(trunk) > 2:
            roles["spine"] = trunk[1]
        if "head" in roles:
            neck = _path(parents, roles["chest"], roles["head"])
            if len(neck) > 2:
                roles["neck"] = neck[1]
    return {role: roles[role] for role in ROLES if role in roles and roles[role] >= 0}


def _dance_ancestor(motion: Motion, joint: int) -> int:
    """The nearest ancestor that is neither a twist/share helper nor at the same place as its child."""
    parent = int(motion.parents[joint])
    while parent > 0 and not is_dance_joint(motion.joint_names[parent]):
        parent = int(motion.parents[parent])
    return parent


def _path(parents: np.ndarray, top: int, bottom: int) -> list[int]:
    """Joints from ``top`` down to ``bottom`` (both included), or [] when ``bottom`` is not below ``top``."""
    path = [bottom]
    while path[-1] != top:
        if path[-1] < 0:
            return []
        path.append(int(parents[path[-1]]))
    return path[::-1]


def missing_roles(roles: dict[str, int]) -> list[str]:
    """Roles a skeleton must have to be retargeted (from or onto) that it lacks."""
    return [role for role in REQUIRED if role not in roles]


# ======================================================================== reference pose
@dataclass
class Rig:
    """One skeleton prepared for retargeting.

    Attributes
    ----------
    roles : dict[str, int]
        Joint per role.
    local : np.ndarray [shape=(J, 4)]
        Local rotations of the canonical T-pose.
    world : np.ndarray [shape=(J, 4)]
        Their world rotations.
    positions : np.ndarray [shape=(J, 3)]
        Joint positions of the canonical pose, root at the origin.
    leg_length : float
        Mean of the two legs' upper-leg-to-ankle chains, in the skeleton's units.
    """

    roles: dict[str, int]
    local: np.ndarray
    world: np.ndarray
    positions: np.ndarray
    leg_length: float

    @classmethod
    def of(cls, motion: Motion) -> "Rig":
        roles = find_roles(motion)
        lacking = missing_roles(roles)
        if lacking:
            raise AnalysisError(f"{motion.name or 'skeleton'}: cannot retarget: no joint found for "
                                f"{', '.join(lacking)} (joints: {', '.join(motion.joint_names[:30])})")
        local, world, positions = reference_pose(motion, roles)
        legs = [_chain_length(motion, roles[f"{s}_upper_leg"], roles[f"{s}_foot"]) for s in ("left", "right")]
        return cls(roles=roles, local=local, world=world, positions=positions, leg_length=float(np.mean(legs)))


def _chain_length(motion: Motion, top: int, bottom: int) -> float:
    return float(sum(np.linalg.norm(motion.offsets[j]) for j in _path(motion.parents, top, bottom)[1:]))


def next_role(role: str, roles: Sequence[str] | dict) -> str | None:
    """The next role down ``role``'s chain among ``roles`` (spine -> chest -> neck -> head, ...)."""
    for chain in CHAINS:
        if role in chain:
            for later in chain[chain.index(role) + 1:]:
                if later in roles:
                    return later
    return None


def _tip(motion: Motion, rest: np.ndarray, roles: dict[str, int], role: str) -> np.ndarray:
    """Rest-pose vector from a role's joint along its bone: to the next role, else its End Sites or children."""
    joint = roles[role]
    following = next_role(role, roles)
    if following is not None and role != "hips":
        return rest[roles[following]] - rest[joint]
    points = [motion.num_joints + e for e, p in enumerate(motion.end_site_parents) if p == joint]
    if not points and role != "head":
        points = [j for j, p in enumerate(motion.parents) if p == joint]
    vectors = [rest[p] - rest[joint] for p in points]
    vectors = [v for v in vectors if np.linalg.norm(v) > 1e-6]
    if vectors:
        return np.mean(vectors, axis=0)
    # No bone beyond the joint (a head without an End Site): it continues its parent's bone.
    return rest[joint] - rest[int(motion.parents[joint])]


def _secondary(motion: Motion, rest: np.ndarray, roles: dict[str, int], role: str) -> tuple[np.ndarray, np.ndarray] | None:
    """(rest vector, canonical direction) that fixes a joint's turn about its bone, where one is known."""
    # Only joints reached through non-role joints (at identity in the T-pose) are read, so each
    # vector is in the role joint's own frame whatever the axes of the role joints in between.
    r = roles
    if role in ("hips", "chest"):
        limb = "upper_leg" if role == "hips" else ("shoulder" if "left_shoulder" in r else "upper_arm")
        return rest[r[f"left_{limb}"]] - rest[r[f"right_{limb}"]], _X
    if role == "head":
        eyes = [j for j in _descendants(motion, r["head"]) if "eye" in motion.joint_names[j].lower()]
        if len(eyes) == 2:
            return rest[eyes].mean(axis=0) - rest[r["head"]], _Z
        return None
    if role.endswith("_hand"):
        below = _descendants(motion, r[role])
        index = [j for j in below if "index" in motion.joint_names[j].lower()]
        pinky = [j for j in below if any(w in motion.joint_names[j].lower() for w in ("pinky", "little"))]
        if index and pinky:  # palm down in the T-pose: the index finger forward of the little finger
            return rest[min(index)] - rest[min(pinky)], _Z
    return None


def _descendants(motion: Motion, joint: int) -> list[int]:
    out, stack = [], [joint]
    while stack:
        j = stack.pop()
        children = [int(c) for c in np.flatnonzero(motion.parents == j)]
        out.extend(children)
        stack.extend(children)
    return sorted(out)


def reference_pose(motion: Motion, roles: dict[str, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The skeleton's canonical T-pose (module docstring, step 2).

    Returns
    -------
    local : np.ndarray [shape=(J, 4)]
    world : np.ndarray [shape=(J, 4)]
    positions : np.ndarray [shape=(J, 3)]
    """
    rest = motion.rest_positions()  # every rotation identity: rest vectors are local to each role joint
    by_joint = {j: role for role, j in roles.items()}
    joints = motion.num_joints
    local = quat.identity((joints,))
    world = quat.identity((joints,))
    positions = np.zeros((joints, 3))
    for j, p in enumerate(motion.parents):
        parent_world = world[p] if p >= 0 else quat.identity()
        if p >= 0:
            positions[j] = positions[p] + quat.qrot(parent_world, motion.offsets[j])
        guess = parent_world
        role = by_joint.get(j)
        if role is not None:
            primary = _tip(motion, rest, roles, role)
            if role == "hips":
                primary = rest[roles[next_role("hips", roles)]] - rest[j]
            second = _secondary(motion, rest, roles, role)
            if second is not None:
                guess = _frame_rotation(primary, second[0], _CANONICAL[role], second[1])
            else:
                guess = quat.qmul(rotation_between(quat.qrot(guess, primary), _CANONICAL[role]), guess)
        world[j] = guess
        local[j] = quat.qmul(quat.qconj(parent_world), guess) if p >= 0 else guess
    return quat.qnormalize(local), world, positions


def _frame_rotation(a: np.ndarray, s: np.ndarray, ca: np.ndarray, cs: np.ndarray) -> np.ndarray:
    """The rotation taking direction ``a`` onto ``ca`` and the plane of (a, s) onto that of (ca, cs)."""
    def frame(u: np.ndarray, v: np.ndarray) -> np.ndarray:
        u = u / np.linalg.norm(u)
        v = v - u * (u @ v)
        v = v / max(np.linalg.norm(v), 1e-12)
        return np.stack([u, v, np.cross(u, v)], axis=1)

    return quat.from_matrix(frame(ca, cs) @ frame(a, s).T)


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Shortest rotations taking directions ``a`` onto ``b``, ``(..., 3)`` -> ``(..., 4)``.

    Opposite directions turn about an axis perpendicular to ``a`` (any one does: the callers align
    the turn about the bone elsewhere).
    """
    a = a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-12)
    b = b / np.maximum(np.linalg.norm(b, axis=-1, keepdims=True), 1e-12)
    dot = np.sum(a * b, axis=-1, keepdims=True)
    q = np.concatenate([1.0 + dot, np.cross(a, b)], axis=-1)
    opposite = dot[..., 0] < -0.999999
    if np.any(opposite):
        other = np.where(np.abs(a[..., :1]) < 0.9, _X, _Z)
        perpendicular = np.cross(a, other)
        half_turn = np.concatenate([np.zeros_like(dot), perpendicular], axis=-1)
        q = np.where(opposite[..., None], half_turn, q)
    return quat.qnormalize(q)


# ============================================================================ retargeting
def floor_height(motion: Motion, roles: dict[str, int], samples: int = 400) -> float:
    """Height (Y) of the floor a clip stands on: the low 2nd percentile of its lowest foot point.

    Foot points are the feet, everything below them and their End Sites (soles and toe tips), so a
    rig without toe joints is measured at its toe tips, not its ankles.
    """
    feet = [roles[r] for r in ("left_foot", "right_foot")]
    below = set(feet)
    for foot in feet:
        below.update(_descendants(motion, foot))
    ends = [motion.num_joints + e for e, p in enumerate(motion.end_site_parents) if int(p) in below]
    step = max(1, motion.num_frames // samples)
    sample = replace(motion, rotations=motion.rotations[::step], root_translation=motion.root_translation[::step],
                     translations=None if motion.translations is None else motion.translations[::step])
    positions = sample.world_positions(include_end_sites=True)[:, sorted(below) + ends, 1]
    return float(np.percentile(positions.min(axis=1), 2.0))


@dataclass
class Target:
    """The skeleton clips are retargeted onto: a clip of the target family (its skeleton and floor)."""

    motion: Motion
    rig: Rig
    floor: float

    @classmethod
    def of(cls, motion: Motion) -> "Target":
        rig = Rig.of(motion)
        return cls(motion=motion, rig=rig, floor=floor_height(motion, rig.roles))


def retarget(source: Motion, target: Target, source_rig: Rig | None = None) -> Motion:
    """``source`` played by the target skeleton (module docstring, steps 3 and 4).

    Parameters
    ----------
    source : Motion
        Y up, any skeleton with the roles of :data:`REQUIRED`.
    target : Target
        The skeleton to play it on.
    source_rig : Rig, optional
        ``Rig.of(source)``, when already made for the source's family.

    Returns
    -------
    Motion
        ``F`` frames on the target skeleton (its joint names, offsets, End Sites and rotation
        orders), the source's frame rate and name; no animated joint translations.

    Raises
    ------
    AnalysisError
        A skeleton lacks a required role.
    """
    s_rig = source_rig or Rig.of(source)
    t_rig, skeleton = target.rig, target.motion
    matched = [role for role in ROLES if role in s_rig.roles and role in t_rig.roles]
    source_world = source.world_rotations()  # (F, Js, 4)
    source_pos = source.world_positions()  # (F, Js, 3)
    frames = source.num_frames
    role_world: dict[int, np.ndarray] = {}
    for role in matched:
        s, t = s_rig.roles[role], t_rig.roles[role]
        turn = quat.qmul(source_world[:, s], quat.qconj(s_rig.world[s]))  # away from the source's T-pose
        world = quat.qmul(turn, np.broadcast_to(t_rig.world[t], (frames, 4)))
        following = next_role(role, matched)
        if following is not None and role != "hips":
            bone = quat.qrot(quat.qconj(t_rig.world[t]), t_rig.positions[t_rig.roles[following]] - t_rig.positions[t])
            wanted = source_pos[:, s_rig.roles[following]] - source_pos[:, s]
            world = quat.qmul(rotation_between(quat.qrot(world, np.broadcast_to(bone, (frames, 3))), wanted), world)
        role_world[t] = world
    local, world = _locals(skeleton, t_rig, role_world, frames)
    root = _root_path(source, source_pos[:, s_rig.roles["hips"]], s_rig, target, world)
    moved = Motion(joint_names=list(skeleton.joint_names), parents=skeleton.parents.copy(),
                   offsets=skeleton.offsets.copy(), rotations=local, root_translation=root,
                   frame_time=source.frame_time, end_site_parents=skeleton.end_site_parents.copy(),
                   end_site_offsets=skeleton.end_site_offsets.copy(),
                   rotation_orders=list(skeleton.rotation_orders), name=source.name)
    scale = t_rig.leg_length / max(s_rig.leg_length, 1e-9)
    _keep_contacts(moved, t_rig, source_pos, s_rig, scale)
    _pin_planted_feet(moved, t_rig, source_pos, s_rig, scale)
    # Feet of other proportions (ankle height, toe length) reach a little above or below: one shift
    # puts the clip's soles on the target's floor.
    moved.root_translation[:, 1] += target.floor - floor_height(moved, t_rig.roles)
    return moved


def foot_contacts(feet: np.ndarray, fps: float, leg_length: float) -> np.ndarray:
    """Per frame step f-1 -> f, whether each foot is planted: ``(F, n)`` positions -> ``(F-1, n)`` bools.

    The bench's definition (:func:`offline_tools.evaluate.foot_skating`), in leg lengths: within 3 %
    of the take's low foot height (2nd percentile) and moving slower than 0.5 per second vertically.
    """
    floor = np.percentile(feet[..., 1], 2.0)
    vertical = np.abs(np.diff(feet[..., 1], axis=0)) * fps / leg_length
    return (feet[1:, :, 1] < floor + 0.03 * leg_length) & (vertical < 0.5)


def _keep_contacts(moved: Motion, t_rig: Rig, source_pos: np.ndarray, s_rig: Rig, scale: float) -> None:
    """Shift the root horizontally so a planted foot moves as the source's does (scaled), no more.

    Other leg proportions (thigh to shin) turn the same joint angles into other foot paths; while a
    source foot is planted, the difference is taken back from the root, so the target's foot stays
    as still as the source's.
    """
    feet_s = source_pos[:, [s_rig.roles["left_foot"], s_rig.roles["right_foot"]]]
    feet_t = moved.world_positions()[:, [t_rig.roles["left_foot"], t_rig.roles["right_foot"]]]
    if len(feet_s) < 2:
        return
    planted = foot_contacts(feet_s, moved.fps, s_rig.leg_length)  # (F-1, 2)
    error = np.diff(feet_t[..., [0, 2]], axis=0) - scale * np.diff(feet_s[..., [0, 2]], axis=0)  # (F-1, 2, 2)
    count = planted.sum(axis=1, keepdims=True)
    drift = (error * planted[..., None]).sum(axis=1) / np.maximum(count, 1)
    correction = np.concatenate([np.zeros((1, 2)), -np.cumsum(drift, axis=0)])
    moved.root_translation[:, [0, 2]] += correction


def _locals(skeleton: Motion, rig: Rig, role_world: dict[int, np.ndarray], frames: int
            ) -> tuple[np.ndarray, np.ndarray]:
    """Local and world rotations ``(F, J, 4)``: matched joints as given, the others at their rest."""
    joints = skeleton.num_joints
    world = np.empty((frames, joints, 4))
    local = np.empty((frames, joints, 4))
    for j, p in enumerate(skeleton.parents):
        parent = world[:, p] if p >= 0 else quat.identity((frames,))
        if j in role_world:
            world[:, j] = role_world[j]
            local[:, j] = quat.qmul(quat.qconj(parent), role_world[j])
        else:
            rest = np.broadcast_to(rig.local[j], (frames, 4))  # identity, or the T-pose's for a role
            local[:, j] = rest
            world[:, j] = quat.qmul(parent, rest)
    local = quat.make_continuous(quat.qnormalize(local), axis=0)
    return local, world


def _root_path(source: Motion, source_hips: np.ndarray, s_rig: Rig, target: Target, world: np.ndarray) -> np.ndarray:
    """Root positions ``(F, 3)`` that put the target's hips on the source's path, scaled by leg length."""
    scale = target.rig.leg_length / max(s_rig.leg_length, 1e-9)
    source_floor = floor_height(source, s_rig.roles)
    hips = source_hips * scale
    hips[:, 1] = target.floor + (source_hips[:, 1] - source_floor) * scale
    skeleton = target.motion
    chain = _path(skeleton.parents, 0, target.rig.roles["hips"])
    below_root = np.zeros_like(hips)
    for j in chain[1:]:  # a dummy root above the hips: the hips hang at its offsets
        below_root += quat.qrot(world[:, int(skeleton.parents[j])], np.broadcast_to(skeleton.offsets[j], hips.shape))
    return hips - below_root


BLEND_OUT_FRAMES = 6  # a pinned foot eases back onto its own path over this many frames after lift-off


def _pin_planted_feet(moved: Motion, t_rig: Rig, source_pos: np.ndarray, s_rig: Rig, scale: float) -> None:
    """Two-bone leg IK while a source foot is planted: the ankle moves as the source's does (scaled).

    With both feet down, the root cannot take back what the other hip width and leg proportions do
    to the distance between the feet; bending the thigh and knee a little can. The foot keeps its
    world orientation; after lift-off the correction fades out over :data:`BLEND_OUT_FRAMES`.
    """
    frames = moved.num_frames
    if frames < 2:
        return
    feet_s = source_pos[:, [s_rig.roles["left_foot"], s_rig.roles["right_foot"]]]
    planted = foot_contacts(feet_s, moved.fps, s_rig.leg_length)  # (F-1, 2)
    positions = moved.world_positions()
    world = moved.world_rotations()
    hip_axis = positions[:, t_rig.roles["left_upper_leg"]] - positions[:, t_rig.roles["right_upper_leg"]]
    for k, side in enumerate(("left", "right")):
        thigh, shin, foot = (t_rig.roles[f"{side}_{part}"] for part in ("upper_leg", "shin", "foot"))
        if moved.parents[shin] != thigh or moved.parents[foot] != shin:
            continue  # helper joints inside the leg chain: leave the leg as it is
        offset = _ankle_offsets(positions[:, foot], feet_s[:, k], planted[:, k], scale)
        rows = np.flatnonzero(np.linalg.norm(offset, axis=1) > 1e-9 * t_rig.leg_length)
        if len(rows) == 0:
            continue
        h, kn, a = positions[rows, thigh], positions[rows, shin], positions[rows, foot]
        new_knee, new_ankle = _two_bone(h, kn, a, a + offset[rows], hip_axis[rows])
        turn_thigh = rotation_between(kn - h, new_knee - h)
        thigh_world = quat.qmul(turn_thigh, world[rows, thigh])
        shin_world = quat.qmul(turn_thigh, world[rows, shin])
        shin_world = quat.qmul(rotation_between(quat.qrot(turn_thigh, a - kn), new_ankle - new_knee), shin_world)
        parent = moved.parents[thigh]
        moved.rotations[rows, thigh] = quat.qmul(quat.qconj(world[rows, parent]), thigh_world)
        moved.rotations[rows, shin] = quat.qmul(quat.qconj(thigh_world), shin_world)
        moved.rotations[rows, foot] = quat.qmul(quat.qconj(shin_world), world[rows, foot])
    moved.rotations = quat.make_continuous(quat.qnormalize(moved.rotations), axis=0)


def _ankle_offsets(ankle: np.ndarray, source_ankle: np.ndarray, planted: np.ndarray, scale: float) -> np.ndarray:
    """Per frame, where the ankle should be minus where it is ``(F, 3)``: zero off the floor."""
    frames = len(ankle)
    offset = np.zeros((frames, 3))
    wanted = ankle[0].copy()
    fade = 0
    for f in range(1, frames):
        if planted[f - 1]:
            start = not planted[f - 2] if f >= 2 else True
            base = ankle[f - 1] + (offset[f - 1] if not start else 0.0)
            wanted = base + scale * (source_ankle[f] - source_ankle[f - 1])
            offset[f] = wanted - ankle[f]
            fade = BLEND_OUT_FRAMES
        elif fade > 0:
            fade -= 1
            offset[f] = offset[f - 1] * fade / (fade + 1)
    return offset


def _two_bone(hip: np.ndarray, knee: np.ndarray, ankle: np.ndarray, wanted: np.ndarray, axis: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
    """Knee and ankle positions ``(n, 3)`` that reach ``wanted`` with the same bone lengths, the knee
    on the side it was (``axis``, the hips' left-right line, decides for a straight leg)."""
    upper = np.linalg.norm(knee - hip, axis=1, keepdims=True)
    lower = np.linalg.norm(ankle - knee, axis=1, keepdims=True)
    reach = wanted - hip
    distance = np.linalg.norm(reach, axis=1, keepdims=True)
    direction = reach / np.maximum(distance, 1e-12)
    distance = np.clip(distance, np.abs(upper - lower) + 1e-6, upper + lower - 1e-6)
    side = (knee - hip) - direction * np.sum((knee - hip) * direction, axis=1, keepdims=True)
    fallback = np.cross(axis, direction)
    side = np.where(np.linalg.norm(side, axis=1, keepdims=True) > 1e-6 * upper, side, fallback)
    side /= np.maximum(np.linalg.norm(side, axis=1, keepdims=True), 1e-12)
    cos_hip = np.clip((upper ** 2 + distance ** 2 - lower ** 2) / (2 * upper * distance), -1.0, 1.0)
    new_knee = hip + upper * (cos_hip * direction + np.sqrt(1 - cos_hip ** 2) * side)
    return new_knee, hip + distance * direction


# ===================================================================== library and cache
def retarget_clip(clip: AnalysedClip, target: Target, target_sha256: str, settings: MotionSettings, *,
                  source_rig: Rig | None = None, use_cache: bool = True) -> AnalysedClip:
    """A library clip retargeted onto ``target`` and analysed there, through the on-disk cache.

    The result keeps the clip's path, file digest and ``family`` (its source family, which the
    database records); its motion and analysis are the target's.
    """
    cached = cached_retarget(clip, target_sha256, settings, use_cache=use_cache)
    if cached is not None:
        return cached
    motion = retarget(clip.motion, target, source_rig)
    motion.rotations = motion.rotations.astype(np.float32).astype(np.float64)  # as the database stores them
    out = replace(clip, motion=motion, analysis=analyse_motion(motion, settings), from_cache=False)
    entry = _retarget_entry(clip, target_sha256, settings, use_cache)
    if entry is not None:
        _write_entry(entry, out)
    return out


def cached_retarget(clip: AnalysedClip, target_sha256: str, settings: MotionSettings, *,
                    use_cache: bool = True) -> AnalysedClip | None:
    """The clip as :func:`retarget_clip` made it onto the target clip of that digest, if cached."""
    entry = _retarget_entry(clip, target_sha256, settings, use_cache)
    return _read_entry(entry, clip.path) if entry is not None and entry.exists() else None


def _retarget_entry(clip: AnalysedClip, target_sha256: str, settings: MotionSettings, use_cache: bool) -> Path | None:
    folder = cache_dir() if use_cache else None
    key = hashlib.sha256(f"{clip.sha256}|{target_sha256}|{settings.digest()}|{RETARGET_VERSION}".encode())
    return folder / f"retarget-{key.hexdigest()[:40]}{ENTRY_SUFFIX}" if folder else None


Progress = Callable[[int, int, str], None]


@dataclass
class MixedLibrary:
    """A library on one skeleton: its target family and every clip on it.

    Attributes
    ----------
    family : str
        The target family.
    clips : list[AnalysedClip]
        The target family's own clips first (the first one's skeleton is the database's), then the
        retargeted ones; ``clip.family`` is each clip's source family.
    errors : list[tuple[str, str]]
        ``(path, message)`` per clip that could not be retargeted.
    examples : list[tuple[AnalysedClip, AnalysedClip]]
        The first clip of each retargeted family, as read and as retargeted (for the report).
    """

    family: str
    clips: list[AnalysedClip]
    errors: list[tuple[str, str]]
    examples: list[tuple[AnalysedClip, AnalysedClip]] = field(default_factory=list)

    def mix(self) -> dict[str, dict]:
        """Per source family: clips, seconds and whether it was retargeted."""
        out: dict[str, dict] = {}
        for clip in self.clips:
            entry = out.setdefault(clip.family, {"clips": 0, "seconds": 0.0, "retargeted": clip.family != self.family})
            entry["clips"] += 1
            entry["seconds"] = round(entry["seconds"] + clip.motion.duration, 3)
        return out


def choose_family(families: dict[str, list], wanted: str | None, describe: str) -> str:
    """The target family: ``wanted`` (a name or a case-insensitive prefix), else the one with most motion.

    ``families`` is ordered by seconds of motion, largest first (:attr:`Library.families`).

    Raises
    ------
    AnalysisError
        ``wanted`` matches none or several of the families (the message lists them).
    """
    if wanted is None:
        return next(iter(families))
    exact = [name for name in families if name.lower() == wanted.lower()]
    matches = exact or [name for name in families if name.lower().startswith(wanted.lower())]
    if len(matches) != 1:
        how = "matches none" if not matches else f"matches {len(matches)}"
        raise AnalysisError(f"--skeleton {wanted!r} {how} of the families found: {describe}")
    return matches[0]


def onto_one_skeleton(library, family: str | None = None, settings: MotionSettings = MotionSettings(), *,
                      use_cache: bool = True, progress: Progress | None = None) -> MixedLibrary:
    """Every clip of ``library`` on one skeleton family, the others retargeted onto it.

    Parameters
    ----------
    library : offline_tools.library.Library
    family : str, optional
        ``--skeleton``: a family name or a case-insensitive prefix; by default the family with the
        most seconds of motion.
    progress : callable, optional
        ``progress(done, total, name)`` per retargeted clip.

    Raises
    ------
    AnalysisError
        The library is empty or ``family`` matches no single family. A clip that cannot be
        retargeted (its skeleton, or the target's, has no recognisable legs, arms or head) is
        listed in ``errors`` and the rest goes on.
    """
    families = library.families
    if not families:
        where = f" under {', '.join(library.folders)}" if getattr(library, "folders", None) else ""
        if library.errors:
            detail = f"; {len(library.errors)} file(s) failed, first: {library.errors[0][1]}"
        else:
            detail = " (no file ending in .bvh there, in any subfolder or linked folder)"
        raise AnalysisError(f"the motion library is empty: no readable BVH file{where}{detail}")
    name = choose_family(families, family, library.describe_families())
    own = families[name]
    others = [clip for other, clips in families.items() if other != name for clip in clips]
    mixed = MixedLibrary(family=name, clips=list(own), errors=[])
    if not others:
        return mixed
    target: Target | None = None  # made at the first clip not in the cache: a warm build needs no rig
    rigs: dict[str, Rig | AnalysisError] = {}
    for done, clip in enumerate(others, 1):
        moved = cached_retarget(clip, own[0].sha256, settings, use_cache=use_cache)
        if moved is not None:
            mixed.clips.append(moved)
            if all(source.family != clip.family for source, _ in mixed.examples):
                mixed.examples.append((clip, moved))
            if progress is not None:
                progress(done, len(others), Path(clip.path).name)
            continue
        if target is None:
            try:
                target = Target.of(own[0].motion)
            except AnalysisError as exc:  # the target's own clips still make a database: list the rest
                mixed.errors += [(c.path, f"not retargeted onto {name}: {exc}") for c in others[done - 1:]]
                return mixed
        try:
            if clip.family not in rigs:
                try:
                    rigs[clip.family] = Rig.of(clip.motion)
                except AnalysisError as exc:
                    rigs[clip.family] = exc
            rig = rigs[clip.family]
            if isinstance(rig, AnalysisError):
                raise rig
            moved = retarget_clip(clip, target, own[0].sha256, settings, source_rig=rig, use_cache=use_cache)
            mixed.clips.append(moved)
            if all(source.family != clip.family for source, _ in mixed.examples):
                mixed.examples.append((clip, moved))
        except AnalysisError as exc:
            mixed.errors.append((clip.path, f"not retargeted onto {name}: {exc}"))
        if progress is not None:
            progress(done, len(others), Path(clip.path).name)
    return mixed


# ============================================================================== the report
def plot_side_by_side(path: str | os.PathLike, pairs: list[tuple[str, Motion, Motion]], frames: int = 4) -> str:
    """Source and retargeted figures side by side, a few frames per family (the user's check).

    Parameters
    ----------
    pairs : list of (label, source, retargeted)
        One row each; ``frames`` evenly spaced frames of the clip are drawn, the source in grey on
        the left, the retargeted figure in orange on the right, both on the floor line.
    """
    from .report import _pyplot

    plt = _pyplot()
    fig, axes = plt.subplots(len(pairs), frames, figsize=(3.2 * frames, 3.4 * len(pairs)), dpi=90, squeeze=False)
    for row, (label, source, moved) in enumerate(pairs):
        picks = np.linspace(0, source.num_frames - 1, frames + 2)[1:-1].astype(int)
        for col, f in enumerate(picks):
            ax = axes[row, col]
            for motion, shift, colour in ((source, -0.55, "0.35"), (moved, 0.55, "tab:orange")):
                _draw_figure(ax, motion, int(f), shift, colour)
            ax.set_aspect("equal")
            ax.set_xlim(-1.3, 1.3)
            ax.set_ylim(-0.1, 1.25)
            ax.axhline(0.0, color="0.7", linewidth=0.8)
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(f"{label}  t={f / source.fps:.1f} s" if col == 0 else f"t={f / source.fps:.1f} s", fontsize=8)
    fig.suptitle("source (grey, left) and retargeted (orange, right), front view, heights normalised", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return str(path)


def _draw_figure(ax, motion: Motion, frame: int, shift: float, colour: str) -> None:
    """One frame's bones, front view (X right-left, Y up), centred and scaled to the standing height."""
    from appliance.motion import figure_height

    one = motion.slice(frame, frame + 1)
    points = one.world_positions()[0]
    roles = find_roles(motion)
    floor = floor_height(one, roles) if all(r in roles for r in ("left_foot", "right_foot")) else points[:, 1].min()
    height = figure_height(motion)
    x = (points[:, 0] - points[0, 0]) / height + shift
    y = (points[:, 1] - floor) / height
    dance = [is_dance_joint(n) for n in motion.joint_names]
    for j, p in enumerate(motion.parents):
        if p >= 0 and dance[j]:
            ax.plot([x[p], x[j]], [y[p], y[j]], color=colour, linewidth=1.6, solid_capstyle="round")
