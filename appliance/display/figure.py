"""The dancer's geometry, in numpy: which bones are torso or limb, and capsules around them.

Pure numpy, no GL, so the shape rules are testable alone. Every size is a fraction of the
figure's height, so a skeleton in cm and one in metres look alike.

A capsule around the bone from ``p0`` to ``p1`` with radius ``r`` is exactly
``p0 + u * (p1 - p0) + r * (R @ d)`` over a unit mesh of ``(u, d)`` pairs (u = 0 at one end, 1 at
the other; d on the unit sphere, the lower hemisphere with u = 0), where R is any frame whose third
axis is the bone's direction; the normal is ``R @ d``. The renderer's vertex shader places one
static unit mesh so on every bone from the bone ends alone; `capsule_vertices` is the same
placement in numpy, the reference the shader follows (and the tests check).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from ..motion.skeleton import children_of, split_side

# Radii as fractions of figure height. Limbs scale with bone length (between the bounds) so
# finger and toe bones come out thin and arms thinner than thighs.
TORSO_RADIUS = 0.065
TORSO_BRANCH_RADIUS = 0.04
LIMB_RADIUS_PER_LENGTH = 0.2
LIMB_MIN_RADIUS = 0.006
LIMB_MAX_RADIUS = 0.042
HEAD_RADIUS = 0.062
# The spine is followed from the root while one child holds this share of the joints below.
SPINE_SHARE = 0.55
# Bones shorter than this (fingers, toes, face) cast no shadow blob.
SHADOW_MIN_BONE = 0.05
MAX_SHADOW_BLOBS = 16

TORSO_COLOR = (0.90, 0.66, 0.38)
LEFT_COLOR = (0.93, 0.42, 0.30)
RIGHT_COLOR = (0.30, 0.62, 0.92)


@dataclass(frozen=True)
class CapsuleMesh:
    """A unit capsule: ``u`` (V,) which end, ``d`` (V, 3) unit offsets, ``triangles`` (T, 3)."""

    u: np.ndarray
    d: np.ndarray
    triangles: np.ndarray


def capsule_mesh(sides: int = 10, rings: int = 3) -> CapsuleMesh:
    """Build the unit capsule mesh.

    Parameters
    ----------
    sides : int
        Vertices around the bone.
    rings : int
        Latitude steps per hemisphere (pole excluded).

    Returns
    -------
    CapsuleMesh
        ``sides * (2 * rings + 2)`` vertices and ``sides * (4 * rings)`` triangles, which wind
        counter-clockwise seen from outside.
    """
    angles = np.linspace(0.0, 2.0 * np.pi, sides, endpoint=False)
    latitudes = [(-np.pi / 2 + k * np.pi / 2 / rings, 0.0) for k in range(rings + 1)]
    latitudes += [(k * np.pi / 2 / rings, 1.0) for k in range(rings + 1)]
    u, d = [], []
    for phi, end in latitudes:
        ring = np.stack(
            [np.cos(phi) * np.cos(angles), np.cos(phi) * np.sin(angles), np.full(sides, np.sin(phi))],
            axis=1,
        )
        d.append(ring)
        u.append(np.full(sides, end))
    triangles = []
    last = len(latitudes) - 2
    for ring in range(len(latitudes) - 1):
        a = ring * sides + np.arange(sides)
        b = ring * sides + (np.arange(sides) + 1) % sides
        c, e = a + sides, b + sides
        # At a pole one triangle of each quad has two corners on the pole (no area): left out,
        # since the rasterizer would still set each of them up.
        if ring != 0:
            triangles.append(np.stack([a, b, e], axis=1))
        if ring != last:
            triangles.append(np.stack([a, e, c], axis=1))
    return CapsuleMesh(
        np.concatenate(u).astype(np.float32),
        np.concatenate(d).astype(np.float32),
        np.concatenate(triangles).astype(np.int64),
    )


@dataclass
class FigureLayout:
    """What is drawn for one skeleton: capsule list and shadow casters. Built once per skeleton.

    Attributes
    ----------
    starts, ends : np.ndarray [shape=(B,), dtype=int]
        Joint index at each end of each capsule (equal for a ball, such as the head).
    radii : np.ndarray [shape=(B,)]
        Capsule radii in the skeleton's units.
    colors : np.ndarray [shape=(B, 3)]
        RGB in [0, 1] per capsule.
    head : int or None
        Joint carrying the head ball (its capsule is the last one), if found.
    shadow_joints : np.ndarray [shape=(S,), dtype=int]
        Joints that cast a soft blob on the floor.
    """

    starts: np.ndarray
    ends: np.ndarray
    radii: np.ndarray
    colors: np.ndarray
    head: int | None
    shadow_joints: np.ndarray


def layout_figure(
    positions: np.ndarray,
    parents: np.ndarray,
    figure_height: float,
    joint_names=None,
) -> FigureLayout:
    """Decide the capsules of a skeleton from its hierarchy and one pose.

    Parameters
    ----------
    positions : np.ndarray [shape=(J, 3)]
        One pose, used for bone lengths (and for finding the head when names do not tell).
    parents : np.ndarray [shape=(J,), dtype=int]
    figure_height : float
    joint_names : sequence of str or None

    Returns
    -------
    FigureLayout
    """
    parents = np.asarray(parents, dtype=np.int64)
    count = parents.shape[0]
    children = children_of(parents)
    sizes = _subtree_sizes(parents)
    spine = _spine_chain(parents, children, sizes)
    drawn = _drawn_joints(parents, children, joint_names)
    bones = [
        joint for joint in range(count)
        if parents[joint] >= 0 and drawn[joint] and not _is_placement_root(parents[joint], parents, children)
    ]
    lengths = np.linalg.norm(positions[bones] - positions[parents[bones]], axis=1) if bones else np.zeros(0)
    radii = []
    for joint, length in zip(bones, lengths):
        if joint in spine:
            radii.append(TORSO_RADIUS * figure_height)
        elif parents[joint] in spine:
            radii.append(TORSO_BRANCH_RADIUS * figure_height)
        else:
            radii.append(np.clip(LIMB_RADIUS_PER_LENGTH * length, LIMB_MIN_RADIUS * figure_height,
                                 LIMB_MAX_RADIUS * figure_height))
    sides = _sides(joint_names, count)
    colors = [_side_color(sides[joint]) for joint in bones]
    starts = list(parents[bones])
    ends = list(bones)
    head = _find_head(positions, parents, children, spine, joint_names)
    if head is not None:
        starts.append(head)
        ends.append(head)
        radii.append(HEAD_RADIUS * figure_height)
        colors.append(TORSO_COLOR)
    casters = [joint for joint, length in zip(bones, lengths) if length >= SHADOW_MIN_BONE * figure_height]
    roots = [int(j) for j in np.nonzero(parents < 0)[0]]
    casters = sorted(set(casters) | set(roots[:1]))
    if len(casters) > MAX_SHADOW_BLOBS:
        pick = np.linspace(0, len(casters) - 1, MAX_SHADOW_BLOBS).round().astype(int)
        casters = [casters[i] for i in pick]
    return FigureLayout(
        np.asarray(starts, dtype=np.int64),
        np.asarray(ends, dtype=np.int64),
        np.asarray(radii, dtype=np.float32),
        np.asarray(colors, dtype=np.float32).reshape(-1, 3),
        head,
        np.asarray(casters, dtype=np.int64),
    )


def capsule_vertices(
    mesh: CapsuleMesh, p0: np.ndarray, p1: np.ndarray, radii: np.ndarray, out: np.ndarray | None = None
) -> np.ndarray:
    """Place the unit capsule on every bone at once (what the renderer's vertex shader does per vertex).

    Parameters
    ----------
    mesh : CapsuleMesh
    p0, p1 : np.ndarray [shape=(B, 3)]
        Bone ends.
    radii : np.ndarray [shape=(B,)]
    out : np.ndarray [shape=(B, V, 6), dtype=float32] or None
        Reused between frames to spare allocations.

    Returns
    -------
    np.ndarray [shape=(B, V, 6), dtype=float32]
        Position (3) and unit normal (3) per vertex.
    """
    count, verts = p0.shape[0], mesh.u.shape[0]
    if out is None or out.shape != (count, verts, 6):
        out = np.empty((count, verts, 6), dtype=np.float32)
    axis = (p1 - p0).astype(np.float32)
    length = np.sqrt(np.einsum("bi,bi->b", axis, axis))[:, None]
    # A zero-length bone (a ball) still needs a frame; any unit axis will do.
    z = np.where(length > 1e-9, axis / np.maximum(length, 1e-9), np.float32([0, 1, 0]))
    # x = helper x z, helper the X axis (the Y axis for a bone along X); the cross products are
    # written out: np.cross and np.linalg.norm cost more than the rest of this function (video render).
    along_x = np.abs(z[:, 0]) >= 0.9
    x = np.empty_like(z)
    x[:, 0] = np.where(along_x, z[:, 2], 0.0)
    x[:, 1] = np.where(along_x, 0.0, -z[:, 2])
    x[:, 2] = np.where(along_x, -z[:, 0], z[:, 1])
    x /= np.sqrt(np.einsum("bi,bi->b", x, x))[:, None]
    y = np.empty_like(z)  # z x x
    y[:, 0] = z[:, 1] * x[:, 2] - z[:, 2] * x[:, 1]
    y[:, 1] = z[:, 2] * x[:, 0] - z[:, 0] * x[:, 2]
    y[:, 2] = z[:, 0] * x[:, 1] - z[:, 1] * x[:, 0]
    frames = np.stack([x, y, z], axis=1)  # (B, 3, 3): rows are the frame's axes
    normals = np.matmul(mesh.d[None], frames)
    out[:, :, 3:] = normals
    np.multiply(normals, radii[:, None, None], out=out[:, :, :3])
    out[:, :, :3] += p0[:, None, :]
    out[:, :, :3] += mesh.u[None, :, None] * axis[:, None, :]
    return out


def _drawn_joints(parents: np.ndarray, children: list, joint_names) -> list[bool]:
    """False for rigging helpers (twist, share, rib, face bones) that lead to no drawn joint.

    They would stick out of the limbs as odd lumps; a helper on the way to a real joint (a
    "NeckTwist" between chest and head) is kept.
    """
    count = parents.shape[0]
    if joint_names is None:
        return [True] * count
    helper = [_HELPER_NAMES.search(name.split(":")[-1]) is not None for name in joint_names]
    drawn = [False] * count
    for joint in range(count - 1, -1, -1):
        drawn[joint] = not helper[joint] or any(drawn[child] for child in children[joint])
    return drawn


_HELPER_NAMES = re.compile(
    r"twist|share|rib|breast|eye|jaw|tongue|teeth|facial|nub|_end$|end_?site|tip$", re.IGNORECASE
)


def _subtree_sizes(parents: np.ndarray) -> np.ndarray:
    sizes = np.ones(parents.shape[0], dtype=np.int64)
    for joint in range(parents.shape[0] - 1, -1, -1):  # children come after parents
        if parents[joint] >= 0:
            sizes[parents[joint]] += sizes[joint]
    return sizes


def _is_placement_root(joint: int, parents: np.ndarray, children: list) -> bool:
    # A root with a single child (e.g. a "Root" at the floor above which the hips hang) only
    # places the figure; a capsule from it would stand like a pillar under the pelvis.
    return parents[joint] < 0 and len(children[joint]) == 1


def _spine_chain(parents: np.ndarray, children: list, sizes: np.ndarray) -> set[int]:
    """Joints from the first root up to the chest: each holds most of the joints below it."""
    roots = np.nonzero(parents < 0)[0]
    if roots.size == 0:
        return set()
    joint = int(roots[0])
    while len(children[joint]) == 1 and parents[joint] < 0:
        joint = children[joint][0]
    chain = {joint}
    while children[joint]:
        biggest = max(children[joint], key=lambda child: sizes[child])
        if sizes[biggest] < SPINE_SHARE * (sizes[joint] - 1) or len(children[biggest]) == 0:
            break
        joint = biggest
        chain.add(joint)
    return chain


def _find_head(positions, parents, children, spine, joint_names) -> int | None:
    if joint_names is not None:
        for joint, name in enumerate(joint_names):
            short = name.split(":")[-1].lower()
            if "head" in short and not any(tag in short for tag in ("end", "top", "nub", "site")):
                return joint
    # No name: the highest leaf above the chest that does not pass through an arm, i.e. the
    # chest child whose subtree is smallest (neck chains are shorter than arms with hands).
    if not spine:
        return None
    chest = max(spine, key=lambda joint: _depth(joint, parents))
    if not children[chest]:
        return None
    neck = min(children[chest], key=lambda child: (len(_descendants(child, children)), -positions[child, 1]))
    head = neck
    while children[head]:
        head = max(children[head], key=lambda child: positions[child, 1])
    return head if head != chest else None


def _depth(joint: int, parents: np.ndarray) -> int:
    depth = 0
    while parents[joint] >= 0:
        joint = parents[joint]
        depth += 1
    return depth


def _descendants(joint: int, children: list) -> list[int]:
    found, stack = [], [joint]
    while stack:
        current = stack.pop()
        found.append(current)
        stack.extend(children[current])
    return found


def _sides(joint_names, count: int) -> list[int]:
    """-1 for left, +1 for right, 0 for the middle (or unknown), from common naming schemes."""
    if joint_names is None:
        return [0] * count
    return [_name_side(name) for name in joint_names]


def _name_side(name: str) -> int:
    side, _ = split_side(name)
    return -1 if side == "left" else 1 if side == "right" else 0


def _side_color(side: int) -> tuple[float, float, float]:
    return LEFT_COLOR if side < 0 else RIGHT_COLOR if side > 0 else TORSO_COLOR
