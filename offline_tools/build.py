"""Stage 5 and the ``library``, ``music`` and ``db`` commands of ``dancebox-build``.

``build_database`` runs the whole offline method for one song: music analysis, the library's motion
analysis (cached per file), candidates per music segment (rhythm matching), connectivity between
consecutive segments, and writes the song database (:mod:`appliance.database`, whose docstring is the
schema).

Music segments longer than ``max_segment_seconds`` (phrases of 30-45 s happen) are cut at downbeats
into near-equal pieces: a candidate must fit inside one clip (at scale 0.9 it spans D / 0.9 source
seconds), and the engine reacts to the user at segment ends. The cap is lowered to 0.9 x the longest
clip of the library so that every piece can have candidates.

A library mixing skeleton families is put on one skeleton first (:mod:`offline_tools.retarget`):
the family with the most seconds of motion, or the one ``--skeleton`` names; clips of the others are
retargeted onto it, and the header's clip table records each clip's source ``family`` and whether it
was ``retargeted``. The database skeleton is that of the target family's first clip (by path). Clips of the same family by
other performers differ in bone lengths; their root translations are scaled by the ratio of figure
heights so that the feet land where the database skeleton's feet are. Animated translations of
non-root joints are not carried (the database holds rotations and the root).
"""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from appliance.errors import AnalysisError
from appliance.motion import Motion, figure_height
from appliance.motion.motion import forward_kinematics
from appliance.motion import quaternions as quat

from .candidates import CandidateSettings, Candidates, MotionStream, find_candidates
from .connectivity import ConnectivitySettings, Transitions, connect, junction_feature_rows
from .motion_analysis import AnalysedClip, MotionSettings, joint_weights

BUILDER_VERSION = 1


@dataclass(frozen=True)
class BuildSettings:
    """Every choice of a build (stored in the database header under ``builder``)."""

    motion: MotionSettings = field(default_factory=MotionSettings)
    candidates: CandidateSettings = field(default_factory=CandidateSettings)
    connectivity: ConnectivitySettings = field(default_factory=ConnectivitySettings)
    max_segment_seconds: float = 10.0


@dataclass
class BuildResult:
    """What a build produced, for summaries, reports and the bench."""

    summary: dict[str, Any]
    segments: np.ndarray
    segment_energy: np.ndarray
    candidates: Candidates
    transitions: Transitions
    clips: list[AnalysedClip]
    timings: dict[str, float]


# -------------------------------------------------------------------------- music segments
def split_long_segments(segments: np.ndarray, energy: np.ndarray, bars: np.ndarray, beats: np.ndarray,
                        max_seconds: float) -> tuple[np.ndarray, np.ndarray]:
    """Cut segments longer than ``max_seconds`` into near-equal pieces at downbeats (else beats).

    Returns
    -------
    segments : np.ndarray [shape=(S', 2)]
    energy : np.ndarray [shape=(S',)]
        Each piece keeps its phrase's energy.
    """
    out, out_energy = [], []
    for (start, end), e in zip(np.asarray(segments, dtype=float), np.asarray(energy, dtype=float)):
        pieces = int(np.ceil((end - start) / max_seconds - 1e-9))
        cuts = []
        if pieces > 1:
            for grid in (bars, beats):
                inner = np.asarray(grid, dtype=float)
                inner = inner[(inner > start + 1.0) & (inner < end - 1.0)]
                if len(inner) >= pieces - 1:
                    break
            for k in range(1, pieces):
                ideal = start + k * (end - start) / pieces
                cuts.append(float(inner[np.argmin(np.abs(inner - ideal))]) if len(inner) else ideal)
        bounds = [start] + sorted(set(cuts)) + [end]
        for a, b in zip(bounds[:-1], bounds[1:]):
            out.append((a, b))
            out_energy.append(e)
    return np.array(out, dtype=float).reshape(-1, 2), np.array(out_energy, dtype=float)


# ------------------------------------------------------------------------------ kinematics
# ------------------------------------------------------------------------------- the build
def build_from_analyses(music: Any, clips: list[AnalysedClip], family: str, out: str | os.PathLike,
                        settings: BuildSettings = BuildSettings(), *, progress: bool = False,
                        timings: dict[str, float] | None = None, use_cache: bool = True) -> BuildResult:
    """Candidates, connectivity and the database file, from an analysed song and analysed clips.

    Parameters
    ----------
    music : MusicAnalysis
        From :func:`offline_tools.music_analysis.analyse_music`.
    clips : list of AnalysedClip
        One skeleton family, all at ``settings.motion.fps``.
    family : str
        Their family name (for the header).
    out : str or PathLike
        The ``.dbx`` to write.
    progress : bool
        Progress bars on stderr.
    timings : dict, optional
        Seconds of earlier stages, merged into the result's timings.
    use_cache : bool
        Read and write the clips' per-frame kinematics in the cache (:mod:`offline_tools.frame_cache`).

    Raises
    ------
    AnalysisError
        No clips, or a music segment without any candidate above the threshold.
    """
    if not clips:
        raise AnalysisError("the motion library is empty: no clip to build from")
    timings = dict(timings or {})
    fps = settings.motion.fps
    clock = time.perf_counter()
    longest = max(c.motion.duration for c in clips)
    max_seconds = min(settings.max_segment_seconds, 0.9 * longest * min(settings.candidates.scales))
    segments, energy = split_long_segments(music.segments, music.segment_energy, music.bars, music.beats,
                                           max_seconds)
    stream = MotionStream.from_features(
        [c.analysis.rhythm_feature(0.0, c.motion.num_frames / fps, fps) for c in clips], fps)
    features = [music.rhythm_feature(float(a), float(b), fps) for a, b in segments]
    candidates = find_candidates(features, stream, settings.candidates)
    _check_every_segment_has_candidates(candidates, segments, settings.candidates, longest)
    timings["candidates"] = time.perf_counter() - clock

    clock = time.perf_counter()
    reference = clips[0].motion
    height = figure_height(reference)
    root_scale = _root_scales(clips, height)
    dance = joint_weights(reference) > 0  # eq. 1's joints; closed under parents, so FK needs no others
    ends, starts = _junctions(candidates, clips, reference, root_scale, dance, height, settings.connectivity)
    transitions = connect(ends, starts, settings.connectivity)
    timings["connectivity"] = time.perf_counter() - clock

    clock = time.perf_counter()
    arrays, clip_table = _assemble(music, segments, energy, candidates, transitions, clips, root_scale)
    for entry, clip in zip(clip_table, clips):  # which skeleton each clip was captured on
        entry["family"], entry["retargeted"] = clip.family, clip.family != family
    header = {
        # path: where the song was read, so that a render on this workstation finds its audio.
        "song": {"name": Path(music.path).name, "path": str(Path(music.path).resolve()),
                 "sha256": music.sha256, "duration": float(music.duration),
                 "tempo": float(music.tempo), "meter": int(music.meter),
                 "beats_source": getattr(music, "beats_source", "tracked")},
        "skeleton": {"family": family, "joint_names": list(reference.joint_names),
                     "rotation_orders": list(reference.rotation_orders), "figure_height": float(height)},
        "fps": float(fps),
        "clips": clip_table,
        "builder": {"version": BUILDER_VERSION, "settings": _jsonable(asdict(settings)),
                    "phrases": [[float(a), float(b)] for a, b in music.segments]},
    }
    from appliance.database import write_database

    frames = _pool_frames(header, arrays, clips, root_scale, candidates, use_cache)
    digest = write_database(out, header, arrays, pool_frames=frames)
    timings["write"] = time.perf_counter() - clock
    summary = _summary(music, segments, candidates, transitions, clips, arrays, digest, out, family, timings)
    summary["segment_cap_seconds"] = round(float(max_seconds), 2)  # phrases are cut to at most this
    summary["skeleton_mix"] = _skeleton_mix(clips, family, candidates)
    return BuildResult(summary=summary, segments=segments, segment_energy=energy, candidates=candidates,
                       transitions=transitions, clips=clips, timings=timings)


def _pool_frames(header: dict, arrays: dict[str, np.ndarray], clips: list[AnalysedClip], root_scale: np.ndarray,
                 candidates: Candidates, use_cache: bool) -> Any:
    """The pool's per-frame kinematics the database writer's engine analysis reads, from the clips'
    cached ones (:mod:`offline_tools.frame_cache`): the same arrays, without kinematics of the pool."""
    from appliance.database import SCHEMA, SongDatabase
    from appliance.engine.precompute import PoolKinematics

    from .frame_cache import pool_frames, skeleton_key

    names = ("parents", "offsets", "end_site_parents", "end_site_offsets")
    stored = {name: np.asarray(arrays[name]).astype(SCHEMA[name][0]) for name in names}  # as the file holds them
    kinematics = PoolKinematics(SongDatabase(path="", header=header, arrays=stored, sha256=""))
    _, _, group_clip, group_lo, group_hi = merged_ranges(candidates.clip, candidates.start, candidates.frames)
    return pool_frames(kinematics, clips, root_scale, (group_clip, group_lo, group_hi),
                       np.asarray(arrays["pool_rotations"], dtype=np.float32),
                       np.asarray(arrays["pool_root"], dtype=np.float32),
                       skeleton_key(stored, header), use_cache=use_cache)


def _root_scales(clips: list[AnalysedClip], height: float) -> np.ndarray:
    """Database height / clip height per clip (root translations are scaled by it); one FK per rig."""
    heights: dict[bytes, float] = {}
    out = np.empty(len(clips))
    for i, clip in enumerate(clips):
        key = np.ascontiguousarray(clip.motion.offsets).tobytes()
        if key not in heights:
            heights[key] = figure_height(clip.motion)
        out[i] = height / heights[key]
    return out


def _check_every_segment_has_candidates(candidates: Candidates, segments: np.ndarray,
                                        settings: CandidateSettings, longest: float) -> None:
    for s, count in enumerate(candidates.per_segment):
        if count:
            continue
        start, end = segments[s]
        best = candidates.best_score[s]
        if not np.isfinite(best):
            raise AnalysisError(
                f"music segment {s} ({start:.1f}-{end:.1f} s) has no candidate: no clip is long enough "
                f"(the segment needs {(end - start) / max(settings.scales):.1f} s of motion, the longest clip "
                f"has {longest:.1f} s); add longer clips or lower --max-segment-seconds")
        hint = np.floor(best * 100) / 100
        raise AnalysisError(
            f"music segment {s} ({start:.1f}-{end:.1f} s) has no candidate above the rhythm threshold "
            f"{settings.threshold:g}: its best match in the library scores {best:.3f}; "
            f"--threshold {hint:g} would give some (or add clips with that rhythm)")


def _junctions(candidates: Candidates, clips: list[AnalysedClip], reference: Motion, root_scale: np.ndarray,
               dance: np.ndarray, height: float, settings: ConnectivitySettings
               ) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Junction features of every candidate's last frame (ends) and first frame (starts), per segment."""
    clip, start, frames = candidates.clip, candidates.start, candidates.frames
    last = start + frames - 1
    # Frames needed, 4 per candidate: last-1, last (end velocity); first, first+1 (start velocity).
    which = np.stack([last - 1, last, start, start + 1], axis=1)
    lengths = np.array([c.motion.num_frames for c in clips])
    which = np.clip(which, 0, (lengths[clip] - 1)[:, None])
    kept = np.flatnonzero(dance)
    remap = np.full(reference.num_joints, -1)
    remap[kept] = np.arange(len(kept))
    rotations = np.empty(which.shape + (len(kept), 4))
    root = np.empty(which.shape + (3,))
    order = np.argsort(clip, kind="stable")
    bounds = np.searchsorted(clip[order], np.arange(len(clips) + 1))
    for c in range(len(clips)):  # gather per clip (a loop over clips, not over frames)
        rows = order[bounds[c]:bounds[c + 1]]
        if len(rows):
            frames = which[rows]
            rotations[rows] = clips[c].motion.rotations[frames[:, :, None], kept]
            root[rows] = clips[c].motion.root_translation[frames] * root_scale[c]
    parents = np.where(reference.parents[kept] >= 0, remap[reference.parents[kept]], -1)
    end_features, start_features = junction_feature_rows(rotations, root, reference.offsets[kept], parents,
                                                         clips[0].analysis.fps, candidates.scale, height,
                                                         settings.velocity_weight)
    ends = [end_features[candidates.segment_slice(s)] for s in range(len(candidates.per_segment))]
    starts = [start_features[candidates.segment_slice(s)] for s in range(len(candidates.per_segment))]
    return ends, starts


def merged_ranges(clip: np.ndarray, start: np.ndarray, frames: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Frame ranges ``[start, start + frames)`` merged clip by clip where they overlap or touch.

    Parameters
    ----------
    clip, start, frames : np.ndarray [shape=(C,), dtype=int]

    Returns
    -------
    order : np.ndarray [shape=(C,)]
        The ranges sorted by clip, then start.
    group : np.ndarray [shape=(C,)]
        Merged range of each sorted one.
    group_clip, group_lo, group_hi : np.ndarray [shape=(G,)]
        Each merged range's clip and frames ``[lo, hi)``, in pool order.
    """
    order = np.lexsort((start, clip))
    c, lo, hi = clip[order], start[order], start[order] + frames[order]
    # A range opens a new group unless it starts by the farthest end so far in its clip: the clip
    # index times a bound on the ends keeps that running maximum within the clip.
    span = int(hi.max()) + 1 if len(hi) else 1
    reach = np.maximum.accumulate(c * span + hi)
    opens = np.ones(len(order), dtype=bool)
    opens[1:] = (c[1:] != c[:-1]) | (c[1:] * span + lo[1:] > reach[:-1])
    first = np.flatnonzero(opens)
    group_hi = np.maximum.reduceat(hi, first) if len(first) else np.zeros(0, dtype=np.int64)
    return order, np.cumsum(opens) - 1, c[first], lo[first], group_hi


def _assemble(music: Any, segments: np.ndarray, energy: np.ndarray, candidates: Candidates,
              transitions: Transitions, clips: list[AnalysedClip], root_scale: np.ndarray
              ) -> tuple[dict[str, np.ndarray], list[dict]]:
    """The database arrays: the frame pool (merged frame ranges per clip) and everything indexing it."""
    reference = clips[0].motion
    order, group, group_clip, group_lo, group_hi = merged_ranges(candidates.clip, candidates.start, candidates.frames)
    group_pool = np.concatenate([[0], np.cumsum(group_hi - group_lo)]).astype(np.int64)
    cand_pool_start = np.empty(candidates.num_candidates, dtype=np.int64)
    cand_pool_start[order] = candidates.start[order] - group_lo[group] + group_pool[group]
    joints, frames = reference.num_joints, int(group_pool[-1])
    # Written in place (cast to float32 on assignment, as astype rounds): one pass over the pool
    # instead of a float32 copy per range and their concatenation.
    pool_rotations = np.empty((frames, joints, 4), np.float32)
    pool_root = np.empty((frames, 3), np.float32)
    pool_weight_effort = np.empty(frames, np.float32)
    pool_keys = []
    for c, lo, hi, at in zip(group_clip.tolist(), group_lo.tolist(), group_hi.tolist(), group_pool.tolist()):
        motion, analysis = clips[c].motion, clips[c].analysis
        pool_rotations[at:at + hi - lo] = motion.rotations[lo:hi]
        pool_root[at:at + hi - lo] = motion.root_translation[lo:hi] * root_scale[c]
        pool_weight_effort[at:at + hi - lo] = analysis.weight_effort[lo:hi]
        keys = analysis.keyframes[(analysis.keyframes >= lo) & (analysis.keyframes < hi)]
        pool_keys.append(keys - lo + at)
    sums = np.concatenate([[0.0], np.cumsum(pool_weight_effort, dtype=np.float64)])
    intensity = (sums[cand_pool_start + candidates.frames] - sums[cand_pool_start]) / np.maximum(candidates.frames, 1)
    arrays = {
        "parents": reference.parents, "offsets": reference.offsets,
        "end_site_parents": reference.end_site_parents, "end_site_offsets": reference.end_site_offsets.reshape(-1, 3),
        "pool_rotations": pool_rotations, "pool_root": pool_root, "pool_weight_effort": pool_weight_effort,
        "pool_keyframes": np.concatenate(pool_keys) if pool_keys else np.zeros(0, np.int64),
        "beats": music.beats, "beat_in_bar": music.beat_in_bar, "segments": segments,
        "segment_energy": energy, "segment_cand_offsets": candidates.segment_offsets,
        "cand_clip": candidates.clip, "cand_start": cand_pool_start, "cand_frames": candidates.frames,
        "cand_scale": candidates.scale, "cand_score": candidates.score, "cand_intensity": intensity,
        "trans_offsets": transitions.offsets, "trans_target": transitions.target, "trans_cost": transitions.cost,
        "trans_fallback": transitions.fallback,
    }
    clip_table = [{"name": c.name, "sha256": c.sha256, "fps": float(c.source_fps),
                   "frames": int(c.motion.num_frames)} for c in clips]
    return arrays, clip_table


def _summary(music: Any, segments: np.ndarray, candidates: Candidates, transitions: Transitions,
             clips: list[AnalysedClip], arrays: dict, digest: str, out: Any, family: str,
             timings: dict[str, float]) -> dict[str, Any]:
    per = candidates.per_segment
    return {
        "ok": True,
        "out": str(out),
        "sha256": digest,
        "music_seconds": round(float(music.duration), 3),
        "tempo": round(float(music.tempo), 2),
        "music_segments": int(len(segments)),
        "music_phrases": int(len(music.segments)),
        "beats": int(len(music.beats)),
        "skeleton": family,
        "clips": len(clips),
        "library_seconds": round(float(sum(c.motion.duration for c in clips)), 3),
        "candidates": int(candidates.num_candidates),
        "candidates_per_segment_mean": round(float(per.mean()) if len(per) else 0.0, 1),
        "candidates_per_segment": [int(n) for n in per],
        "above_threshold_per_segment_mean": round(float(candidates.above_threshold.mean()), 1),
        "transitions": int(transitions.count),
        "transition_fallbacks": int(transitions.fallback.sum()),
        "pool_frames": int(len(arrays["pool_rotations"])),
        "timings": {k: round(v, 3) for k, v in timings.items()},
    }


def _skeleton_mix(clips: list[AnalysedClip], family: str, candidates: Candidates) -> dict[str, dict]:
    """Per source family: clips, seconds, candidates, and whether its clips were retargeted."""
    per_clip = np.bincount(candidates.clip, minlength=len(clips))
    mix: dict[str, dict] = {}
    for clip, count in zip(clips, per_clip):
        entry = mix.setdefault(clip.family, {"clips": 0, "seconds": 0.0, "candidates": 0,
                                             "retargeted": clip.family != family})
        entry["clips"] += 1
        entry["seconds"] = round(entry["seconds"] + clip.motion.duration, 3)
        entry["candidates"] += int(count)
    return mix


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    return value


def build_database(song: str | os.PathLike, library_dirs: list[str], out: str | os.PathLike,
                   settings: BuildSettings = BuildSettings(), *, skeleton: str | None = None, jobs: int = 1,
                   use_cache: bool = True, report_dir: str | os.PathLike | None = None, report_clip: str | None = None,
                   progress: bool = False, given_beats: Any = None) -> BuildResult:
    """The whole offline method for one song (see the module docstring).

    ``given_beats`` (:class:`offline_tools.given_beats.GivenBeats`, from ``--beats``/``--bpm``)
    replaces the tracked beats.

    Returns
    -------
    BuildResult
        ``summary`` holds the ``--json`` keys; ``timings`` seconds per stage and ``total``.

    Raises
    ------
    AnalysisError
        Bad song, empty library, a ``skeleton`` matching no single family, a segment without candidates.
    """
    from .library import load_library
    from .music_analysis import analyse_music
    from .retarget import onto_one_skeleton

    started = time.perf_counter()
    timings: dict[str, float] = {}
    library = load_library(library_dirs, settings.motion, jobs=jobs, use_cache=use_cache,
                           progress=_file_bar("motion library", progress))
    timings["library"] = time.perf_counter() - started
    clock = time.perf_counter()
    # Before the song: a library that cannot be put on one skeleton fails fast.
    mixed = onto_one_skeleton(library, skeleton, settings.motion, use_cache=use_cache,
                              progress=_file_bar("retargeting", progress))
    family, clips = mixed.family, mixed.clips
    timings["retarget"] = time.perf_counter() - clock
    if report_dir is not None and report_clip:
        from .report import pick_clip

        pick_clip(clips, report_clip)  # a misspelt clip fails before the music analysis, not after

    clock = time.perf_counter()
    music = analyse_music(song, progress=_stage_bar("music analysis", progress), given_beats=given_beats)
    timings["music"] = time.perf_counter() - clock

    result = build_from_analyses(music, clips, family, out, settings, progress=progress, timings=timings,
                                 use_cache=use_cache)
    result.summary["library_errors"] = [e.as_dict() for e in library.errors] + [
        {"path": p, "error": e, "where": p} for p, e in mixed.errors]
    result.summary["music_warnings"] = list(getattr(music, "warnings", []))
    if report_dir is not None:
        clock = time.perf_counter()
        from .report import write_report

        result.summary["report"] = write_report(report_dir, music, result, clip_name=report_clip)
        if mixed.examples:
            from .retarget import plot_side_by_side

            pairs = [(source.family, source.motion, moved.motion) for source, moved in mixed.examples]
            result.summary["report"].append(plot_side_by_side(Path(report_dir) / "retarget.png", pairs))
        result.timings["report"] = time.perf_counter() - clock
    result.timings["total"] = time.perf_counter() - started
    result.summary["timings"] = {k: round(v, 3) for k, v in result.timings.items()}
    return result


# --------------------------------------------------------------------------- progress bars
def _file_bar(label: str, enabled: bool):
    """A ``progress(done, total, name)`` callback drawing a tqdm bar on stderr (or None)."""
    if not enabled:
        return None
    from tqdm import tqdm

    state: dict[str, Any] = {}

    def update(done: int, total: int, name: str) -> None:
        if "bar" not in state:
            state["bar"] = tqdm(total=total, desc=label, unit="file", file=sys.stderr, leave=False)
        state["bar"].set_postfix_str(name[:30], refresh=False)
        state["bar"].update(done - state["bar"].n)
        if done >= total:
            state["bar"].close()

    return update


def _stage_bar(label: str, enabled: bool):
    """A ``progress(stage, fraction)`` callback drawing a tqdm bar on stderr (or None)."""
    if not enabled:
        return None
    from tqdm import tqdm

    bar = tqdm(total=100, desc=label, unit="%", file=sys.stderr, leave=False)

    def update(stage: str, fraction: float) -> None:
        bar.set_postfix_str(stage, refresh=False)
        bar.update(int(round(fraction * 100)) - bar.n)
        if fraction >= 1.0:
            bar.close()

    return update


# ------------------------------------------------------------------------------ the commands
def register(subparsers: Any) -> None:
    """Add ``library``, ``music`` and ``db`` to ``dancebox-build``."""
    lib = subparsers.add_parser("library", help="analyse a motion library: per file frames, fps, family, intensity")
    lib.add_argument("folders", nargs="+", metavar="DIR", help="folders of BVH files (searched recursively)")
    _add_motion_options(lib)
    lib.add_argument("--json", action="store_true", help="print one JSON object")
    lib.set_defaults(handler=_cmd_library)

    mus = subparsers.add_parser("music", help="analyse a song: tempo, beats, segments with energy")
    mus.add_argument("song", metavar="SONG", help="wav, flac, ogg or mp3")
    _add_beat_options(mus)
    mus.add_argument("--json", action="store_true", help="print one JSON object")
    mus.set_defaults(handler=_cmd_music)

    db = subparsers.add_parser("db", help="build the song database for the box")
    db.add_argument("--music", required=True, metavar="SONG", help="the song (wav, flac, ogg or mp3)")
    db.add_argument("--library", required=True, nargs="+", metavar="DIR", help="motion library folders")
    db.add_argument("--out", required=True, metavar="SONG.dbx", help="database file to write")
    db.add_argument("--skeleton", metavar="FAMILY",
                    help="the skeleton the database plays, every other family retargeted onto it: a family name "
                         "or a prefix, any letter case (default: the family with the most motion)")
    db.add_argument("--report", metavar="DIR", help="write PNG plots of the analysis into DIR")
    db.add_argument("--report-clip", metavar="NAME", help="the clip weight_effort.png shows (default: the one "
                                                          "the song uses most)")
    db.add_argument("--threshold", type=float, default=CandidateSettings.threshold,
                    help="minimum rhythm correlation of a candidate (default %(default)s)")
    db.add_argument("--max-candidates", type=int, default=CandidateSettings.max_per_segment,
                    help="best candidates kept per music segment, K (default %(default)s)")
    db.add_argument("--transition-threshold", type=float, default=ConnectivitySettings.threshold,
                    help="maximum junction cost in figure heights (default %(default)s)")
    db.add_argument("--max-segment-seconds", type=float, default=BuildSettings.max_segment_seconds,
                    help="cut longer music phrases at downbeats (default %(default)s)")
    _add_motion_options(db)
    _add_beat_options(db)
    db.add_argument("--json", action="store_true", help="print one JSON summary")
    db.epilog = FALLBACKS_HELP
    db.set_defaults(handler=_cmd_db)


def _add_motion_options(parser: Any) -> None:
    parser.add_argument("--fps", type=float, default=MotionSettings.fps,
                        help="analysis and database frame rate (default %(default)s)")
    parser.add_argument("--jobs", type=int, default=1, metavar="N", help="worker processes for the library")
    parser.add_argument("--no-cache", action="store_true",
                        help="do not read or write the per-file analysis cache (in $DANCEBOX_CACHE, else "
                             "$XDG_CACHE_HOME/dancebox, else ~/.cache/dancebox; delete that folder to clear it)")


def _add_beat_options(parser: Any) -> None:
    beats = parser.add_mutually_exclusive_group()
    beats.add_argument("--beats", metavar="FILE",
                       help="use these beats instead of tracking them: one time in seconds per line, optionally "
                            "a beat-in-bar number after it (1 = downbeat)")
    beats.add_argument("--bpm", type=float, metavar="N", help="impose a constant tempo of N beats per minute")
    parser.add_argument("--first-beat", type=float, metavar="T",
                        help="with --bpm: the first beat is at T seconds (default: fitted to the music)")


def _given_beats(args: Any) -> Any:
    """The ``--beats``/``--bpm`` choice as a GivenBeats, or None to track the beats."""
    from .given_beats import read_beat_file, tempo_grid

    if args.first_beat is not None and args.bpm is None:
        raise AnalysisError("--first-beat needs --bpm (a beat file gives its own first beat)")
    if args.beats is not None:
        return read_beat_file(args.beats)
    if args.bpm is not None:
        return tempo_grid(args.bpm, args.first_beat)
    return None


def _progress_enabled() -> bool:
    return sys.stderr.isatty()


def _cmd_library(args: Any) -> int:
    from .library import load_library

    library = load_library(args.folders, MotionSettings(fps=args.fps), jobs=args.jobs,
                           use_cache=not args.no_cache, progress=_file_bar("motion library", _progress_enabled()))
    if not library.clips and not library.errors:
        raise AnalysisError(f"no BVH files under {', '.join(args.folders)} (nor in any subfolder or linked "
                            "folder): the motion library is empty")
    files = []
    for clip in library.clips:
        intensity = clip.analysis.intensity
        files.append({
            "path": clip.path, "frames": clip.source_frames, "fps": round(clip.source_fps, 3),
            "duration": round(clip.source_frames / clip.source_fps, 3), "joints": clip.motion.num_joints,
            "skeleton": clip.family, "keyframes": int(len(clip.analysis.keyframes)),
            "intensity_min": round(float(intensity.min()), 4) if len(intensity) else None,
            "intensity_max": round(float(intensity.max()), 4) if len(intensity) else None,
            "cached": clip.from_cache})
    families = {name: {"files": len(c), "seconds": round(sum(x.motion.duration for x in c), 2)}
                for name, c in library.families.items()}
    errors = [e.as_dict() for e in library.errors]
    if args.json:
        print(json.dumps({"ok": not errors, "files": files, "errors": errors, "families": families,
                          "library_seconds": round(library.seconds, 3)}))
    else:
        for f in files:
            span = "-" if f["intensity_min"] is None else f"{f['intensity_min']:.2f}..{f['intensity_max']:.2f}"
            print(f"{f['path']}: {f['frames']} frames at {f['fps']:.4g} fps ({f['duration']:.1f} s), "
                  f"{f['joints']} joints, {f['skeleton']}, intensity {span} rad/s")
        for e in errors:
            print(f"error: {e['error']}" + ("" if e["where"] in e["error"] else f" (at {e['where']})"))
        for name, info in families.items():
            print(f"family {name}: {info['files']} files, {info['seconds'] / 60:.1f} min")
    return 1 if errors else 0


def _cmd_music(args: Any) -> int:
    from .music_analysis import analyse_music

    given = _given_beats(args)
    music = analyse_music(args.song, progress=_stage_bar("music analysis", _progress_enabled()), given_beats=given)
    info = music.to_dict()
    for warning in music.warnings:
        print(f"warning: {warning}", file=sys.stderr)
    # the pieces `db` will cut the phrases into (at the default cap; a library of shorter clips cuts more)
    cap = BuildSettings.max_segment_seconds
    pieces, piece_energy = split_long_segments(music.segments, music.segment_energy, music.bars, music.beats, cap)
    info["db_segments"] = [{"start": round(float(a), 4), "end": round(float(b), 4), "energy": round(float(e), 4)}
                           for (a, b), e in zip(pieces, piece_energy)]
    if args.json:
        print(json.dumps(dict(info, ok=True)))
    else:
        print(f"{args.song}: {music.duration:.1f} s, {music.tempo:.1f} BPM, {music.meter}/4, "
              f"{len(music.beats)} beats ({music.beats_source}), {len(music.segments)} phrases, cut into "
              f"{len(pieces)} segments of at most {cap:g} s as `dancebox-build db` will (more where the "
              f"library's clips are shorter)")
        print("  excitement: 0 = this song's calmest phrase, 1 = its liveliest (relative within the song, not loudness)")
        for (start, end), energy in zip(pieces, piece_energy):
            print(f"  {start:7.2f} - {end:7.2f} s  excitement {energy:.2f}{_excitement_word(energy)}")
    return 0


def _excitement_word(energy: float) -> str:
    """A word for the ends of the relative scale, so that 0.00 does not read as silence."""
    if energy <= 0.05:
        return " (calmest)"
    if energy >= 0.95:
        return " (liveliest)"
    return ""


FALLBACKS_HELP = ("Fallbacks: a candidate whose end joins no candidate of the next segment under "
                  "--transition-threshold keeps its nearest one anyway, so the dance can always go on; "
                  "those joins are the fallbacks. The engine avoids them while better ones exist; many of "
                  "them mean a small or uniform library, and a higher --transition-threshold (or more "
                  "clips) gives the engine smoother choices.")


def check_output_path(out: str | os.PathLike, option: str = "--out") -> None:
    """Refuse, before any work, an output whose folder is missing or not writable, or that is a folder."""
    path = Path(out)
    folder = path.parent if str(path.parent) else Path(".")
    if path.is_dir():
        raise AnalysisError(f"{option} {out}: is a folder; give a file name, e.g. {path / 'song.dbx'}")
    if not folder.is_dir():
        raise AnalysisError(f"{option} {out}: the folder {folder} does not exist; create it first "
                            f"(mkdir -p {folder})")
    if not os.access(folder, os.W_OK):
        raise AnalysisError(f"{option} {out}: cannot write into {folder} (permission denied)")


def _cmd_db(args: Any) -> int:
    check_output_path(args.out)
    settings = BuildSettings(
        motion=MotionSettings(fps=args.fps),
        candidates=replace(CandidateSettings(), threshold=args.threshold, max_per_segment=args.max_candidates),
        connectivity=replace(ConnectivitySettings(), threshold=args.transition_threshold),
        max_segment_seconds=args.max_segment_seconds)
    if settings.max_segment_seconds < 2.0:
        raise AnalysisError(f"--max-segment-seconds must be at least 2, got {settings.max_segment_seconds}")
    given = _given_beats(args)  # a bad beat file fails before the library is read
    result = build_database(args.music, args.library, args.out, settings, skeleton=args.skeleton, jobs=args.jobs,
                            use_cache=not args.no_cache, report_dir=args.report, report_clip=args.report_clip,
                            progress=_progress_enabled(), given_beats=given)
    s = result.summary
    if args.json:
        print(json.dumps(s))
    else:
        print(f"{s['out']}: {s['music_segments']} segments (the song's {s['music_phrases']} phrases cut to at most "
              f"{s['segment_cap_seconds']:g} s), {s['candidates_per_segment_mean']:.0f} candidates per "
              f"segment, {s['transitions']} transitions ({s['transition_fallbacks']} fallbacks), "
              f"{s['pool_frames']} frames, {s['timings']['total']:.1f} s")
        for name, mix in s["skeleton_mix"].items():
            how = f"retargeted onto {s['skeleton']}" if mix["retargeted"] else "the database's skeleton"
            print(f"  {name}: {mix['clips']} clips, {mix['seconds'] / 60:.1f} min, {mix['candidates']} candidates, {how}")
        if s["transition_fallbacks"]:
            share = s["transition_fallbacks"] / max(s["transitions"], 1)
            print(f"  {s['transition_fallbacks']} fallbacks ({100 * share:.1f}% of the transitions): candidates "
                  f"with no join under --transition-threshold {args.transition_threshold:g} keep their nearest "
                  f"one, so the dance can always go on (see dancebox-build db --help)")
        for error in result.summary["library_errors"]:
            print(f"warning: skipped {error['path']}: {error['error']}", file=sys.stderr)
    for warning in result.summary["music_warnings"]:
        print(f"warning: {warning}", file=sys.stderr)
    return 0
