"""Stage 1: motion analysis of one clip (Laban Weight Effort, keyframes, intensity, rhythm).

Weight Effort (METHOD.md eq. 1) per frame f::

    W(f) = sum_i alpha_i * |theta_dot_i(f)|

``theta_dot_i`` is the rotational speed of joint ``i`` relative to its parent, in rad/s, from the
angle of quaternion differences (:meth:`Motion.angular_speed`), so Euler wraps and gimbal flips
give no false spikes.

Per-joint weights ``alpha_i`` (:func:`joint_weights`): rotating joint ``i`` swings everything below
it, so ``alpha_i`` is proportional to the rest-pose *length of the subtree below the joint* (sum of
the bone lengths of its descendants, End Sites included): the root and the spine move the most body,
a wrist the least. Joints that carry no dance (fingers and thumbs, toe digits, twist and share bones
of rigs such as Character Creator, eyes, jaw, tongue, teeth, breasts) get weight 0 and do not count
in the subtree lengths either. The weights are divided by their sum, so ``W`` is a weighted mean
joint speed in rad/s: a 100-joint CC skeleton and a 43-joint Daz skeleton doing the same dance give
comparable ``W``.

Every clip is first resampled to one analysis rate (the database frame rate), so libraries captured
at 30, 60, 100 or 120 fps give the same curves. Then:

- ``W`` is smoothed by a Gaussian of ``smoothing_sigma`` **seconds** (mocap jitter makes tiny local
  minima otherwise);
- motion **keyframes** are the local minima of the smoothed ``W`` at least ``min_keyframe_spacing``
  seconds apart (the deeper one wins) and with a prominence of at least ``min_prominence`` times the
  clip's median ``W`` (a dancer standing still jitters, but does not "stop" every 0.2 s);
- the **intensity** of a keyframe interval is the mean of the raw ``W`` over it;
- the **motion rhythm feature** is the keyframe impulse train convolved with a Gaussian of
  ``rhythm_sigma`` seconds, sampled at any rate: a function of time, like the music's.

A dummy root above the body (game exporters' ``joint_Root`` over ``Hips``) is folded into the body
root first (:func:`appliance.motion.skeleton.rooted_at_body`), so the database's root is the hips.
A reference pose (T-pose) held at the start or end of a file is cut first
(:func:`trim_reference_pose`), so no candidate shows it.

The analysis of each file, together with the motion itself prepared for the database (Y up, at the
analysis rate), is cached on disk keyed by the file's SHA-256 and a hash of the settings: a rebuild
for a new song does not parse or analyse the library again. Cache folder: ``$DANCEBOX_CACHE`` or
``$XDG_CACHE_HOME/dancebox`` (``~/.cache/dancebox`` when unset); ``DANCEBOX_CACHE=off`` (or ``use_cache=False``, ``--no-cache``) disables it.
Entries (``.entry``) are one file each: a JSON header (with the layout) and every array packed into
one blob after it (one read; no pickle, no zip layer checking a CRC of every byte). The files' digests
are remembered by their stat in ``digests.json`` there (:func:`known_digest`): a warm build does not
read the whole library to hash it (82 MB for the shared one).
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import struct
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from appliance.errors import AnalysisError, BvhError
from appliance.motion import Motion, load_bvh, skeleton_family, to_y_up
from appliance.motion import quaternions as quat
from appliance.motion.skeleton import rooted_at_body, split_side

ANALYSIS_VERSION = 4  # bump when the computation changes, so old cache entries are not reused

# Joint parts (after the side is split off) that carry no dance: fingers, toe digits, rig helpers,
# face. Matched against the lower-case part name from `split_side`.
_NON_DANCE = re.compile(
    r"^(hand)?(thumb|index|mid|middle|ring|pinky|little|finger|bigtoe|pinkytoe|ringtoe|midtoe|indextoe)\d*"
    r"|twist|share|eye|jaw|tongue|teeth|facial|breast|nub$|_end$")


@dataclass(frozen=True)
class MotionSettings:
    """Choices of the motion analysis; all times in seconds so frame rates do not matter.

    Attributes
    ----------
    fps : float
        Analysis rate: every clip is resampled to it (it is also the database frame rate).
    smoothing_sigma : float
        Gaussian smoothing of W before keyframe picking, seconds.
    min_keyframe_spacing : float
        Minimum time between two keyframes, seconds (0.2 s: eighth notes up to 150 BPM).
    min_prominence : float
        Minimum depth of a keyframe minimum, as a fraction of the clip's median W.
    rhythm_sigma : float
        Width of each keyframe impulse in the rhythm feature, seconds.
    max_joint_speed : float
        Joint speeds are capped at this many rad/s (25: four turns a second) before the sum, so a
        capture glitch (a joint flipping in one frame) does not drown the dance.
    """

    fps: float = 30.0
    smoothing_sigma: float = 0.05
    min_keyframe_spacing: float = 0.2
    min_prominence: float = 0.1
    rhythm_sigma: float = 0.05
    max_joint_speed: float = 25.0

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            if not (isinstance(value, (int, float)) and np.isfinite(value) and value >= 0):
                raise AnalysisError(f"motion setting {name} must be a non-negative number, got {value!r}")
        if self.fps <= 0:
            raise AnalysisError(f"motion setting fps must be positive, got {self.fps!r}")

    def digest(self) -> str:
        """Short hash of the settings and the analysis version (part of every cache key)."""
        text = json.dumps(dict(asdict(self), version=ANALYSIS_VERSION), sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


@dataclass
class MotionAnalysis:
    """Weight Effort and keyframes of one clip at the analysis rate.

    Attributes
    ----------
    fps : float
        Rate of every per-frame array.
    joint_weights : np.ndarray [shape=(J,)]
        alpha_i of eq. 1 (sum 1).
    weight_effort : np.ndarray [shape=(F,)]
        W(f), rad/s.
    smoothed : np.ndarray [shape=(F,)]
        W after the Gaussian smoothing (keyframes are its minima).
    keyframes : np.ndarray [shape=(K,), dtype=int]
        Frames of the motion keyframes, ascending.
    intensity : np.ndarray [shape=(K-1,)]
        Mean W of each interval ``[keyframes[k], keyframes[k+1])``.
    rhythm_sigma : float
        Width of the keyframe impulses of :meth:`rhythm_feature`, seconds.
    """

    fps: float
    joint_weights: np.ndarray
    weight_effort: np.ndarray
    smoothed: np.ndarray
    keyframes: np.ndarray
    intensity: np.ndarray
    rhythm_sigma: float = 0.05

    @property
    def num_frames(self) -> int:
        return len(self.weight_effort)

    @property
    def duration(self) -> float:
        return self.num_frames / self.fps

    @property
    def keyframe_times(self) -> np.ndarray:
        """Keyframe times in seconds ``(K,)``."""
        return self.keyframes / self.fps

    def rhythm_feature(self, start: float, end: float, rate: float) -> np.ndarray:
        """The keyframe train smoothed by a Gaussian, sampled at ``rate`` Hz over ``[start, end)``.

        Returns
        -------
        np.ndarray [shape=(round((end - start) * rate),)]
            Sample ``n`` is the feature at time ``start + n / rate`` seconds (peaks of 1 at keyframes).
        """
        return impulse_train(self.keyframe_times, start, end, rate, self.rhythm_sigma)


def impulse_train(times: np.ndarray, start: float, end: float, rate: float, sigma: float) -> np.ndarray:
    """Sum of unit Gaussians of ``sigma`` seconds centred on ``times``, sampled at ``rate`` Hz.

    Returns
    -------
    np.ndarray [shape=(round((end - start) * rate),)]
    """
    if rate <= 0:
        raise AnalysisError(f"rhythm feature rate must be positive, got {rate!r}")
    count = max(0, int(round((end - start) * rate)))
    out = np.zeros(count)
    if count == 0 or len(times) == 0:
        return out
    sigma = max(sigma, 1e-3)
    half = int(np.ceil(4 * sigma * rate))
    centre = (np.asarray(times, dtype=float) - start) * rate  # (K,) in samples
    index = np.round(centre).astype(np.int64)[:, None] + np.arange(-half, half + 1)  # (K, taps)
    value = np.exp(-0.5 * ((index - centre[:, None]) / (sigma * rate)) ** 2)
    keep = (index >= 0) & (index < count)
    out += np.bincount(index[keep], weights=value[keep], minlength=count)
    return out


# ------------------------------------------------------------------------------ weights and W
def is_dance_joint(name: str) -> bool:
    """False for fingers, toe digits, twist/share bones, eyes and face: joints eq. 1 leaves out."""
    _, part = split_side(name)
    return not _NON_DANCE.search(part.lower())


def joint_weights(motion: Motion) -> np.ndarray:
    """Per-joint weights alpha_i of eq. 1 (see the module docstring), summing to 1.

    Returns
    -------
    np.ndarray [shape=(J,)]
        0 for joints that carry no dance, otherwise proportional to the length of the subtree.
    """
    joints = motion.num_joints
    parents = motion.parents
    dance = np.array([is_dance_joint(n) for n in motion.joint_names])
    dance[0] = True  # the root always counts, whatever it is called
    for j in range(joints - 1, 0, -1):  # a helper-named joint inside a chain (CC's NeckTwist) is dance
        dance[parents[j]] |= dance[j]
    has_dance_child = np.zeros(joints, dtype=bool)
    has_dance_child[parents[1:][dance[1:]]] = True
    # A chain's last dance joint (hand, head, foot) moves what hangs below it: count its reach (to
    # the farthest fingertip or End Site) once, so five 3-bone fingers weigh like two 2-bone ones.
    below = np.where(has_dance_child, 0.0, _reach(motion))
    bone = np.linalg.norm(motion.offsets, axis=1)
    for j in range(joints - 1, 0, -1):  # parents come before children: accumulate leaves upward
        if dance[j]:
            below[parents[j]] += below[j] + bone[j]
    weights = below * dance
    if weights.sum() <= 0:  # a degenerate rig (all offsets zero): fall back to equal weights
        weights = dance.astype(float)
    return weights / weights.sum()


def _reach(motion: Motion) -> np.ndarray:
    """Rest-pose distance from each joint to its farthest descendant joint or End Site ``(J,)``."""
    rest = motion.rest_positions()  # (J + E, 3)
    owner = np.concatenate([np.arange(motion.num_joints), motion.end_site_parents])
    points_parent = np.concatenate([motion.parents, motion.end_site_parents])
    reach = np.zeros(motion.num_joints)
    for point in range(1, len(rest)):
        ancestor = points_parent[point] if point < motion.num_joints else owner[point]
        while ancestor >= 0:  # walk up: every ancestor reaches this point
            reach[ancestor] = max(reach[ancestor], float(np.linalg.norm(rest[point] - rest[ancestor])))
            ancestor = motion.parents[ancestor]
    return reach


def weight_effort(motion: Motion, weights: np.ndarray | None = None, max_joint_speed: float = np.inf) -> np.ndarray:
    """W(f) of eq. 1, rad/s.

    Parameters
    ----------
    motion : Motion
        Any frame rate; speeds are per second.
    weights : np.ndarray [shape=(J,)], optional
        alpha_i; :func:`joint_weights` by default.
    max_joint_speed : float
        Cap on each joint's speed, rad/s.

    Returns
    -------
    np.ndarray [shape=(F,)]
    """
    if weights is None:
        weights = joint_weights(motion)
    return np.minimum(motion.angular_speed(), max_joint_speed) @ weights


def gaussian_smooth(values: np.ndarray, sigma_frames: float) -> np.ndarray:
    """Gaussian smoothing with edge values repeated (no dip towards zero at the clip ends)."""
    if sigma_frames <= 0 or len(values) < 2:
        return np.asarray(values, dtype=float).copy()
    half = int(np.ceil(4 * sigma_frames))
    taps = np.arange(-half, half + 1)
    kernel = np.exp(-0.5 * (taps / sigma_frames) ** 2)
    kernel /= kernel.sum()
    padded = np.pad(np.asarray(values, dtype=float), half, mode="edge")
    return np.convolve(padded, kernel, mode="valid")


def find_keyframes(smoothed: np.ndarray, fps: float, settings: MotionSettings) -> np.ndarray:
    """Local minima of smoothed W, spaced and deep enough (see the module docstring).

    A minimum counts when W rises by at least ``min_prominence`` x median(W) on both sides within
    ``min_keyframe_spacing``; of two minima closer than the spacing the lower one is kept.
    (numpy only: scipy.signal costs seconds to import in every worker process.)

    Returns
    -------
    np.ndarray [shape=(K,), dtype=int64]
    """
    values = np.asarray(smoothed, dtype=float)
    if len(values) < 3:
        return np.zeros(0, dtype=np.int64)
    step = np.diff(values)
    # Strict minima, and the middle of flat-bottomed ones: falling into f, not falling out of it.
    falling_in = np.concatenate([[False], step < 0])
    rising_out = np.concatenate([step > 0, [False]])
    flat = np.concatenate([step == 0, [False]])
    minima = []
    f = 1
    while f < len(values) - 1:
        if falling_in[f]:
            g = f
            while g < len(values) - 1 and flat[g]:
                g += 1
            if g < len(values) - 1 and rising_out[g]:
                minima.append((f + g) // 2)
            f = g + 1
        else:
            f += 1
    if not minima:
        return np.zeros(0, dtype=np.int64)
    minima = np.array(minima)
    spacing = max(1, int(round(settings.min_keyframe_spacing * fps)))
    depth = settings.min_prominence * float(np.median(values))
    padded = np.pad(values, spacing, mode="edge")
    windows = np.lib.stride_tricks.sliding_window_view(padded, 2 * spacing + 1)[minima]
    left_rise = windows[:, :spacing].max(axis=1) - values[minima]
    right_rise = windows[:, spacing + 1:].max(axis=1) - values[minima]
    minima = minima[(np.minimum(left_rise, right_rise) >= max(depth, 1e-9))]
    kept: list[int] = []
    taken = np.zeros(len(values), dtype=bool)  # frames within the spacing of a kept keyframe
    for f in minima[np.argsort(values[minima], kind="stable")]:  # lowest first
        if not taken[f]:
            kept.append(int(f))
            taken[max(0, f - spacing + 1):f + spacing] = True
    return np.sort(np.array(kept, dtype=np.int64))


def interval_intensity(values: np.ndarray, keyframes: np.ndarray) -> np.ndarray:
    """Mean of ``values`` over each interval between consecutive keyframes ``(K-1,)``."""
    if len(keyframes) < 2:
        return np.zeros(0)
    sums = np.concatenate([[0.0], np.cumsum(values)])
    return (sums[keyframes[1:]] - sums[keyframes[:-1]]) / np.diff(keyframes)


def analyse_motion(motion: Motion, settings: MotionSettings = MotionSettings()) -> MotionAnalysis:
    """Weight Effort, keyframes and intensity of ``motion`` at ``settings.fps``.

    ``motion`` is resampled to the analysis rate first when it is at another rate.
    """
    if motion.num_frames < 2:
        raise AnalysisError(f"{motion.name or 'motion'}: {motion.num_frames} frame(s); need at least 2 "
                            "to measure movement")
    motion = motion.resampled(settings.fps)
    weights = joint_weights(motion)
    effort = weight_effort(motion, weights, settings.max_joint_speed)
    smoothed = gaussian_smooth(effort, settings.smoothing_sigma * settings.fps)
    keyframes = find_keyframes(smoothed, settings.fps, settings)
    return MotionAnalysis(
        fps=settings.fps, joint_weights=weights, weight_effort=effort, smoothed=smoothed,
        keyframes=keyframes, intensity=interval_intensity(effort, keyframes),
        rhythm_sigma=settings.rhythm_sigma)


# ------------------------------------------------------------------------- reference poses
REFERENCE_POSE_DEGREES = 12.0


def pose_angle_from_rest(motion: Motion, weights: np.ndarray | None = None) -> np.ndarray:
    """Per frame, the joints' mean rotation away from the rest pose, degrees ``(F,)``.

    Weighted like eq. 1 (:func:`joint_weights`), the root left out: turning or tilting the whole
    body does not leave the rest pose, bending the limbs does.
    """
    weights = joint_weights(motion) if weights is None else np.asarray(weights, dtype=float)
    weights = weights.copy()
    weights[0] = 0.0
    if weights.sum() <= 0:
        return np.zeros(motion.num_frames)
    angles = np.degrees(quat.qangle(motion.rotations))  # (F, J)
    return angles @ (weights / weights.sum())


def trim_reference_pose(motion: Motion, max_degrees: float = REFERENCE_POSE_DEGREES) -> tuple[Motion, int]:
    """``motion`` without a leading or trailing reference pose (a T-pose held before the take).

    Capture files often start with the rig's rest pose (the CMU salsa files hold it for a frame or
    two, others for seconds) and then jump into the dance. A candidate starting there would show a
    T-pose, or a one-frame jump, in the middle of a dance. Frames count as the reference pose when
    the limbs are within ``max_degrees`` (mean, weighted) of the rest pose; only runs at the ends are
    cut, and only when the rest of the clip keeps clearly away from the rest pose (a rig whose rest
    pose resembles the dance is left alone).

    Returns
    -------
    motion : Motion
        The trimmed clip (``motion`` itself when nothing is cut).
    lead : int
        Frames cut at the start.
    """
    angle = pose_angle_from_rest(motion)
    away = np.flatnonzero(angle >= max_degrees)
    if len(away) < 2:
        return motion, 0
    first, last = int(away[0]), int(away[-1]) + 1
    if (first == 0 and last == motion.num_frames) or np.median(angle[first:last]) < 1.5 * max_degrees:
        return motion, 0
    return motion.slice(first, last), first


# --------------------------------------------------------------------------- files and cache
@dataclass
class AnalysedClip:
    """One BVH file prepared for the database: its motion (Y up, at the analysis rate) and analysis.

    Attributes
    ----------
    path : str
        Where it was read from.
    sha256 : str
        Hex SHA-256 of the file's bytes.
    family : str
        :func:`appliance.motion.skeleton_family` of the file.
    source_fps : float
        Frame rate in the file.
    source_frames : int
        Frames in the file.
    motion : Motion
        Y up, resampled to ``analysis.fps``.
    analysis : MotionAnalysis
    from_cache : bool
        True when read back from the cache rather than computed.
    """

    path: str
    sha256: str
    family: str
    source_fps: float
    source_frames: int
    motion: Motion
    analysis: MotionAnalysis
    from_cache: bool = field(default=False, compare=False)

    @property
    def name(self) -> str:
        return Path(self.path).name


def cache_dir() -> Path | None:
    """The cache folder, or None when ``DANCEBOX_CACHE`` is ``off``/``0``/``none``/``false``.

    ``DANCEBOX_CACHE`` when set to a folder, else ``$XDG_CACHE_HOME/dancebox`` (the XDG base
    directory rule), else ``~/.cache/dancebox``. Deleting the folder clears it; nothing else
    lives there but re-computable analyses (and the numba compile lock).
    """
    value = os.environ.get("DANCEBOX_CACHE", "").strip()
    if value.lower() in ("off", "0", "none", "false", "no"):
        return None
    if value:
        return Path(value).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME", "").strip()
    # XDG: a relative path is invalid and is to be ignored.
    base = Path(xdg) if xdg and os.path.isabs(xdg) else Path.home() / ".cache"
    return base / "dancebox"


def file_digest(path: str | os.PathLike) -> str:
    """Hex SHA-256 of a file's bytes."""
    digest = hashlib.sha256()
    try:
        with open(path, "rb") as handle:
            for block in iter(lambda: handle.read(1 << 20), b""):
                digest.update(block)
    except OSError as exc:
        raise BvhError(f"cannot read the file: {exc.strerror or exc}", str(path)) from None
    return digest.hexdigest()


_RACY_S = 2.0   # a file modified this recently may change again within its timestamp's tick


def known_digest(path: str | os.PathLike, folder: Path | None) -> str:
    """:func:`file_digest` of ``path``, remembered in ``folder``'s ``digests.json`` by the file's
    device, inode, size and modification time, so a warm build does not read the whole library.

    A file whose stat is unchanged is taken as unchanged (as git and rsync take it); a digest is
    only remembered for a file last modified at least ``_RACY_S`` seconds before it was read, so
    an edit within one timestamp tick of the hashing is never missed. Without a folder (cache
    off) the file is hashed.
    """
    if folder is None:
        return file_digest(path)
    try:
        st = os.stat(path)
    except OSError:
        return file_digest(path)   # raises the clear error
    key, stamp = os.path.realpath(path), [st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns]
    memo = _digest_memo(folder)
    known = memo.get(key)
    if isinstance(known, list) and len(known) == 2 and known[0] == stamp and isinstance(known[1], str):
        return known[1]
    digest = file_digest(path)
    if time.time() - st.st_mtime >= _RACY_S:
        memo[key] = [stamp, digest]
        _save_digest_memo(folder, memo)
    return digest


_DIGEST_MEMOS: dict[Path, dict] = {}


def _digest_memo(folder: Path) -> dict:
    if folder not in _DIGEST_MEMOS:
        try:
            memo = json.loads((folder / "digests.json").read_text())
        except (OSError, ValueError):
            memo = {}
        _DIGEST_MEMOS[folder] = memo if isinstance(memo, dict) else {}
    return _DIGEST_MEMOS[folder]


def _save_digest_memo(folder: Path, memo: dict) -> None:
    try:
        folder.mkdir(parents=True, exist_ok=True)
        tmp = folder / f"digests.json.tmp{os.getpid()}"
        tmp.write_text(json.dumps(memo))
        os.replace(tmp, folder / "digests.json")
    except OSError:
        pass  # a read-only cache only costs reading the files again


def analyse_file(path: str | os.PathLike, settings: MotionSettings = MotionSettings(), *,
                 use_cache: bool = True) -> AnalysedClip:
    """Load, prepare and analyse one BVH file, through the on-disk cache.

    Raises
    ------
    BvhError
        The file cannot be read or parsed.
    AnalysisError
        The file holds fewer than 2 frames.
    """
    path = str(path)
    sha = known_digest(path, cache_dir() if use_cache else None)
    entry = _motion_entry(sha, settings) if use_cache else None
    if entry is not None and entry.exists():
        cached = _read_entry(entry, path)
        if cached is not None:
            return cached
    # A dummy root above the hips (game exporters) is folded away: the database root is the body's.
    source = rooted_at_body(load_bvh(path))
    dance, _ = trim_reference_pose(source)  # at the file's rate, before resampling blurs the jump
    motion = to_y_up(dance).resampled(settings.fps)
    # The cache and the database hold float32 rotations: analyse exactly those, so a cached and a
    # fresh analysis agree to the bit.
    motion.rotations = motion.rotations.astype(np.float32).astype(np.float64)
    clip = AnalysedClip(path=path, sha256=sha, family=skeleton_family(source), source_fps=source.fps,
                        source_frames=source.num_frames, motion=motion,
                        analysis=analyse_motion(motion, settings))
    if entry is not None:
        _write_entry(entry, clip)
    return clip


# An entry: its arrays packed into one blob after a JSON header (write_packed). Formerly an .npz,
# whose zip layer checked a CRC-32 of every byte read: a third of a warm build's cache reading.
ENTRY_SUFFIX = ".entry"
_ENTRY_MAGIC = b"DBXENTRY"
_ENTRY_PREAMBLE = struct.Struct("<8sQ")   # magic, header length


def cached_analysis(path: str | os.PathLike, settings: MotionSettings = MotionSettings()) -> AnalysedClip | None:
    """The file's cached :func:`analyse_file` result, or None (not cached, unreadable, cache off)."""
    try:
        entry = _motion_entry(known_digest(path, cache_dir()), settings)
    except BvhError:
        return None
    return _read_entry(entry, str(path)) if entry is not None and entry.exists() else None


def _motion_entry(sha: str, settings: MotionSettings) -> Path | None:
    folder = cache_dir()
    return folder / f"motion-{sha[:32]}-{settings.digest()}{ENTRY_SUFFIX}" if folder else None


def _write_entry(entry: Path, clip: AnalysedClip) -> None:
    m, a = clip.motion, clip.analysis
    meta = {"sha256": clip.sha256, "family": clip.family, "source_fps": clip.source_fps,
            "source_frames": clip.source_frames, "joint_names": m.joint_names,
            "rotation_orders": m.rotation_orders, "frame_time": m.frame_time, "name": m.name,
            "fps": a.fps, "rhythm_sigma": a.rhythm_sigma}
    arrays = dict(
        parents=m.parents, offsets=m.offsets,
        rotations=m.rotations.astype(np.float32), root=m.root_translation,
        end_site_parents=m.end_site_parents, end_site_offsets=m.end_site_offsets,
        joint_weights=a.joint_weights, weight_effort=a.weight_effort, smoothed=a.smoothed,
        keyframes=a.keyframes, intensity=a.intensity)
    if m.translations is not None:
        arrays["translations"] = m.translations.astype(np.float32)
    write_packed(entry, meta, arrays)


def write_packed(entry: Path, meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> None:
    """Write a cache entry atomically: ``meta`` (JSON, with the arrays' layout added) and the
    arrays packed into one 16-byte aligned blob. A failure to write is ignored (a read-only or
    full cache only costs speed next time, never the build)."""
    layout, blob = _pack(arrays)
    header = json.dumps(dict(meta, layout=layout)).encode()
    header += b" " * (-(len(header) + _ENTRY_PREAMBLE.size) % 16)
    try:
        entry.parent.mkdir(parents=True, exist_ok=True)
        tmp = entry.with_name(f"{entry.name}.tmp{os.getpid()}")
        with open(tmp, "wb") as handle:
            handle.write(_ENTRY_PREAMBLE.pack(_ENTRY_MAGIC, len(header)))
            handle.write(header)
            handle.write(memoryview(blob))
        os.replace(tmp, entry)
    except OSError:
        pass


def read_packed(entry: Path) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """The ``meta`` and the arrays (writable views of one buffer) of a :func:`write_packed` entry.

    Raises
    ------
    OSError, ValueError
        Unreadable, not an entry, or cut short.
    """
    with open(entry, "rb") as handle:
        data = bytearray(os.fstat(handle.fileno()).st_size)
        if handle.readinto(data) != len(data):
            raise ValueError(f"{entry}: read short")
    if len(data) < _ENTRY_PREAMBLE.size:
        raise ValueError(f"{entry}: cut short")
    magic, length = _ENTRY_PREAMBLE.unpack_from(data)
    start = _ENTRY_PREAMBLE.size + length
    if magic != _ENTRY_MAGIC or start > len(data):
        raise ValueError(f"{entry}: not a cache entry")
    meta = json.loads(bytes(data[_ENTRY_PREAMBLE.size:start]))
    if not isinstance(meta, dict):
        raise ValueError(f"{entry}: not a cache entry")
    return meta, _unpack(np.frombuffer(data, dtype=np.uint8, offset=start), meta["layout"])


def _pack(arrays: dict[str, np.ndarray]) -> tuple[dict[str, list], np.ndarray]:
    """Arrays as one byte array and their layout ``{name: [dtype, shape, offset]}`` (16-byte aligned).

    numpy reads each array of an ``.npz`` through its own zip member and header parse: for the
    library's dozens of entries that cost more than the whole candidate search.
    """
    layout, parts, offset = {}, [], 0
    for name, value in arrays.items():
        value = np.ascontiguousarray(value)
        layout[name] = [value.dtype.str, list(value.shape), offset]
        padded = -(-value.nbytes // 16) * 16
        parts.append(np.frombuffer(value.tobytes() + bytes(padded - value.nbytes), dtype=np.uint8))
        offset += padded
    return layout, (np.concatenate(parts) if parts else np.zeros(0, np.uint8))


def _unpack(blob: np.ndarray, layout: dict[str, list]) -> dict[str, np.ndarray]:
    """The arrays of :func:`_pack`, as views of ``blob`` (writable when ``blob`` is)."""
    out = {}
    for name, (dtype, shape, offset) in layout.items():
        dtype = np.dtype(dtype)
        count = int(np.prod(shape, dtype=np.int64))
        if dtype.hasobject or offset < 0 or offset + count * dtype.itemsize > len(blob):
            raise ValueError(f"cache entry array {name} lies outside its data")
        out[name] = blob[offset:offset + count * dtype.itemsize].view(dtype).reshape(shape)
    return out


def _read_entry(entry: Path, path: str) -> AnalysedClip | None:
    """The cached clip, or None when the entry is unreadable (then it is simply recomputed)."""
    try:
        meta, data = read_packed(entry)
        motion = Motion(
            joint_names=list(meta["joint_names"]), parents=data["parents"], offsets=data["offsets"],
            rotations=data["rotations"].astype(np.float64), root_translation=data["root"],
            frame_time=float(meta["frame_time"]),
            translations=data["translations"].astype(np.float64) if "translations" in data else None,
            end_site_parents=data["end_site_parents"], end_site_offsets=data["end_site_offsets"],
            rotation_orders=list(meta["rotation_orders"]), name=meta["name"])
        analysis = MotionAnalysis(
            fps=float(meta["fps"]), joint_weights=data["joint_weights"],
            weight_effort=data["weight_effort"], smoothed=data["smoothed"],
            keyframes=data["keyframes"], intensity=data["intensity"],
            rhythm_sigma=float(meta["rhythm_sigma"]))
    except Exception:  # noqa: BLE001 - any damage (a cut file, a wrong array) only costs a recomputation
        return None
    return AnalysedClip(path=path, sha256=meta["sha256"], family=meta["family"],
                        source_fps=float(meta["source_fps"]), source_frames=int(meta["source_frames"]),
                        motion=motion, analysis=analysis, from_cache=True)
