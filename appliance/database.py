"""The song database (``.dbx``): everything the box needs to dance to one song, in one file.

Layout (all integers little-endian)::

    b"DANCEBOX"                 8 bytes magic
    version                     uint32
    header length               uint64
    header                      UTF-8 JSON, padded with spaces to a 64-byte boundary
    arrays                      raw little-endian arrays, each starting on a 64-byte boundary
    b"SHA-256:"                 8 bytes
    digest                      32 bytes: SHA-256 of every byte before the trailer

No pickle: the header is JSON and arrays are raw numbers, so loading runs no code. Arrays are
memory-mapped read-only, so a box opens a large database without copying it into memory; the
checksum is still verified on load (a truncated copy or a flipped byte is refused).

Arrays (J joints, E End Sites, P pool frames, K keyframes, B beats, S music segments, C candidates,
T transitions):

=====================  ==========  ==========================================================
name                   shape       meaning
=====================  ==========  ==========================================================
parents                (J,) i4     parent of each joint, -1 for the root
offsets                (J,3) f4    rest offsets (Y up, the library's units)
end_site_parents       (E,) i4     joint carrying each End Site
end_site_offsets       (E,3) f4    End Site offsets
pool_rotations         (P,J,4) f4  local joint rotations (w,x,y,z) of every frame any candidate uses
pool_root              (P,3) f4    root world position of those frames
pool_weight_effort     (P,) f4     Weight Effort W(f) of those frames (eq. 1)
pool_keyframes         (K,) i4     pool frames that are motion keyframes (local minima of W)
beats                  (B,) f8     beat times, seconds into the song
beat_in_bar            (B,) i1     1 on downbeats, 2.. on the other beats of a bar
segments               (S,2) f8    music segment start and end, seconds
segment_energy         (S,) f4     excitement of each segment in [0, 1]
segment_cand_offsets   (S+1,) i8   candidates of segment s are [offsets[s], offsets[s+1])
cand_clip              (C,) i4     index into header["clips"]
cand_start             (C,) i4     first pool frame of the candidate
cand_frames            (C,) i4     pool frames the candidate spans
cand_scale             (C,) f4     time scale s: source second t plays at music time t * s
cand_score             (C,) f4     normalized rhythm correlation with the segment
cand_intensity         (C,) f4     motion intensity: mean W over the candidate
trans_offsets          (C+1,) i8   transitions of candidate c are [offsets[c], offsets[c+1])
trans_target           (T,) i4     candidate (of the next segment) that may follow
trans_cost             (T,) f4     junction difference (posture + velocity), lower is smoother
trans_fallback         (T,) u1     1 where no candidate was under the threshold: nearest kept
=====================  ==========  ==========================================================

Since format version 2 the file also holds what the engine derives from the pool once (computed by
:func:`write_database` from the arrays above, see :mod:`appliance.engine.precompute`), so the box
starts without seconds of forward kinematics over the pool (M motion beats):

=====================  ==========  ==========================================================
name                   shape       meaning
=====================  ==========  ==========================================================
pool_motion_beats      (M,) f8     pool positions (fractional frames) where the body stops
pool_fastest_step      (P,) f8     fastest joint step into each pool frame (library units)
pool_step_limits       (2,) f8     p99.9 joint step: motion only; with the seams between clips
                                   (the engine reads the first)
pool_fixed_effort      (P,) f8     the part of each frame's W displacement mapping leaves alone
joint_weights          (J,) f8     eq. 1's joint weights, read back from W by least squares
pool_facing            (P,) f4     heading of each pool frame (radians, 0 = +Z); empty when
                                   the skeleton has no thighs and upper arms to tell it by
foot_lock_levels       (2,) f8     the foot lock's floor height and library step speed
cand_peak_step         (C,) f8     fastest joint step inside each candidate (its d cap's basis)
cand_rhythm_misfit     (C,) f8     share of its segment's beats the warp leaves without a motion
                                   beat, for the settings in header ``engine_arrays``
=====================  ==========  ==========================================================

A file of an older version is refused with the advice to rebuild it (``dancebox-build db``).

Header keys: ``format``, ``version``, ``song`` (``name``, ``path`` where the build read it, ``sha256``,
``duration``, ``tempo``, ``meter``, ``beats_source``: "tracked" or the beat file / ``--bpm`` the user
gave), ``skeleton`` (``family``, ``joint_names``, ``rotation_orders``, ``figure_height``),
``fps`` (frame rate of the pool), ``clips`` (list of ``name``, ``sha256``, ``fps``, ``frames``, and
``family``, the skeleton family the clip was captured on, with ``retargeted``), ``builder``
(settings used), ``engine_arrays`` (``rhythm_settings``: the engine settings ``cand_rhythm_misfit``
was computed for), ``arrays`` (the table: dtype, shape, offset).
"""

from __future__ import annotations

import hashlib
import json
import math
import mmap
import os
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .errors import DatabaseError
from .motion.motion import Motion

MAGIC = b"DANCEBOX"
TRAILER_TAG = b"SHA-256:"
FORMAT_NAME = "dancebox-song-db"
FORMAT_VERSION = 2   # 2: the engine's pool analysis is stored (ENGINE_SCHEMA)
ALIGN = 64
_PREAMBLE = struct.Struct("<8sIQ")
_TRAILER_SIZE = len(TRAILER_TAG) + 32

# name -> (dtype, number of dimensions); the writer and the reader both check against it.
SCHEMA: dict[str, tuple[str, int]] = {
    "parents": ("<i4", 1), "offsets": ("<f4", 2),
    "end_site_parents": ("<i4", 1), "end_site_offsets": ("<f4", 2),
    "pool_rotations": ("<f4", 3), "pool_root": ("<f4", 2), "pool_weight_effort": ("<f4", 1),
    "pool_keyframes": ("<i4", 1),
    "beats": ("<f8", 1), "beat_in_bar": ("<i1", 1), "segments": ("<f8", 2), "segment_energy": ("<f4", 1),
    "segment_cand_offsets": ("<i8", 1), "cand_clip": ("<i4", 1), "cand_start": ("<i4", 1),
    "cand_frames": ("<i4", 1), "cand_scale": ("<f4", 1), "cand_score": ("<f4", 1),
    "cand_intensity": ("<f4", 1),
    "trans_offsets": ("<i8", 1), "trans_target": ("<i4", 1), "trans_cost": ("<f4", 1),
    "trans_fallback": ("<u1", 1),
}
# Written by write_database itself from the arrays above (appliance.engine.precompute).
ENGINE_SCHEMA: dict[str, tuple[str, int]] = {
    "pool_motion_beats": ("<f8", 1), "pool_fastest_step": ("<f8", 1), "pool_step_limits": ("<f8", 1),
    "pool_fixed_effort": ("<f8", 1), "joint_weights": ("<f8", 1), "pool_facing": ("<f4", 1),
    "foot_lock_levels": ("<f8", 1), "cand_peak_step": ("<f8", 1), "cand_rhythm_misfit": ("<f8", 1),
}
FILE_SCHEMA = {**SCHEMA, **ENGINE_SCHEMA}
REQUIRED_HEADER = ("song", "skeleton", "fps", "clips")


def _pad(n: int) -> int:
    return (-n) % ALIGN


# ---------------------------------------------------------------------------------- writing
def write_database(path: str | os.PathLike, header: dict[str, Any], arrays: dict[str, np.ndarray], *,
                   pool_frames: Any = None) -> str:
    """Write a song database atomically (temporary file, then rename).

    Parameters
    ----------
    path : str or PathLike
        Destination ``.dbx``.
    header : dict
        JSON-serializable metadata with at least the keys in :data:`REQUIRED_HEADER`.
    arrays : dict of np.ndarray
        Every array named in :data:`SCHEMA`, cast to its dtype. Those of :data:`ENGINE_SCHEMA` are
        computed from them here (any given are computed afresh, so they always match the pool).
    pool_frames : appliance.engine.precompute.FrameKinematics, optional
        The pool's per-frame kinematics, when the caller has them (the builder, from its cache):
        the engine arrays are computed from them instead of the pool's kinematics, the same bits.

    Returns
    -------
    str
        The file's SHA-256 (hex), as stored in its trailer.
    """
    missing = [k for k in REQUIRED_HEADER if k not in header]
    if missing:
        raise DatabaseError(f"cannot write {path}: header lacks {', '.join(missing)}")
    absent = [k for k in SCHEMA if k not in arrays]
    unknown = [k for k in arrays if k not in FILE_SCHEMA]
    if absent or unknown:
        raise DatabaseError(f"cannot write {path}: arrays missing {absent}, unknown {unknown}")
    prepared = {}
    for name, (dtype, ndim) in SCHEMA.items():
        array = np.ascontiguousarray(np.asarray(arrays[name]).astype(dtype, copy=False))
        if array.ndim != ndim:
            raise DatabaseError(f"cannot write {path}: array {name} has {array.ndim} dimensions, expected {ndim}")
        prepared[name] = array
    _check_consistency(prepared, header, str(path))
    prepared.update(_engine_arrays(prepared, header, str(path), pool_frames))

    table, offset = {}, 0
    for name, array in prepared.items():
        table[name] = {"dtype": array.dtype.str, "shape": list(array.shape), "offset": offset}
        offset += array.nbytes + _pad(array.nbytes)
    from .engine.precompute import engine_header

    full_header = dict(header, format=FORMAT_NAME, version=FORMAT_VERSION, engine_arrays=engine_header(),
                       arrays=table)
    header_bytes = json.dumps(full_header, separators=(",", ":"), allow_nan=False).encode()
    header_bytes += b" " * _pad(_PREAMBLE.size + len(header_bytes))

    digest = hashlib.sha256()
    tmp = f"{path}.tmp{os.getpid()}"
    try:
        with open(tmp, "wb") as handle:
            def emit(chunk: bytes | memoryview) -> None:
                digest.update(chunk)
                handle.write(chunk)

            emit(_PREAMBLE.pack(MAGIC, FORMAT_VERSION, len(header_bytes)))
            emit(header_bytes)
            for array in prepared.values():
                if array.nbytes:  # a zero-size view cannot be cast to bytes
                    emit(memoryview(array).cast("B"))
                emit(b"\0" * _pad(array.nbytes))
            handle.write(TRAILER_TAG + digest.digest())
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return digest.hexdigest()


def _engine_arrays(prepared: dict[str, np.ndarray], header: dict, path: str,
                   frames: Any = None) -> dict[str, np.ndarray]:
    """The arrays of :data:`ENGINE_SCHEMA` for the database about to be written, cast to their dtypes."""
    from .engine.precompute import engine_arrays  # the engine imports this module: import when writing

    try:
        derived = engine_arrays(SongDatabase(path=path, header=header, arrays=prepared, sha256=""), frames)
    except Exception as exc:  # contents the writer's checks let through but no engine can read
        raise DatabaseError(f"cannot write {path}: the engine's analysis of the pool failed "
                            f"({type(exc).__name__}: {exc})") from exc
    return {name: np.ascontiguousarray(np.asarray(derived[name]).astype(dtype, copy=False))
            for name, (dtype, _) in ENGINE_SCHEMA.items()}


def _check_consistency(a: dict[str, np.ndarray], header: dict, path: str) -> None:
    """Cross-array invariants the engine relies on; a builder bug stops here, not on the box."""
    joints = len(a["parents"])
    problems = []
    if len(header["skeleton"].get("joint_names", [])) != joints:
        problems.append("skeleton joint_names and parents differ in length")
    if a["pool_rotations"].shape[1:] != (joints, 4):
        problems.append(f"pool_rotations shape {a['pool_rotations'].shape} does not fit {joints} joints")
    pool = len(a["pool_rotations"])
    if len(a["pool_root"]) != pool or len(a["pool_weight_effort"]) != pool:
        problems.append("pool arrays differ in length")
    segments = len(a["segments"])
    candidates = len(a["cand_clip"])
    if len(a["segment_cand_offsets"]) != segments + 1 or (segments and a["segment_cand_offsets"][-1] != candidates):
        problems.append("segment_cand_offsets does not index the candidates")
    if len(a["trans_offsets"]) != candidates + 1 or (candidates and a["trans_offsets"][-1] != len(a["trans_target"])):
        problems.append("trans_offsets does not index the transitions")
    if candidates and (a["cand_start"].min() < 0 or (a["cand_start"] + a["cand_frames"]).max() > pool):
        problems.append("a candidate reaches outside the frame pool")
    if len(a["trans_target"]) and (a["trans_target"].min() < 0 or a["trans_target"].max() >= candidates):
        problems.append("a transition points to no candidate")
    if problems:
        raise DatabaseError(f"cannot write {path}: " + "; ".join(problems))


# ---------------------------------------------------------------------------------- reading
@dataclass
class SongDatabase:
    """A loaded song database: the header and read-only (memory-mapped) arrays by name.

    Arrays are attributes named as in :data:`SCHEMA` (``db.beats``, ``db.cand_start``, ...).
    """

    path: str
    header: dict[str, Any]
    arrays: dict[str, np.ndarray]
    sha256: str

    def __getattr__(self, name: str) -> np.ndarray:
        arrays = self.__dict__.get("arrays", {})
        if name in arrays:
            return arrays[name]
        raise AttributeError(name)

    @classmethod
    def load(cls, path: str | os.PathLike, *, verify: bool = True) -> "SongDatabase":
        """Open ``path``; with ``verify`` the checksum is checked first (a full read of the file).

        Raises
        ------
        DatabaseError
            Missing, truncated, altered, of another format or version, or internally inconsistent.
        """
        return load_database(path, verify=verify)

    # ------------------------------------------------------------------ views
    @property
    def fps(self) -> float:
        return float(self.header["fps"])

    @property
    def num_segments(self) -> int:
        return len(self.arrays["segments"])

    @property
    def num_candidates(self) -> int:
        return len(self.arrays["cand_clip"])

    @property
    def joint_names(self) -> list[str]:
        return list(self.header["skeleton"]["joint_names"])

    def segment_candidates(self, segment: int) -> np.ndarray:
        """Indices ``(n,)`` of the candidates of music segment ``segment``."""
        offsets = self.arrays["segment_cand_offsets"]
        return np.arange(offsets[segment], offsets[segment + 1])

    def transitions(self, candidate: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Targets ``(n,)``, costs ``(n,)`` and fallback flags ``(n,)`` of the ways on from ``candidate``."""
        lo, hi = self.arrays["trans_offsets"][candidate:candidate + 2]
        return (self.arrays["trans_target"][lo:hi], self.arrays["trans_cost"][lo:hi],
                self.arrays["trans_fallback"][lo:hi])

    def skeleton(self, rotations: np.ndarray | None = None, root: np.ndarray | None = None) -> Motion:
        """A :class:`Motion` on the database's skeleton, with the given frames (or one rest frame)."""
        joints = len(self.arrays["parents"])
        if rotations is None:
            rotations = np.tile(np.array([1.0, 0, 0, 0]), (1, joints, 1))
        if root is None:
            root = np.zeros((len(rotations), 3))
        skel = self.header["skeleton"]
        return Motion(
            joint_names=list(skel["joint_names"]),
            parents=np.asarray(self.arrays["parents"], dtype=np.int64),
            offsets=np.asarray(self.arrays["offsets"], dtype=np.float64),
            rotations=np.asarray(rotations, dtype=np.float64),
            root_translation=np.asarray(root, dtype=np.float64),
            frame_time=1.0 / self.fps,
            end_site_parents=np.asarray(self.arrays["end_site_parents"], dtype=np.int64),
            end_site_offsets=np.asarray(self.arrays["end_site_offsets"], dtype=np.float64),
            rotation_orders=list(skel.get("rotation_orders") or ["ZXY"] * joints),
            name=self.header["song"].get("name", ""),
        )

    def summary(self) -> dict[str, Any]:
        """Figures a person checks first: song, skeleton, sizes."""
        per_segment = np.diff(self.arrays["segment_cand_offsets"])
        return {
            "path": self.path,
            "sha256": self.sha256,
            "format_version": self.header["version"],
            "song": self.header["song"].get("name"),
            "song_sha256": self.header["song"].get("sha256"),
            "song_seconds": self.header["song"].get("duration"),
            "tempo": self.header["song"].get("tempo"),
            "beats_source": self.header["song"].get("beats_source", "tracked"),
            "skeleton": self.header["skeleton"].get("family"),
            "joints": len(self.arrays["parents"]),
            "fps": self.fps,
            "music_segments": self.num_segments,
            "beats": len(self.arrays["beats"]),
            "candidates": self.num_candidates,
            "candidates_per_segment_mean": float(per_segment.mean()) if len(per_segment) else 0.0,
            "transitions": len(self.arrays["trans_target"]),
            "pool_frames": len(self.arrays["pool_rotations"]),
            "skeleton_mix": self.skeleton_mix(),
        }

    def skeleton_mix(self) -> dict[str, dict[str, Any]]:
        """Per source skeleton family: clips, seconds, candidates, and whether they were retargeted.

        Clips without a ``family`` entry (databases built before retargeting) count as the
        database's own family.
        """
        own = self.header["skeleton"].get("family")
        per_clip = np.bincount(np.asarray(self.arrays["cand_clip"], dtype=np.int64), minlength=len(self.header["clips"]))
        mix: dict[str, dict[str, Any]] = {}
        for clip, count in zip(self.header["clips"], per_clip):
            family = clip.get("family", own)
            entry = mix.setdefault(family, {"clips": 0, "seconds": 0.0, "candidates": 0,
                                            "retargeted": bool(clip.get("retargeted", False))})
            entry["clips"] += 1
            entry["seconds"] = round(entry["seconds"] + clip.get("frames", 0) / self.fps, 3)
            entry["candidates"] += int(count)
        return mix


def load_database(path: str | os.PathLike, *, verify: bool = True) -> SongDatabase:
    """Open a ``.dbx`` read-only and memory-mapped; see :meth:`SongDatabase.load`.

    Nothing from the file is used before it is checked: the header against the schema (format,
    types, an allow-list of dtypes, shapes, offsets inside the file), then the checksum, then the
    writer's consistency check on the contents. Anything wrong is a DatabaseError naming what.
    """
    path = str(path)
    try:
        handle = open(path, "rb")
    except (OSError, ValueError) as exc:  # ValueError: a NUL in the path
        raise DatabaseError(f"{path}: cannot open the song database: {getattr(exc, 'strerror', None) or exc}") from None
    with handle:
        size = os.fstat(handle.fileno()).st_size
        if size < _PREAMBLE.size + _TRAILER_SIZE:
            raise DatabaseError(f"{path}: {size} bytes is too short for a song database "
                                "(an empty or interrupted copy?)")
        view = mmap.mmap(handle.fileno(), 0, access=mmap.ACCESS_READ)
    magic, version, header_len = _PREAMBLE.unpack_from(view, 0)
    if magic != MAGIC:
        # The file's bytes are not quoted: over the control socket they could be anyone's secret.
        raise DatabaseError(f"{path}: not a dancebox song database (it does not start with {MAGIC!r})")
    if version != FORMAT_VERSION:
        raise DatabaseError(_version_message(path, version))
    body_end = _PREAMBLE.size + header_len
    if body_end > size - _TRAILER_SIZE:
        raise DatabaseError(f"{path}: truncated: the header alone needs {body_end} bytes, the file has {size}")
    try:
        header = _parse_header(bytes(view[_PREAMBLE.size:body_end]), path)
        arrays_end = _expected_size(header, body_end, path)
    except DatabaseError:
        # A damaged header is most often a damaged file: say so plainly when the checksum agrees.
        if verify and not _trailer_matches(view, size):
            raise DatabaseError(f"{path}: checksum mismatch: the file was altered or damaged; "
                                "rebuild or deploy it again") from None
        raise
    if size != arrays_end + _TRAILER_SIZE:
        kind = "truncated" if size < arrays_end + _TRAILER_SIZE else "longer than its header says"
        raise DatabaseError(f"{path}: {kind}: expected {arrays_end + _TRAILER_SIZE} bytes, found {size} "
                            "(an interrupted copy? deploy it again)")
    tag = bytes(view[arrays_end:arrays_end + len(TRAILER_TAG)])
    stored = bytes(view[arrays_end + len(TRAILER_TAG):size])
    if tag != TRAILER_TAG:
        raise DatabaseError(f"{path}: the checksum trailer is missing: the file is damaged")
    if verify:
        actual = hashlib.sha256(memoryview(view)[:arrays_end]).digest()
        if actual != stored:
            raise DatabaseError(f"{path}: checksum mismatch (stored {stored.hex()[:12]}..., computed "
                                f"{actual.hex()[:12]}...): the file was altered or damaged; rebuild or deploy it again")
    arrays = {}
    for name, entry in header["arrays"].items():
        shape = tuple(entry["shape"])
        count = math.prod(shape)
        arrays[name] = np.frombuffer(view, dtype=np.dtype(entry["dtype"]), count=count,
                                     offset=body_end + entry["offset"]).reshape(shape)
    _check_loaded(arrays, header, path)
    return SongDatabase(path=path, header=header, arrays=arrays, sha256=stored.hex())


def _version_message(path: str, version: int) -> str:
    """Why a file of another format version is refused, and what to do (the daemon shows it)."""
    if 0 < version < FORMAT_VERSION:
        return (f"{path}: database format version {version} is older than this dancebox's {FORMAT_VERSION} "
                "(it lacks the engine's stored pool analysis): rebuild it with dancebox-build db "
                "(the same --music and --library)")
    return (f"{path}: database format version {version}; this dancebox reads version {FORMAT_VERSION}: "
            "rebuild it with dancebox-build db of this version, or update the box")


# dtypes a database may declare: plain little-endian numbers only (np.dtype() of an arbitrary
# string can mean objects, structs or raise SyntaxError).
ALLOWED_DTYPES = frozenset({"|i1", "|u1", "<i2", "<u2", "<i4", "<u4", "<i8", "<u8", "<f4", "<f8"})
_MAX_DIM = 1 << 40


def _parse_header(raw: bytes, path: str) -> dict:
    """The header JSON, checked for the keys and types the loader and the engine rely on."""
    try:
        header = json.loads(raw, parse_constant=_refuse_constant)
    except (ValueError, RecursionError) as exc:
        raise DatabaseError(f"{path}: the header is not valid JSON ({str(exc)[:120]}): the file is damaged") from None
    if not isinstance(header, dict):
        raise DatabaseError(f"{path}: the header is a JSON {type(header).__name__}, expected an object")
    problems = []
    for key, kind in (("song", dict), ("skeleton", dict), ("clips", list), ("arrays", dict)):
        if not isinstance(header.get(key), kind):
            problems.append(f"header {key} is {type(header.get(key)).__name__}, expected {kind.__name__}")
    fps = header.get("fps")
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not 0 < fps < 10_000:
        problems.append(f"header fps is {str(fps)[:40]!r}, expected a positive frame rate")
    if isinstance(header.get("skeleton"), dict):
        names = header["skeleton"].get("joint_names")
        if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
            problems.append("header skeleton.joint_names is not a list of names")
        height = header["skeleton"].get("figure_height")
        if height is not None and (isinstance(height, bool) or not isinstance(height, (int, float))):
            problems.append(f"header skeleton.figure_height is {str(height)[:40]!r}, expected a number")
        orders = header["skeleton"].get("rotation_orders")
        if orders is not None and not (isinstance(orders, list) and all(
                isinstance(o, str) and sorted(o) == ["X", "Y", "Z"] for o in orders)):
            problems.append("header skeleton.rotation_orders is not a list of axis orders such as 'ZXY'")
    if isinstance(header.get("song"), dict):
        duration = header["song"].get("duration")
        if duration is not None and (isinstance(duration, bool) or not isinstance(duration, (int, float))
                                     or not 0 <= duration < 1e6):
            problems.append(f"header song.duration is {str(duration)[:40]!r}, expected seconds")
    if problems:
        raise DatabaseError(f"{path}: damaged header: " + "; ".join(problems))
    return header


def _refuse_constant(name: str):
    raise ValueError(f"{name} is not a value a database header may hold")


def _check_loaded(arrays: dict[str, np.ndarray], header: dict, path: str) -> None:
    """The writer's consistency check and the invariants the engine indexes by, on loaded contents."""
    try:
        _check_consistency(arrays, header, path)
        problems = _content_problems(arrays, header)
    except DatabaseError as exc:
        raise DatabaseError(str(exc).replace(f"cannot write {path}: ", f"{path}: inconsistent contents: ", 1)) from None
    except Exception as exc:  # the check itself tripped over the contents: that is the finding
        raise DatabaseError(f"{path}: inconsistent contents ({type(exc).__name__}: {exc})") from None
    if problems:
        raise DatabaseError(f"{path}: inconsistent contents: " + "; ".join(problems)
                            + " (a builder bug or a version skew: rebuild the database)")


def _content_problems(a: dict[str, np.ndarray], header: dict) -> list[str]:
    """Cross-array invariants beyond the writer's: indices in range, offsets ascending, numbers finite."""
    problems = []
    joints = len(a["parents"])
    parents = a["parents"].astype(np.int64)
    if joints == 0 or parents[0] != -1 or np.any(parents[1:] < 0) or np.any(parents[1:] >= np.arange(1, joints)):
        problems.append("parents is not a tree listed root first (each parent before its child)")
    if a["offsets"].shape != (joints, 3):
        problems.append(f"offsets shape {a['offsets'].shape} does not fit {joints} joints")
    if len(a["end_site_parents"]) != len(a["end_site_offsets"]) or a["end_site_offsets"].shape[1:] != (3,):
        problems.append("end_site arrays do not match")
    elif len(a["end_site_parents"]) and (a["end_site_parents"].min() < 0 or a["end_site_parents"].max() >= joints):
        problems.append("an End Site hangs from no joint")
    pool = len(a["pool_rotations"])
    if len(a["pool_keyframes"]) and (a["pool_keyframes"].min() < 0 or a["pool_keyframes"].max() >= pool):
        problems.append("a keyframe is outside the frame pool")
    if a["segments"].shape[1:] != (2,):
        problems.append(f"segments shape {a['segments'].shape}, expected (S, 2)")
    elif len(a["segments"]) and np.isfinite(a["segments"]).all():
        seg = a["segments"]
        if seg[0, 0] < 0 or seg[-1, 1] > 1e6 or np.any(seg[:, 1] <= seg[:, 0]) or np.any(np.diff(seg[:, 0]) < 0):
            problems.append("segments are not ascending [start, end) spans of the song")
    if len(a["beats"]) and np.isfinite(a["beats"]).all() and (np.any(np.diff(a["beats"]) < 0) or a["beats"][0] < 0):
        problems.append("beats are not ascending song times")
    if len(a["beats"]) != len(a["beat_in_bar"]):
        problems.append("beats and beat_in_bar differ in length")
    if len(a["segment_energy"]) != len(a["segments"]):
        problems.append("segment_energy and segments differ in length")
    for name in ("segment_cand_offsets", "trans_offsets"):
        offsets = a[name]
        if len(offsets) and (offsets[0] != 0 or np.any(np.diff(offsets) < 0)):
            problems.append(f"{name} does not start at 0 and ascend")
    candidates = len(a["cand_clip"])
    for name in ("cand_start", "cand_frames", "cand_scale", "cand_score", "cand_intensity"):
        if len(a[name]) != candidates:
            problems.append(f"{name} has {len(a[name])} entries for {candidates} candidates")
    if candidates and (a["cand_clip"].min() < 0 or a["cand_clip"].max() >= len(header["clips"])):
        problems.append("a candidate names no clip of the header")
    if candidates and a["cand_frames"].min() < 1:
        problems.append("a candidate spans no frame")
    if candidates and len(a["cand_start"]) == candidates == len(a["cand_frames"]) and (
            a["cand_start"].min() < 0 or (a["cand_start"].astype(np.int64) + a["cand_frames"]).max() > pool):
        problems.append("a candidate reaches outside the frame pool")  # in 64 bits: no i4 wrap-around
    transitions = len(a["trans_target"])
    if len(a["trans_cost"]) != transitions or len(a["trans_fallback"]) != transitions:
        problems.append("transition arrays differ in length")
    for name in ("pool_rotations", "pool_root", "pool_weight_effort", "offsets", "beats", "segments",
                 "cand_scale", "cand_score", "cand_intensity", "trans_cost", "segment_energy"):
        if a[name].size and not np.isfinite(a[name]).all():
            problems.append(f"{name} holds NaN or infinity")
    rotations = a["pool_rotations"]
    if rotations.size and rotations.shape[-1] == 4 and np.isfinite(rotations).all():
        norms = np.einsum("...i,...i->...", rotations, rotations, dtype=np.float64)
        if np.any(np.abs(norms - 1.0) > 0.1):
            problems.append("pool_rotations holds rotations that are not unit quaternions")
    if candidates and len(a["cand_scale"]) == candidates and not (a["cand_scale"] > 0).all():
        problems.append("a candidate's time scale is not positive")
    return problems + _engine_problems(a, pool, joints)


def _engine_problems(a: dict[str, np.ndarray], pool: int, joints: int) -> list[str]:
    """The stored engine arrays (:data:`ENGINE_SCHEMA`) fit the pool they were computed from."""
    if not all(name in a for name in ENGINE_SCHEMA):  # checking a database about to be written
        return []
    problems = []
    candidates = len(a["cand_clip"])
    sizes = {"pool_fastest_step": (pool,), "pool_fixed_effort": (pool,), "joint_weights": (joints,),
             "cand_peak_step": (candidates,), "cand_rhythm_misfit": (candidates,),
             "pool_step_limits": (2,), "foot_lock_levels": (2,), "pool_facing": (pool, 0)}
    for name, allowed in sizes.items():
        if len(a[name]) not in allowed:
            problems.append(f"{name} has {len(a[name])} entries, expected {' or '.join(map(str, allowed))}")
    for name in ENGINE_SCHEMA:
        if a[name].size and not np.isfinite(a[name]).all():
            problems.append(f"{name} holds NaN or infinity")
    beats = a["pool_motion_beats"]
    if len(beats) and np.isfinite(beats).all() and (beats.min() < 0 or beats.max() >= max(pool, 1)):
        problems.append("a motion beat is outside the frame pool")
    return problems


def _trailer_matches(view: mmap.mmap, size: int) -> bool:
    end = size - _TRAILER_SIZE
    if bytes(view[end:end + len(TRAILER_TAG)]) != TRAILER_TAG:
        return False
    return hashlib.sha256(memoryview(view)[:end]).digest() == bytes(view[end + len(TRAILER_TAG):size])


def _expected_size(header: dict, body_end: int, path: str) -> int:
    """Where the arrays end, once every table entry is checked against the schema."""
    if header.get("format") != FORMAT_NAME:
        raise DatabaseError(f"{path}: header format is {str(header.get('format'))[:40]!r}, expected {FORMAT_NAME!r}")
    table = header["arrays"]
    missing = [name for name in FILE_SCHEMA if name not in table]
    if missing:
        raise DatabaseError(f"{path}: arrays missing from the database: {', '.join(missing)}")
    spans = []
    for name, entry in table.items():
        nbytes, offset = _check_entry(name, entry, path)
        spans.append((offset, offset + nbytes, name))
    spans.sort()
    for (_, stop, first), (start, _, second) in zip(spans, spans[1:]):
        if start < stop:
            raise DatabaseError(f"{path}: arrays {first!r} and {second!r} overlap: the table is damaged")
    end = max((stop + _pad(stop) for _, stop, _ in spans), default=0)
    return body_end + end


def _check_entry(name: str, entry, path: str) -> tuple[int, int]:
    """(bytes, offset) of one array table entry, or a DatabaseError naming what is wrong with it."""
    where = f"{path}: array {str(name)[:40]!r}"
    if not isinstance(entry, dict):
        raise DatabaseError(f"{where} has a damaged table entry (not an object)")
    dtype, shape, offset = entry.get("dtype"), entry.get("shape"), entry.get("offset")
    if dtype not in ALLOWED_DTYPES:
        raise DatabaseError(f"{where} has dtype {str(dtype)[:20]!r}, expected one of {', '.join(sorted(ALLOWED_DTYPES))}")
    if name in FILE_SCHEMA and dtype != np.dtype(FILE_SCHEMA[name][0]).str:
        raise DatabaseError(f"{where} is {dtype}, expected {FILE_SCHEMA[name][0]}")
    if not isinstance(shape, list) or len(shape) > 4 or not all(
            isinstance(n, int) and not isinstance(n, bool) and 0 <= n < _MAX_DIM for n in shape):
        raise DatabaseError(f"{where} has shape {str(shape)[:40]}, expected a list of sizes")
    if name in FILE_SCHEMA and len(shape) != FILE_SCHEMA[name][1]:
        raise DatabaseError(f"{where} has {len(shape)} dimensions, expected {FILE_SCHEMA[name][1]}")
    if isinstance(offset, bool) or not isinstance(offset, int) or offset < 0 or offset % ALIGN:
        raise DatabaseError(f"{where} has offset {str(offset)[:30]}, expected a multiple of {ALIGN} from 0")
    return math.prod(shape) * np.dtype(dtype).itemsize, offset


def file_sha256(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    """SHA-256 (hex) of a file's bytes, read in chunks (songs, clips)."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(chunk), b""):
            digest.update(block)
    return digest.hexdigest()
