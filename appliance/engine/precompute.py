"""What the engine derives from a database's pool once, computed when the database is written.

Reading the pool's motion beats, speed limits, the joint weights of eq. 1 and every frame's facing
back out of a large pool takes seconds (forward kinematics of every frame, a least-squares fit):
about 3 s for a 90 s song on a workstation, several times that on a small box. None of it depends
on the engine's settings, so :func:`~appliance.database.write_database` stores it in the file
(:data:`~appliance.database.ENGINE_SCHEMA`) and the engine reads it back at start. What does depend on a setting (the
violent frames and speed caps for ``max_warp``) is computed from these arrays in milliseconds;
the rhythm misfit of every candidate (the time warp's walk over the beats, 0.1 s for a 90 s song)
is stored for the default settings and computed again by an engine set otherwise.

The arrays are listed in :mod:`appliance.database`.

Nearly all of that time is kinematics of single frames and of steps between neighbouring frames
(every joint's position and rotational speed, the legs' joints, the body's heading), and a pool is
the library's own motion cut into ranges: :class:`PoolKinematics` computes those per-frame figures
for any run of consecutive frames, so the builder computes them once per library clip, caches them
(:mod:`offline_tools.frame_cache`), and hands the pool's, gathered from its clips' plus the few
steps across the seams between ranges, to :func:`engine_arrays` (:class:`FrameKinematics`). Every
figure is a function of its frame (or pair of frames) alone, computed by the same expressions as
the pool analysis's own, so the gathered pool gives the same arrays to the bit
(``tests/test_build_speed.py``).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from ..database import ENGINE_SCHEMA
from .settings import EngineSettings

RHYTHM_DEFAULTS = EngineSettings()   # the rhythm misfit is stored for the default settings


def engine_arrays(db, frames: "FrameKinematics | None" = None) -> dict[str, np.ndarray]:
    """Compute every array of :data:`ENGINE_SCHEMA` from ``db``'s own arrays.

    Parameters
    ----------
    db : SongDatabase
        Loaded or in memory (the writer passes the arrays it is about to write); only the arrays
        of ``database.SCHEMA`` and the header's skeleton and fps are read.
    frames : FrameKinematics, optional
        The pool's per-frame kinematics (:meth:`PoolKinematics.gather`), when the caller has
        them; else they are computed from the pool here. The arrays are the same either way.

    Raises
    ------
    ValueError
        ``frames`` does not fit the pool.
    """
    from .engine import analyse_pool, candidate_peaks, unscaled_effort, warp_keyframes
    from .facing import FacingSteer
    from .foot_contact import FootLock
    from .selection import Selector

    if frames is not None:
        frames.check(len(db.pool_rotations), len(db.parents))
    beats, fastest, limit, select = analyse_pool(db, steps=None if frames is None else frames.joint_steps)
    selector = Selector(db, RHYTHM_DEFAULTS)
    selector.set_motion_beats(warp_keyframes(db, beats, RHYTHM_DEFAULTS))
    fixed, weights = unscaled_effort(db, speeds=None if frames is None else frames.joint_speeds)
    lock = FootLock.for_database(db, stored=False, frames=None if frames is None else (
        frames.contact_heights, frames.chain_steps))
    if frames is not None:
        facing = frames.facing if frames.has_facing else np.zeros(0, dtype=np.float32)
    else:
        steer = FacingSteer(db, lock.height, stored=False)
        facing = steer.pool_facing if steer.enabled else np.zeros(0, dtype=np.float32)
    return {
        "pool_motion_beats": np.asarray(beats, dtype=np.float64),
        "pool_fastest_step": np.asarray(fastest, dtype=np.float64),
        "pool_step_limits": np.array([limit, select], dtype=np.float64),
        "pool_fixed_effort": np.asarray(fixed, dtype=np.float64),
        "joint_weights": np.asarray(weights, dtype=np.float64),
        "pool_facing": np.asarray(facing, dtype=np.float32),
        "foot_lock_levels": np.array([lock.floor, lock.step_speed], dtype=np.float64),
        "cand_peak_step": np.asarray(candidate_peaks(db, fastest), dtype=np.float64),
        "cand_rhythm_misfit": np.asarray(selector.rhythm_misfit, dtype=np.float64),
    }


def engine_header() -> dict:
    """The header entry ``engine_arrays``: the settings ``cand_rhythm_misfit`` was computed for
    (an engine with other values of them computes it itself)."""
    from .engine import RHYTHM_SETTINGS

    return {"rhythm_settings": {name: getattr(RHYTHM_DEFAULTS, name) for name in RHYTHM_SETTINGS}}


def stored_arrays(db) -> dict[str, np.ndarray]:
    """The arrays of :data:`ENGINE_SCHEMA` as ``db`` stores them, or computed when it does not
    (a database assembled in memory rather than loaded)."""
    arrays = getattr(db, "arrays", {})
    if all(name in arrays for name in ENGINE_SCHEMA):
        return {name: arrays[name] for name in ENGINE_SCHEMA}
    return engine_arrays(db)


# ------------------------------------------------------------------ per-frame kinematics
@dataclass
class FrameKinematics:
    """Per-frame kinematics of a run of F consecutive frames (a library clip or a whole pool).

    Attributes
    ----------
    joint_steps : np.ndarray [shape=(F - 1, J)]
        Every joint's displacement from each frame to the next (skeleton units).
    joint_speeds : np.ndarray [shape=(F - 1, J)]
        Every joint's rotational speed from each frame to the next (:func:`.engine.joint_speeds`).
    chain_steps : np.ndarray [shape=(F - 1, K)]
        The same displacement of the foot lock's leg-chain joints.
    contact_heights : np.ndarray [shape=(F, L)]
        Heights of the foot lock's contact joints.
    facing : np.ndarray [shape=(F,), dtype=float32]
        The body's heading (:func:`.facing.facing_yaw`); zeros when ``has_facing`` is false.
    has_facing : bool
        Whether the skeleton has the side joints a heading is read from.
    """

    joint_steps: np.ndarray
    joint_speeds: np.ndarray
    chain_steps: np.ndarray
    contact_heights: np.ndarray
    facing: np.ndarray
    has_facing: bool

    @property
    def num_frames(self) -> int:
        return len(self.facing)

    def arrays(self) -> dict[str, np.ndarray]:
        """The arrays by name (for a cache entry)."""
        return {name: getattr(self, name) for name in _FRAME_ARRAYS}

    def check(self, frames: int, joints: int, chain: int | None = None, contacts: int | None = None) -> None:
        """Raise ValueError unless every array fits ``frames`` frames of ``joints`` joints (and
        ``chain`` leg-chain joints, ``contacts`` contact joints, when given)."""
        steps = max(frames - 1, 0)
        shapes = {"joint_steps": (steps, joints), "joint_speeds": (steps, joints),
                  "chain_steps": (steps,) if chain is None else (steps, chain),
                  "contact_heights": (frames,) if contacts is None else (frames, contacts), "facing": (frames,)}
        for name, shape in shapes.items():
            have = getattr(self, name).shape
            if have[:len(shape)] != shape or len(have) != {"facing": 1}.get(name, 2):
                raise ValueError(f"per-frame kinematics {name} has shape {have}, expected {shape} "
                                 f"for {frames} frames of {joints} joints")


_FRAME_ARRAYS = ("joint_steps", "joint_speeds", "chain_steps", "contact_heights", "facing")


class PoolKinematics:
    """The per-frame kinematics :func:`engine_arrays` reads, for frames on ``db``'s skeleton.

    The same expressions as the pool analysis's own (the forward kinematics of
    :func:`.engine.analyse_pool`, the speeds of :func:`.engine.unscaled_effort`, the leg chains of
    :meth:`.foot_contact.FootLock.for_database`, the heading chain of :class:`.facing.FacingSteer`),
    frame by frame: a run of a clip's frames gives the very values the pool holding them gives.

    Parameters
    ----------
    db : SongDatabase
        Only its skeleton arrays (``parents``, ``offsets``, End Sites), header skeleton and fps
        are read: the builder passes one before the pool exists.
    chunk : int
        Frames per forward kinematics batch (memory).
    """

    def __init__(self, db, chunk: int = 4096):
        from .engine import ForwardKinematics
        from .facing import side_joints
        from .foot_contact import FootLock, JointChain

        self.fps = float(db.fps)
        self.chunk = int(chunk)
        self._fk = ForwardKinematics(db.parents, db.offsets)
        skeleton = db.skeleton()
        self._lock = FootLock(skeleton, 1.0, 0.0)   # its leg chains only: no height or floor is used
        self._contacts = [self._lock._chain.slot[leg.contact] for leg in self._lock.legs]
        self.chain_joints, self.contact_joints = len(self._lock._chain.joints), len(self._contacts)
        sides = side_joints(skeleton)
        self.has_facing = sides is not None
        if sides is not None:
            self._sides = JointChain(db.parents, db.offsets, sides[0] + sides[1])
            self._left = [self._sides.slot[j] for j in sides[0]]
            self._right = [self._sides.slot[j] for j in sides[1]]

    def run(self, rotations: np.ndarray, roots: np.ndarray) -> FrameKinematics:
        """The kinematics of consecutive frames ``rotations (F, J, 4)`` (float32, as the pool
        stores them) with roots ``(F, 3)`` (float32)."""
        frames, joints = rotations.shape[:2]
        steps, speeds = np.empty((max(frames - 1, 0), joints)), np.empty((max(frames - 1, 0), joints))
        chain_steps = np.empty((max(frames - 1, 0), self.chain_joints))
        heights = np.empty((frames, self.contact_joints))
        facing = np.zeros(frames, dtype=np.float32)
        for lo in range(0, frames, self.chunk):
            hi = min(lo + self.chunk + 1, frames)   # one frame more: the step into the next chunk
            rot, root = rotations[lo:hi], np.asarray(roots[lo:hi], dtype=np.float64)
            steps[lo:hi - 1] = self._steps(rot, root)
            speeds[lo:hi - 1] = self._speeds(rot[:-1], rot[1:])
            chain = self._lock.chain_positions(np.asarray(rot, dtype=np.float64), root)
            chain_steps[lo:hi - 1] = np.linalg.norm(np.diff(chain, axis=0), axis=2)
            heights[lo:hi] = chain[:, self._contacts, 1]
            facing[lo:hi] = self._facing(rot, root)
        return FrameKinematics(steps, speeds, chain_steps, heights, facing, self.has_facing)

    def steps_between(self, before: tuple[np.ndarray, np.ndarray], after: tuple[np.ndarray, np.ndarray]
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``joint_steps``, ``joint_speeds`` and ``chain_steps`` ``(N, .)`` from frames ``before``
        to frames ``after``, each ``(rotations (N, J, 4), roots (N, 3))`` float32."""
        (rot_a, root_a), (rot_b, root_b) = before, after
        root_a, root_b = np.asarray(root_a, dtype=np.float64), np.asarray(root_b, dtype=np.float64)
        a = self._fk.positions_batch(np.asarray(rot_a, dtype=np.float64), root_a)
        b = self._fk.positions_batch(np.asarray(rot_b, dtype=np.float64), root_b)
        chain_a = self._lock.chain_positions(np.asarray(rot_a, dtype=np.float64), root_a)
        chain_b = self._lock.chain_positions(np.asarray(rot_b, dtype=np.float64), root_b)
        return (np.linalg.norm(b - a, axis=2), self._speeds(rot_a, rot_b),
                np.linalg.norm(chain_b - chain_a, axis=2))

    def gather(self, pieces: Iterable[tuple[FrameKinematics, int, int]], rotations: np.ndarray,
               roots: np.ndarray) -> FrameKinematics:
        """The pool's kinematics from its ranges' clips: ``pieces`` are, in pool order, each range's
        clip kinematics and its frames ``[lo, hi)`` in that clip; ``rotations (P, J, 4)`` and
        ``roots (P, 3)`` the pool (float32), whose frames across each seam give the steps there."""
        frames, joints = rotations.shape[:2]
        out = FrameKinematics(np.empty((max(frames - 1, 0), joints)), np.empty((max(frames - 1, 0), joints)),
                              np.empty((max(frames - 1, 0), self.chain_joints)),
                              np.empty((frames, self.contact_joints)), np.zeros(frames, dtype=np.float32),
                              self.has_facing)
        start, seams = 0, []
        for piece, lo, hi in pieces:
            end = start + hi - lo
            for name in ("joint_steps", "joint_speeds", "chain_steps"):
                getattr(out, name)[start:end - 1] = getattr(piece, name)[lo:hi - 1]
            out.contact_heights[start:end] = piece.contact_heights[lo:hi]
            out.facing[start:end] = piece.facing[lo:hi]
            if start:
                seams.append(start)
            start = end
        if start != frames:
            raise ValueError(f"the pieces hold {start} frames, the pool {frames}")
        if seams:
            at = np.array(seams)
            steps, speeds, chain = self.steps_between((rotations[at - 1], roots[at - 1]), (rotations[at], roots[at]))
            out.joint_steps[at - 1], out.joint_speeds[at - 1], out.chain_steps[at - 1] = steps, speeds, chain
        return out

    def _steps(self, rotations: np.ndarray, roots: np.ndarray) -> np.ndarray:
        positions = self._fk.positions_batch(np.asarray(rotations, dtype=np.float64), roots)
        return np.linalg.norm(np.diff(positions, axis=0), axis=2)

    def _speeds(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        from .engine import joint_speeds

        return joint_speeds(a, b, self.fps)

    def _facing(self, rotations: np.ndarray, roots: np.ndarray) -> np.ndarray:
        if not self.has_facing:
            return np.zeros(len(rotations), dtype=np.float32)
        from .facing import facing_yaw

        return facing_yaw(self._sides.positions(rotations, roots), self._left, self._right).astype(np.float32)
