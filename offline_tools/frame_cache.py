"""The engine's per-frame kinematics of each library clip, cached beside the clip's motion analysis.

Writing a database runs the engine's analysis of its frame pool (:mod:`appliance.engine.precompute`),
and most of that is kinematics of single frames and of steps between neighbouring frames: on the
69-minute library it was most of a warm build. The pool is the library's own motion cut into
ranges, so those figures are computed once per clip over all its frames
(:class:`~appliance.engine.precompute.PoolKinematics`), cached, and gathered into the pool's for
each song; only the steps across the seams between ranges are computed per build.

A clip's figures depend on its frames as the pool stores them (float32 rotations, the root scaled
to the database's figure), on the database skeleton and frame rate, and on the code computing
them. The entry is keyed by a hash of all of that: of those frames' bytes, of the skeleton's
arrays, of the source of the engine modules the kinematics runs through and of numpy's version.
So a changed clip, another target skeleton, another scale or an updated engine never reads a
stale entry. Entries live in the motion analysis's cache folder
(:func:`offline_tools.motion_analysis.cache_dir`) as ``frames-<key>.entry``
(:func:`~offline_tools.motion_analysis.write_packed`); a damaged one is computed again.
"""

from __future__ import annotations

import functools
import hashlib
import json
from pathlib import Path

import numpy as np

from appliance.engine.precompute import FrameKinematics, PoolKinematics

from .motion_analysis import ENTRY_SUFFIX, AnalysedClip, cache_dir, read_packed, write_packed

FRAME_CACHE_VERSION = 1  # bump when the entry layout changes
# The modules whose code computes the figures: any change to them gives new keys.
_SOURCES = ("appliance/engine/precompute.py", "appliance/engine/engine.py", "appliance/engine/foot_contact.py",
            "appliance/engine/facing.py", "appliance/motion/quaternions.py", "appliance/engine/_quat.py")


def pool_frames(kinematics: PoolKinematics, clips: list[AnalysedClip], root_scale: np.ndarray,
                ranges: tuple[np.ndarray, np.ndarray, np.ndarray], rotations: np.ndarray, roots: np.ndarray,
                skeleton_key: bytes, *, use_cache: bool = True) -> FrameKinematics:
    """The pool's per-frame kinematics, from its clips' (cached) and the steps across its seams.

    Parameters
    ----------
    kinematics : PoolKinematics
        On the database skeleton.
    clips : list of AnalysedClip
        The library, as the builder numbers it.
    root_scale : np.ndarray [shape=(N,)]
        Each clip's root scale (the builder's).
    ranges : tuple of np.ndarray [shape=(G,)]
        Clip, first frame and end frame of each of the pool's ranges, in pool order.
    rotations, roots : np.ndarray [shape=(P, J, 4), (P, 3), dtype=float32]
        The pool as the database stores it.
    skeleton_key : bytes
        Identifies the database skeleton and frame rate (part of every entry's key).
    use_cache : bool
        Read and write entries (else every clip is computed).
    """
    folder = cache_dir() if use_cache else None
    rows = list(zip(*(np.asarray(r).tolist() for r in ranges)))

    def same(c: int) -> tuple:   # clips sharing their motion arrays (a library repeated) are read once
        return id(clips[c].motion.rotations), id(clips[c].motion.root_translation), float(root_scale[c])

    last_use = {same(c): k for k, (c, _, _) in enumerate(rows)}

    def pieces():
        # The pool holds each clip's ranges together: one clip's kinematics in memory at a time
        # (and those of motions still to come again).
        held: dict[tuple, FrameKinematics] = {}
        for k, (c, lo, hi) in enumerate(rows):
            key = same(c)
            if key not in held:
                held[key] = _clip_frames(kinematics, clips[c], float(root_scale[c]), skeleton_key, folder)
            yield held[key], lo, hi
            if last_use[key] == k:
                del held[key]

    return kinematics.gather(pieces(), rotations, roots)


def skeleton_key(arrays: dict[str, np.ndarray], header: dict) -> bytes:
    """Bytes identifying the database skeleton (its arrays as stored, joint names) and frame rate."""
    digest = hashlib.blake2b(digest_size=16)
    for name in ("parents", "offsets", "end_site_parents", "end_site_offsets"):
        digest.update(np.ascontiguousarray(arrays[name]).tobytes())
    digest.update(json.dumps([header["skeleton"]["joint_names"], float(header["fps"])]).encode())
    return digest.digest()


def _clip_frames(kinematics: PoolKinematics, clip: AnalysedClip, scale: float, skeleton: bytes,
                 folder: Path | None) -> FrameKinematics:
    """One clip's kinematics over all its frames, as the pool stores them, through the cache."""
    rotations = clip.motion.rotations.astype(np.float32)
    roots = (clip.motion.root_translation * scale).astype(np.float32)
    entry = None
    if folder is not None:
        digest = hashlib.blake2b(digest_size=20)
        for part in (_code_key(), skeleton, rotations.tobytes(), roots.tobytes()):
            digest.update(part)
        entry = folder / f"frames-{digest.hexdigest()}{ENTRY_SUFFIX}"
        cached = _read(entry, kinematics, len(rotations), rotations.shape[1])
        if cached is not None:
            return cached
    frames = kinematics.run(rotations, roots)
    if entry is not None:
        _write(entry, frames)
    return frames


@functools.lru_cache(maxsize=1)
def _code_key() -> bytes:
    root = Path(__file__).resolve().parent.parent
    digest = hashlib.blake2b(f"{FRAME_CACHE_VERSION}|numpy {np.__version__}".encode(), digest_size=16)
    for name in _SOURCES:
        digest.update((root / name).read_bytes())
    return digest.digest()


def _read(entry: Path, kinematics: PoolKinematics, frames: int, joints: int) -> FrameKinematics | None:
    """The cached kinematics, or None when absent or not of this clip's shape (then recomputed)."""
    if not entry.exists():
        return None
    try:
        meta, data = read_packed(entry)
        out = FrameKinematics(has_facing=bool(meta["has_facing"]), **data)
        out.check(frames, joints, kinematics.chain_joints, kinematics.contact_joints)
        wide = (out.joint_steps, out.joint_speeds, out.chain_steps, out.contact_heights)
        if out.has_facing != kinematics.has_facing or out.facing.dtype != np.float32 or any(
                a.dtype != np.float64 for a in wide):
            return None
    except Exception:  # noqa: BLE001 - any damage (a cut file, a wrong array) only costs a recomputation
        return None
    return out


def _write(entry: Path, frames: FrameKinematics) -> None:
    write_packed(entry, {"has_facing": frames.has_facing}, frames.arrays())
