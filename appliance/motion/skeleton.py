"""What a skeleton is, whatever its naming: families, body-part roles, scale and up axis.

Libraries come in many skeletons (CMU, Mixamo, Character Creator, Daz/SecondLife, ...). The code
that needs a hand, a foot or the head asks for a *role* and this module finds the joint by name
conventions, so no stage hard-codes one skeleton's joint names.
"""

from __future__ import annotations

import functools
import hashlib
import re
from dataclasses import replace

import numpy as np

from . import quaternions as quat
from .motion import Motion

_PREFIXES = re.compile(r"^(mixamorig\d*[:_]|cc_base_|bip\d*[ _]|def[-_]|b_|j_|bn_)", re.IGNORECASE)
ROLES = ("hips", "spine", "chest", "neck", "head", "left_hand", "right_hand", "left_foot",
         "right_foot", "left_toe", "right_toe", "left_forearm", "right_forearm", "left_shin",
         "right_shin")
_PARTS = {
    "hips": ("hips", "hip", "pelvis"),
    "spine": ("spine", "abdomen", "spine1", "waist"),
    "chest": ("chest", "spine2", "spine3", "upperchest", "chest2", "thorax"),
    "neck": ("neck", "neck1", "neck2"),
    "head": ("head",),
    "hand": ("hand", "wrist"),
    "foot": ("foot", "ankle"),
    "toe": ("toe", "toes", "toebase", "toe_base", "ball"),
    "forearm": ("forearm", "lowerarm", "elbow", "forearm1", "lowarm"),
    "shin": ("shin", "calf", "leg", "lowerleg", "knee", "lowleg"),
}


@functools.lru_cache(maxsize=4096)   # find_joint splits every name once per role: 50 ms at engine start
def split_side(name: str) -> tuple[str | None, str]:
    """``('left'|'right'|None, part)`` of a joint name, e.g. ``'CC_Base_L_Hand' -> ('left', 'hand')``."""
    bare = _PREFIXES.sub("", name.strip())
    lower = bare.lower()
    for side, word, letter in (("left", "left", "l"), ("right", "right", "r")):
        if lower.startswith(word):
            return side, lower[len(word):].lstrip("_. ")
        if re.match(rf"^{letter}[_. ]", lower) or re.match(rf"^[{letter}{letter.upper()}][A-Z]", bare):
            return side, lower[1:].lstrip("_. ")
        if re.search(rf"[_. ]{letter}$", lower) or lower.endswith(word):
            return side, re.sub(rf"([_. ]{letter}|{word})$", "", lower)
    return None, lower


def children_of(parents: np.ndarray) -> list[list[int]]:
    """Each joint's children, in joint order, from ``parents (J,)`` (-1 for the root): ``(J,)`` lists."""
    children: list[list[int]] = [[] for _ in range(len(parents))]
    for joint, parent in enumerate(parents):
        if parent >= 0:
            children[int(parent)].append(joint)
    return children


def end_sites_by_joint(motion: Motion) -> dict[int, list[np.ndarray]]:
    """The End Site offsets ``(3,)`` under each joint that has any, keyed by joint index."""
    ends: dict[int, list[np.ndarray]] = {}
    for parent, offset in zip(motion.end_site_parents, motion.end_site_offsets):
        ends.setdefault(int(parent), []).append(offset)
    return ends


def _never_moves(motion: Motion, joint: int) -> bool:
    """Whether ``joint``'s local rotation and translation are the same in every frame (2 or more)."""
    if motion.num_frames < 2:
        return False
    local = motion.root_translation if joint == 0 else (
        motion.translations[:, joint] if motion.translations is not None else None)
    scale = 1e-9 * max(1.0, float(np.abs(motion.offsets).max(initial=0.0)))
    if local is not None and np.ptp(local, axis=0).max() > scale:
        return False
    turn = quat.qangle(quat.qmul(quat.qconj(motion.rotations[:1, joint]), motion.rotations[:, joint]))
    return bool(turn.max() < 1e-6)


def body_root(motion: Motion) -> int:
    """The joint that carries the body: the root, or the first joint below placement roots.

    Game pipelines (Bandai Namco's dataset, many Unity and Unreal exporters) put a dummy ROOT above
    the hips: one child, no End Site, never moving, while the hips' own position channels carry
    the body. Such roots are passed over (a chain of them too); any other root is the body root.
    """
    children = children_of(motion.parents)
    has_end = set(int(p) for p in motion.end_site_parents)
    joint = 0
    while len(children[joint]) == 1 and joint not in has_end and _never_moves(motion, joint):
        joint = children[joint][0]
    return joint


def rooted_at_body(motion: Motion) -> Motion:
    """``motion`` with the placement roots above :func:`body_root` folded into it, exactly.

    The body root becomes joint 0, its world rotation and position per frame the new root's, so
    every remaining joint stays where it was, frame for frame. Up axis, facing, the floor and foot
    contact then read the body as in any other file, and the database's root (rotations and one
    root translation) carries the dancer's travel. Returns ``motion`` itself when joint 0 already
    is the body root.
    """
    top = body_root(motion)
    if top == 0:
        return motion
    chain = set()
    joint = top
    while motion.parents[joint] >= 0:
        joint = int(motion.parents[joint])
        chain.add(joint)
    kept = [j for j in range(motion.num_joints) if j not in chain]
    remap = np.full(motion.num_joints, -1)
    remap[kept] = np.arange(len(kept))
    world_rotation = motion.rotations[:, top].copy()
    for j in sorted(chain, reverse=True):  # from the body root's parent up to joint 0
        world_rotation = quat.qmul(motion.rotations[:, j], world_rotation)
    root = motion.world_positions()[:, top]
    rotations = motion.rotations[:, kept].copy()
    rotations[:, 0] = world_rotation
    translations = None
    if motion.translations is not None:
        translations = motion.translations[:, kept].copy()
        translations[:, 0] = root
        scale = 1e-9 * max(1.0, float(np.abs(motion.offsets).max(initial=0.0)))
        if len(kept) < 2 or np.ptp(translations[:, 1:], axis=0).max() <= scale:
            translations = None  # below the body, the channels only restate the offsets
    ends = np.isin(motion.end_site_parents, kept)
    return replace(
        motion,
        joint_names=[motion.joint_names[j] for j in kept],
        parents=np.array([remap[motion.parents[j]] if j != top else -1 for j in kept], dtype=np.int64),
        offsets=motion.offsets[kept].copy(),
        rotations=rotations,
        root_translation=root.copy(),
        translations=translations,
        end_site_parents=remap[motion.end_site_parents[ends]].astype(np.int64),
        end_site_offsets=motion.end_site_offsets[ends].reshape(-1, 3).copy(),
        rotation_orders=[motion.rotation_orders[j] for j in kept],
    )


def find_joint(motion: Motion, role: str) -> int:
    """Index of the joint that plays ``role`` (one of :data:`ROLES`).

    Raises
    ------
    KeyError
        No joint matches; the message lists the joint names.
    """
    if role not in ROLES:
        raise KeyError(f"unknown role {role!r}; roles are {', '.join(ROLES)}")
    side, _, part = role.rpartition("_")
    side = side or None
    if role in ("hips", "spine", "chest", "neck", "head"):
        side, part = None, role
    wanted = _PARTS[part]
    sides = [split_side(n) for n in motion.joint_names]
    matches = [j for j, (s, p) in enumerate(sides) if s == side and p in wanted]
    if role == "hips" and not matches:
        return body_root(motion)
    if not matches:
        raise KeyError(f"no joint for role {role!r} in {motion.name or 'the skeleton'} "
                       f"(joints: {', '.join(motion.joint_names)})")
    # Prefer the name earliest in the part's synonym list, then the one nearest the root.
    return min(matches, key=lambda j: (wanted.index(sides[j][1]), j))


def skeleton_signature(motion: Motion) -> str:
    """Short hash of joint names and hierarchy: equal for files of the same skeleton."""
    text = "|".join(f"{n}<{p}" for n, p in zip(motion.joint_names, motion.parents))
    return hashlib.sha1(text.encode()).hexdigest()[:8]


def skeleton_family(motion: Motion) -> str:
    """A readable family name, e.g. ``'cc_base-100-1a2b3c4d'``: naming convention, joints, signature."""
    names = motion.joint_names
    lowered = [n.lower() for n in names]
    if any(n.startswith("cc_base_") for n in lowered):
        convention = "cc_base"
    elif any(n.startswith("mixamorig") for n in lowered):
        convention = "mixamo"
    elif "abdomen" in lowered or "lhand" in lowered:
        convention = "daz"
    elif "leftupleg" in lowered or "lhipjoint" in lowered:
        convention = "cmu"
    else:
        convention = re.sub(r"[^a-z0-9]+", "", lowered[0]) or "skeleton"
    return f"{convention}-{len(names)}-{skeleton_signature(motion)}"


def _stance(motion: Motion) -> np.ndarray | None:
    """Mean head-minus-feet vector over (a sample of) the animation, or None without those roles."""
    try:
        head = find_joint(motion, "head")
        feet = [find_joint(motion, "left_foot"), find_joint(motion, "right_foot")]
    except KeyError:
        return None
    step = max(1, motion.num_frames // 200)
    sample = replace(motion, rotations=motion.rotations[::step], root_translation=motion.root_translation[::step],
                     translations=None if motion.translations is None else motion.translations[::step])
    positions = sample.world_positions()
    return (positions[:, head] - positions[:, feet].mean(axis=1)).mean(axis=0)


def up_axis(motion: Motion) -> int:
    """Index (0=X, 1=Y, 2=Z) of the world axis the dancer stands along.

    Taken from the animation (head above the feet on average), because some rigs' rest pose, with
    every rotation at identity, is not a standing figure (Character Creator's legs point up).
    """
    stance = _stance(motion)
    if stance is not None and np.linalg.norm(stance) > 0:
        return int(np.argmax(np.abs(stance)))
    rest = motion.rest_positions()
    return int(np.argmax(np.ptp(rest, axis=0)))


def _chain_length(motion: Motion, joint: int) -> float:
    """Summed bone lengths from the body root (:func:`body_root`) down to ``joint``.

    Not from joint 0: a placement root's child holds the body's place in its offset, no bone.
    """
    length = 0.0
    top = body_root(motion)
    while motion.parents[joint] >= 0 and joint != top:
        length += float(np.linalg.norm(motion.offsets[joint]))
        joint = int(motion.parents[joint])
    return length


def figure_height(motion: Motion) -> float:
    """Standing height of the figure in the file's units.

    The longer leg chain (root to foot) plus the chain from the root to the head and the head's
    End Site: independent of the pose and of how the rest pose is set up. Falls back to the rest
    pose's extent for skeletons without recognisable feet and head.
    """
    try:
        head = find_joint(motion, "head")
        legs = max(_chain_length(motion, find_joint(motion, side)) for side in ("left_foot", "right_foot"))
    except KeyError:
        rest = motion.rest_positions()
        return float(np.ptp(rest, axis=0).max()) or 1.0
    head_top = [np.linalg.norm(o) for p, o in zip(motion.end_site_parents, motion.end_site_offsets) if p == head]
    height = legs + _chain_length(motion, head) + (max(head_top) if head_top else 0.0)
    return height if height > 0 else 1.0


def _head_points_down(motion: Motion, axis: int) -> bool:
    """Whether the figure stands along the negative ``axis`` (head below the feet)."""
    stance = _stance(motion)
    if stance is not None:
        return bool(stance[axis] < 0)
    rest = motion.rest_positions()  # no head by name: the tallest branch is taken as the head's side
    return rest[:, axis].max() - rest[0, axis] < rest[0, axis] - rest[:, axis].min()


def to_y_up(motion: Motion) -> Motion:
    """The same motion with Y up: a Z-up (or X-up) library is rotated as a whole, limbs untouched."""
    axis = up_axis(motion)
    if axis == 1:
        return motion
    # Rotate the world so that the detected up axis maps onto +Y.
    if axis == 2:
        q = quat.from_axis_angle(np.array([1.0, 0.0, 0.0]), np.array(-np.pi / 2))
    else:
        q = quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), np.array(np.pi / 2))
    if _head_points_down(motion, axis):
        q = quat.qmul(quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), np.array(np.pi)), q)
    rotations = motion.rotations.copy()
    rotations[:, 0] = quat.qmul(q, rotations[:, 0])
    return replace(motion, rotations=rotations, root_translation=quat.qrot(q, motion.root_translation))
