"""The `Motion` record: a skeleton and its animation, with forward kinematics.

Rotations are local to the parent joint, as unit quaternions ``(w, x, y, z)``. The root's world
position is kept apart from the per-joint offsets so that moving the dancer across the floor and
turning it never touches the limbs.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from . import quaternions as quat


def forward_kinematics(rotations: np.ndarray, root: np.ndarray, offsets: np.ndarray,
                       parents: np.ndarray) -> np.ndarray:
    """World joint positions ``(n, J, 3)`` of frames given as local rotations ``(n, J, 4)``, root ``(n, 3)``.

    Quaternion components as separate arrays: numpy's small batched matrix products and
    ``np.cross`` cost several times more for thousands of frames (a whole clip, the junction frames of a build).
    """
    n, joints = rotations.shape[:2]
    rot = np.asarray(rotations, dtype=np.float64)
    world_q: list[tuple[np.ndarray, ...]] = [()] * joints
    world_pos = np.empty((n, joints, 3))
    for j, p in enumerate(parents):
        local = tuple(rot[:, j, k] for k in range(4))
        if p < 0:
            world_q[j], world_pos[:, j] = local, root
            continue
        pw, px, py, pz = world_q[p]
        lw, lx, ly, lz = local
        world_q[j] = (pw * lw - px * lx - py * ly - pz * lz, pw * lx + px * lw + py * lz - pz * ly,
                      pw * ly - px * lz + py * lw + pz * lx, pw * lz + px * ly - py * lx + pz * lw)
        ox, oy, oz = (float(v) for v in offsets[j])
        # v' = v + 2w (u x v) + 2 u x (u x v), u = (px, py, pz): the parent's rotation of the offset
        cx, cy, cz = py * oz - pz * oy, pz * ox - px * oz, px * oy - py * ox
        world_pos[:, j, 0] = world_pos[:, p, 0] + ox + 2 * (pw * cx + py * cz - pz * cy)
        world_pos[:, j, 1] = world_pos[:, p, 1] + oy + 2 * (pw * cy + pz * cx - px * cz)
        world_pos[:, j, 2] = world_pos[:, p, 2] + oz + 2 * (pw * cz + px * cy - py * cx)
    return world_pos


@dataclass
class Motion:
    """A skeleton and its animation.

    Attributes
    ----------
    joint_names : list[str]
        One name per joint, parents before children.
    parents : np.ndarray [shape=(J,), dtype=int]
        Index of each joint's parent, -1 for the root (joint 0).
    offsets : np.ndarray [shape=(J, 3)]
        Rest translation of each joint relative to its parent, in the file's units.
    rotations : np.ndarray [shape=(F, J, 4)]
        Local rotations as unit quaternions (w, x, y, z).
    root_translation : np.ndarray [shape=(F, 3)]
        World position of the root joint (its OFFSET included).
    frame_time : float
        Seconds per frame.
    translations : np.ndarray [shape=(F, J, 3)] or None
        Animated local translations of the joints (replacing ``offsets``) when a file animates
        joints other than the root; ``None`` when only the root moves.
    end_site_parents : np.ndarray [shape=(E,), dtype=int]
        Joint that carries each End Site.
    end_site_offsets : np.ndarray [shape=(E, 3)]
        End Site offsets relative to their joint.
    rotation_orders : list[str]
        Euler channel order per joint (e.g. ``"ZXY"``), kept so a saved file reads like the source.
    name : str
        Where the motion came from (file name), for messages.
    """

    joint_names: list[str]
    parents: np.ndarray
    offsets: np.ndarray
    rotations: np.ndarray
    root_translation: np.ndarray
    frame_time: float
    translations: np.ndarray | None = None
    end_site_parents: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    end_site_offsets: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    rotation_orders: list[str] | None = None
    name: str = ""

    def __post_init__(self) -> None:
        self.parents = np.asarray(self.parents, dtype=np.int64)
        if self.rotation_orders is None:
            self.rotation_orders = ["ZXY"] * len(self.joint_names)

    # ----------------------------------------------------------------- shape
    @property
    def num_frames(self) -> int:
        return int(self.rotations.shape[0])

    @property
    def num_joints(self) -> int:
        return len(self.joint_names)

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time

    @property
    def duration(self) -> float:
        """Seconds covered by the frames (frame count times frame time)."""
        return self.num_frames * self.frame_time

    def joint_index(self, name: str) -> int:
        """Index of the joint called ``name`` (exact match)."""
        try:
            return self.joint_names.index(name)
        except ValueError:
            raise KeyError(f"no joint {name!r} in {self.name or 'motion'}; joints are: "
                           + ", ".join(self.joint_names)) from None

    # ------------------------------------------------------------ kinematics
    def local_translations(self) -> np.ndarray:
        """Local translation of every joint per frame ``(F, J, 3)``; the root's is its world position."""
        if self.translations is not None:
            local = self.translations.copy()
        else:
            local = np.broadcast_to(self.offsets, (self.num_frames,) + self.offsets.shape).copy()
        local[:, 0] = self.root_translation
        return local

    def world_transforms(self) -> tuple[np.ndarray, np.ndarray]:
        """World rotation matrices ``(F, J, 3, 3)`` and positions ``(F, J, 3)`` of every joint."""
        local_rot = quat.to_matrix(self.rotations)
        world_rot = np.empty_like(local_rot)
        world_pos = np.empty((self.num_frames, self.num_joints, 3))
        animated = self.translations is not None
        for j, p in enumerate(self.parents):
            if p < 0:
                world_rot[:, j] = local_rot[:, j]
                world_pos[:, j] = self.root_translation
                continue
            world_rot[:, j] = world_rot[:, p] @ local_rot[:, j]
            # Animated translations are (F, 3), one per frame; a fixed offset (3,) serves every frame.
            offset = self.translations[:, j] if animated else np.broadcast_to(self.offsets[j], (self.num_frames, 3))
            world_pos[:, j] = world_pos[:, p] + np.einsum("fab,fb->fa", world_rot[:, p], offset)
        return world_rot, world_pos

    def world_positions(self, include_end_sites: bool = False) -> np.ndarray:
        """Forward kinematics, vectorized over frames.

        Returns
        -------
        np.ndarray [shape=(F, J, 3)] or [shape=(F, J + E, 3)] with End Sites appended.
        """
        if self.translations is None and (not include_end_sites or len(self.end_site_parents) == 0):
            return forward_kinematics(self.rotations, self.root_translation, self.offsets, self.parents)
        world_rot, world_pos = self.world_transforms()
        if not include_end_sites or len(self.end_site_parents) == 0:
            return world_pos
        ends = world_pos[:, self.end_site_parents] + np.einsum(
            "feab,eb->fea", world_rot[:, self.end_site_parents], self.end_site_offsets)
        return np.concatenate([world_pos, ends], axis=1)

    def world_rotations(self) -> np.ndarray:
        """World (local-to-world) rotation of every joint as quaternions ``(F, J, 4)``."""
        out = np.empty_like(self.rotations)
        for j, p in enumerate(self.parents):
            out[:, j] = self.rotations[:, j] if p < 0 else quat.qmul(out[:, p], self.rotations[:, j])
        return out

    def angular_speed(self) -> np.ndarray:
        """Rotational speed of every joint relative to its parent, rad/s ``(F, J)``.

        Taken from the angle of ``q[f]^-1 q[f+1]`` (so +-180 degree Euler wraps and gimbal flips do
        not show up as spikes); the first frame repeats the second.
        """
        if self.num_frames < 2:
            return np.zeros((self.num_frames, self.num_joints))
        delta = quat.qmul(quat.qconj(self.rotations[:-1]), self.rotations[1:])
        speed = quat.qangle(delta) / self.frame_time
        return np.concatenate([speed[:1], speed], axis=0)

    # ---------------------------------------------------------------- editing
    def slice(self, start: int, stop: int) -> "Motion":
        """Frames ``start`` to ``stop`` (exclusive) as a new Motion sharing the skeleton."""
        sl = slice(start, stop)
        return replace(
            self,
            rotations=self.rotations[sl].copy(),
            root_translation=self.root_translation[sl].copy(),
            translations=None if self.translations is None else self.translations[sl].copy(),
        )

    def resampled(self, fps: float) -> "Motion":
        """The same motion at another frame rate: slerp for rotations, linear for translations."""
        if abs(fps - self.fps) < 1e-9 or self.num_frames < 2:
            return self
        new_count = max(2, int(round((self.num_frames - 1) * fps / self.fps)) + 1)
        src = np.arange(new_count) * (self.fps / fps)
        src = np.minimum(src, self.num_frames - 1)
        lo = np.minimum(np.floor(src).astype(np.int64), self.num_frames - 2)
        t = src - lo
        rot = quat.slerp(self.rotations[lo], self.rotations[lo + 1], t[:, None])
        root = self.root_translation[lo] * (1 - t[:, None]) + self.root_translation[lo + 1] * t[:, None]
        trans = None
        if self.translations is not None:
            trans = self.translations[lo] * (1 - t[:, None, None]) + self.translations[lo + 1] * t[:, None, None]
        return replace(self, rotations=rot, root_translation=root, translations=trans,
                       frame_time=1.0 / fps)

    def rest_positions(self) -> np.ndarray:
        """World positions ``(J + E, 3)`` of the rest pose (identity rotations, root at origin)."""
        rest = replace(
            self,
            rotations=quat.identity((1, self.num_joints)),
            root_translation=np.zeros((1, 3)),
            translations=None,
        )
        return rest.world_positions(include_end_sites=True)[0]
