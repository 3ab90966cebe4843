"""``dancebox render``: the engine on a virtual clock, as fast as it goes, to BVH (and MP4).

The same :class:`DanceEngine` as ``dancebox run``; only the clock differs. The sensor stream is a
recorded take (``replay://take.jsonl``) decoded up front and fed to the engine in song time, so a
render of one take is reproducible to the bit.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..errors import ConfigError, DanceboxError

_STATUS_EVERY_S = 0.5
# Video frames between two looks at the drawing jobs while the engine dances (a look costs a few
# microseconds; a free job waits at most this long for its next piece).
_POLL_EVERY = 10
# ultrafast at x264's default quality (CRF 23): about half superfast's encoding CPU per frame, for
# files of about 1.3 MB per 10 s at 640x360 (bench/bench_video.py).
VIDEO_PRESET, VIDEO_CRF = "ultrafast", 23
X264_PRESETS = ("ultrafast", "superfast", "veryfast", "faster", "fast", "medium", "slow")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``render`` to the ``dancebox`` command line."""
    p = subparsers.add_parser(
        "render", help="dance a song offline (virtual clock) to BVH, optionally MP4",
        description="Run the dance engine on a virtual clock and write the dance as BVH on the "
                    "database's skeleton.")
    p.add_argument("--db", required=True, help="the song database (.dbx)")
    p.add_argument("--sensor", default="none",
                   help="replay://take.jsonl (a recorded take) or none (a constant-intensity user)")
    p.add_argument("--out", required=True, help="BVH file to write")
    p.add_argument("--log", help="write one JSON line per engine decision to this file")
    p.add_argument("--video", help="also render an MP4 (offscreen GL + ffmpeg)")
    p.add_argument("--audio", help="song audio muxed into --video (default: the song the database was built "
                                   "from, found where it was built or beside the database)")
    p.add_argument("--fps", type=float, default=60.0, help="frames per second of the BVH (default 60)")
    p.add_argument("--video-fps", type=float, default=30.0,
                   help="frames per second of the video, at most --fps (default 30: twice as fast to render as 60)")
    p.add_argument("--seconds", type=float, help="render this long (default: the whole song)")
    p.add_argument("--start", type=float, default=0.0, help="song second to start at")
    p.add_argument("--sensor-offset", type=float, default=0.0,
                   help="song second at which the take's first sample plays (default 0)")
    p.add_argument("--seed", type=int, default=0, help="tie-breaking seed (default 0)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override an engine setting, e.g. --set switch_at=segment (repeatable)")
    p.add_argument("--size", default="640x360",
                   help="video frame size WxH (default 640x360; 960x540 or 1280x720 take 2-3x longer)")
    p.add_argument("--x264-preset", default=VIDEO_PRESET, choices=X264_PRESETS,
                   help=f"x264 speed preset of --video (default {VIDEO_PRESET}: the fastest; superfast or veryfast make "
                        "files 1.5-3x smaller and take 1.5-2x the encoding time)")
    p.add_argument("--video-jobs", type=int, default=None, metavar="N",
                   help="draw and encode --video in N parallel processes, each a contiguous piece of the "
                        "frames (default: one per usable core)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.add_argument("--json", action="store_true", help="print a JSON summary")
    p.set_defaults(handler=run_render)


def parse_overrides(pairs: list[str]) -> dict:
    """``KEY=VALUE`` strings to typed engine settings (numbers as numbers, words as words)."""
    values, problems = {}, []
    for pair in pairs:
        key, sep, text = pair.partition("=")
        if not sep or not key:
            problems.append(f"--set {pair!r}: expected KEY=VALUE")
            continue
        try:
            values[key.strip()] = json.loads(text)
        except ValueError:
            values[key.strip()] = text
    if problems:
        raise ConfigError(problems)
    return values


def run_render(args: argparse.Namespace) -> int:
    from ..database import SongDatabase
    from . import DanceEngine, EngineSettings

    if not args.fps > 0 or args.fps > 1000:
        raise ConfigError(f"--fps: expected a number in (0, 1000], got {args.fps}")
    for option, value in (("--out", args.out), ("--video", args.video), ("--log", args.log)):
        check_output_folder(option, value)
    settings = EngineSettings.from_mapping(parse_overrides(args.set), where="--set")
    db = SongDatabase.load(args.db)
    samples = load_sensor(args.sensor, args.sensor_offset)
    engine = DanceEngine(db, settings=settings, seed=args.seed)
    engine.set_sensor_present(samples is not None)
    duration = song_duration(db)
    seconds = args.seconds if args.seconds is not None else duration - args.start
    if not seconds > 0:
        raise ConfigError(f"--seconds/--start: nothing to render ({seconds:.3f} s from {args.start} s)")
    count = int(np.floor(seconds * args.fps)) + 1
    warn_short_take(samples, args.start, seconds)
    plan = plan_video(args, db) if args.video else None
    quiet = args.json or args.no_progress
    began, cpu_began = time.perf_counter(), time.process_time()
    video = _VideoOut(db, dancer_height(db), plan.settings.fps, args.start) if plan else None
    with _video_jobs(args.video, plan, video.count(args.start, args.fps, count) if video else 0) as jobs:
        if jobs is not None:
            video.jobs = jobs  # handed pieces of the dance as it goes
        with _progress_bar(count, args.fps, "dancebox render: dance" if plan else "dancebox render", quiet) as bar:
            result = render_frames(engine, samples, args.start, args.fps, count, video=video, progress=bar)
        dance_wall, dance_cpu = time.perf_counter() - began, time.process_time() - cpu_began
        if jobs is not None:
            with _progress_bar(video.frames.count, plan.settings.fps, "dancebox render: video", quiet) as bar:
                jobs.encode(video.frames, audio=plan.audio, audio_offset=args.start, progress=bar)
    wall = time.perf_counter() - began
    motion = replace(db.skeleton(result["rotations"], result["root"]), frame_time=1.0 / args.fps)
    from ..motion import save_bvh

    save_bvh(motion, args.out)
    identity = render_identity(db, args)
    write_identity(args.out, identity)
    if args.log:
        if result["decisions"]:  # eval re-measures the user with the same settings, on the same database
            result["decisions"][0] = dict(result["decisions"][0], settings=settings.as_dict(), rendered=identity)
        write_log(args.log, result["decisions"])
    summary = {
        "ok": True, "out": args.out, "log": args.log, "video": args.video, "frames": count,
        "seconds": round(seconds, 3), "fps": args.fps, "decisions": len(result["decisions"]),
        "sensor": args.sensor, "samples": 0 if samples is None else len(samples),
        "wall_seconds": round(wall, 3),
        # The dance alone (before the video is drawn): the part of the render that runs on one core.
        "dance_wall_seconds": round(dance_wall, 3), "dance_cpu_seconds": round(dance_cpu, 3),
        "realtime_factor": round(seconds / max(wall, 1e-9), 1),
        "video_frames": video.frames.count if video is not None else 0,
        "video_jobs": plan.jobs if plan is not None else 0,
        "frame_ms_p50": round(float(np.percentile(result["frame_ms"], 50)), 4),
        "frame_ms_p99": round(float(np.percentile(result["frame_ms"], 99)), 4),
        "decision_ms_p99": round(float(np.percentile(result["decision_ms"], 99)), 4)
        if len(result["decision_ms"]) else None,
    }
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"{args.out}: {count} frames ({seconds:.1f} s at {args.fps:g} fps), "
              f"{summary['decisions']} decisions, {summary['realtime_factor']}x real time")
    return 0


def check_output_folder(option: str, value: str | None) -> None:
    """Refuse, before the render, an output file whose folder does not exist."""
    if not value:
        return
    folder = Path(value).parent
    if Path(value).is_dir():
        raise ConfigError(f"{option} {value}: is a folder; give a file name")
    if not folder.is_dir():
        raise ConfigError(f"{option} {value}: the folder {folder} does not exist; create it first (mkdir -p {folder})")


def load_sensor(source: str, offset: float = 0.0) -> np.ndarray | None:
    """Samples ``(N, 4)`` of a recorded take shifted to song time, or None for ``none``."""
    if source in ("none", "", None):
        return None
    if not source.startswith("replay://"):
        raise ConfigError(f"--sensor {source!r}: a render needs a recorded take (replay://take.jsonl) "
                          "or none; live sensors belong to 'dancebox run'")
    from ..sensors import take_samples

    samples = np.array(take_samples(source), dtype=np.float64).reshape(-1, 4)
    if len(samples) == 0:
        raise DanceboxError(f"--sensor {source}: the take holds no accelerometer samples")
    samples[:, 0] += offset
    return samples[np.argsort(samples[:, 0], kind="stable")]


def song_duration(db) -> float:
    duration = db.header.get("song", {}).get("duration")
    end = float(db.segments[-1, 1])
    return float(duration) if duration else end


def warn_short_take(samples: np.ndarray | None, start: float, seconds: float) -> None:
    """Say so when the take ends before the render does: the rest dances at the neutral intensity."""
    if samples is None:
        return
    end = start + seconds
    last = float(samples[-1, 0])
    if last < end - 1.0:
        from .settings import EngineSettings

        print(f"dancebox render: the take ends at {last:.1f} s of the song, the render at {end:.1f} s; "
              f"after that the dance follows no visitor (the neutral intensity "
              f"{EngineSettings().neutral_intensity:g}, as when the remote is put down); record a longer take, "
              f"or start it later with --sensor-offset", file=sys.stderr)


class _Progress:
    """One line on stderr, rewritten in place: share done, frames, x real time and time left.

    (tqdm is the workstation's; the box's own commands draw this line themselves.)
    """

    def __init__(self, total: int, fps: float, label: str, stream=None):
        self.total, self.fps, self.label = total, fps, label
        self.stream = stream or sys.stderr
        self.done = 0
        self.began = self.shown = time.perf_counter()
        # The rate is timed from the first frames done on, not from the start: opening the
        # display and the encoder take seconds, and counted in they made the first estimate of the
        # time left many times too long.
        self._since: tuple[float, int] | None = None

    def update(self, count: int) -> None:
        self.done = min(self.done + count, self.total)
        now = time.perf_counter()
        if self._since is None:
            self._since = (now, self.done)
        if now - self.shown < 0.5 and self.done < self.total:
            return
        self.shown = now
        t0, done0 = self._since
        wall, frames = now - t0, self.done - done0
        rate = frames / wall if wall > 0 and frames > 0 else None
        speed = f"{rate / self.fps:.1f}x real time" if rate else "timing..."
        left = f"{(self.total - self.done) / rate:4.0f} s left" if rate else ""
        width = 30
        filled = int(width * self.done / max(self.total, 1))
        self.stream.write(f"\r{self.label} [{'#' * filled}{'.' * (width - filled)}] "
                          f"{100 * self.done / max(self.total, 1):3.0f}%  {self.done}/{self.total} frames  "
                          f"{speed}  {left} ")
        self.stream.flush()

    def close(self) -> None:
        self.stream.write("\r" + " " * 100 + "\r")
        self.stream.flush()

    def __enter__(self) -> "_Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _progress_bar(count: int, fps: float, label: str, quiet: bool):
    """A progress line over ``count`` frames on stderr when stderr is a terminal; ``with`` it, it
    gives the bar (None when not shown) and clears the line at the end."""
    if quiet or not sys.stderr.isatty():
        return contextlib.nullcontext()
    return _Progress(count, fps, label)


def render_frames(engine, samples: np.ndarray | None, start: float, fps: float, count: int,
                  video=None, progress=None) -> dict:
    """Run ``engine`` for ``count`` frames from ``start``; returns poses, decisions and timings.

    ``video`` (a :class:`_VideoOut`) is offered each frame and keeps those its own frame rate
    needs; ``progress`` (an object with ``update(frames)``) is advanced as frames are done.
    Besides the poses it keeps per frame the user's meter ``meter (count,)`` and whether the
    engine made a decision in it, ``decided (count,) bool`` (benches time the two apart).
    """
    joints = len(engine.db.parents)
    rotations = np.empty((count, joints, 4))
    roots = np.empty((count, 3))
    frame_ms = np.empty(count)
    meter = np.empty(count)
    decided = np.zeros(count, dtype=bool)
    decision_ms: list[float] = []
    decisions: list[dict] = []
    engine.on_decision = decisions.append
    fed = 0
    began = time.perf_counter()
    for k in range(count):
        t = start + k / fps
        if samples is not None:
            upto = int(np.searchsorted(samples[:, 0], t, side="right"))
            if upto > fed:
                engine.push_samples(samples[fed:upto])
                fed = upto
        seen = len(decisions)
        tick = time.perf_counter()
        frame = engine.frame(t)
        frame_ms[k] = (time.perf_counter() - tick) * 1e3
        if len(decisions) > seen:
            decided[k] = True
            decision_ms.append(engine.last_decision_seconds * 1e3)
        meter[k] = frame.user_intensity
        rotations[k] = frame.rotations
        roots[k] = frame.root
        if video is not None:
            video.offer(frame)
        if progress is not None and k % 30 == 29:
            progress.update(30)
    engine.on_decision = None
    return {"rotations": rotations, "root": roots, "decisions": decisions, "frame_ms": frame_ms,
            "decision_ms": np.array(decision_ms), "meter": meter, "decided": decided,
            "wall": time.perf_counter() - began}


def render_identity(db, args: argparse.Namespace) -> dict:
    """What a render was made from: the database file and song (checksums), and where it started."""
    song = db.header.get("song", {})
    return {"db": os.path.abspath(args.db), "db_sha256": db.sha256, "song": song.get("name"),
            "song_sha256": song.get("sha256"), "start": args.start, "fps": args.fps}


def identity_path(dance: str | os.PathLike) -> Path:
    """The file beside a rendered BVH that records its identity: ``dance.bvh`` -> ``dance.render.json``."""
    return Path(dance).with_suffix(".render.json")


def write_identity(dance: str | os.PathLike, identity: dict) -> None:
    # Beside the BVH (a BVH has no place for it): eval reads it to refuse scoring against another database.
    with open(identity_path(dance), "w", encoding="utf-8") as handle:
        json.dump(identity, handle)
        handle.write("\n")


def write_log(path: str | os.PathLike, decisions: list[dict]) -> None:
    with open(path, "w", encoding="utf-8") as handle:
        for record in decisions:
            handle.write(json.dumps(record) + "\n")


def song_audio(given: str | None, database: str, song: dict) -> str | None:
    """The audio muxed into the video: ``--audio``, else the song the database was built from.

    Looked for where the build read it (the header's ``song.path``), then beside the database
    (where ``dancebox-deploy`` puts it). Not found: the video is silent, and the warning says
    where it looked and how to give the file.
    """
    if given:
        if not Path(given).is_file():
            raise ConfigError(f"--audio {given}: no such file")
        return given
    from ..audio import find_song_file
    from ..errors import AudioError

    built_from = song.get("path")
    if built_from and Path(built_from).is_file():
        return str(built_from)
    try:
        return find_song_file(database, song)
    except AudioError as exc:
        where = f"{built_from}, where the database was built, nor " if built_from else ""
        name = song.get("name") or "the song"
        print(f"dancebox render: the video will be silent: {name} is neither at {where}beside the database "
              f"({exc}); give the song with --audio PATH", file=sys.stderr)
        return None


class _VideoOut:
    """Offered every PoseFrame, keeps what the video's frames need of those its frame rate takes.

    A frame is taken once the video's clock has reached it (`_due`).
    With ``jobs`` (a :class:`~appliance.display.video_jobs.VideoJobs`) set, free jobs are handed the
    pieces the frames kept so far complete, so the video is drawn in parallel as the engine dances.
    """

    def __init__(self, db, figure_height: float, fps: float, start: float):
        from ..display.video_jobs import VideoFrames
        from .facing import side_joints

        self.frames = VideoFrames(db.parents, db.joint_names, figure_height)
        self.jobs = None  # VideoJobs to hand pieces to as the frames come
        self.song = db.header.get("song", {}).get("name", "")
        self.period = 1.0 / fps
        self.next_t = start
        # The dancer's facing goes with each frame: the camera turns gently after it.
        self.sides = side_joints(db.skeleton())

    def offer(self, frame) -> None:
        """Keep ``frame`` if the video's clock has reached it."""
        if not _due(frame.t, self.next_t):
            return
        status = f"{self.song}  t={frame.t:6.2f}s  {frame.clip}  d={frame.d:.2f}"
        self.frames.add(frame.positions, frame.t, status, frame.user_intensity, frame.motion_intensity,
                        self._facing(frame.positions))
        self.next_t += self.period
        if self.jobs is not None and self.frames.count % _POLL_EVERY == 0:
            self.jobs.poll(self.frames)

    def count(self, start: float, fps: float, frames: int) -> int:
        """The video frames `offer` will keep of ``frames`` engine frames at ``fps`` from ``start``
        (the same clock, run ahead: the jobs' pieces are cut before the dance)."""
        kept, next_t = 0, self.next_t
        for k in range(frames):
            if _due(start + k / fps, next_t):
                kept += 1
                next_t += self.period
        return kept

    def _facing(self, positions: np.ndarray) -> float | None:
        if self.sides is None:
            return None
        from .facing import facing_yaw

        return float(facing_yaw(positions, *self.sides))


def _due(t: float, next_t: float) -> bool:
    """Whether an engine frame at song second ``t`` is the video's next frame, due at ``next_t``
    (taken up to a microsecond early: the engine's ``k / fps`` clock rounds)."""
    return t + 1e-6 >= next_t


def _video_jobs(path: str | None, plan: "VideoPlan | None", frames: int):
    """The drawing jobs of ``--video`` for ``frames`` video frames, started now so they draw
    while the engine dances (a context manager that gives None without video)."""
    if plan is None:
        return contextlib.nullcontext()
    from ..display.video_jobs import VideoJobs

    return VideoJobs(path, plan.settings, plan.jobs, frames)


class VideoPlan:
    """What ``--video`` asks for, checked before the dance is rendered: encoder settings
    (a VideoSettings), the number of jobs and the audio to mux in."""

    def __init__(self, settings, jobs: int, audio: str | None):
        self.settings, self.jobs, self.audio = settings, jobs, audio


def plan_video(args: argparse.Namespace, db) -> VideoPlan:
    """Check the video options (and that ffmpeg is there) before the render, which may take minutes.

    An EGL display is opened only by the jobs, which start with the dance: that error comes
    during the dance, with the same message.
    """
    from ..display.video import find_ffmpeg
    from ..display.video_jobs import VideoSettings, usable_cores

    try:
        width, height = (int(v) for v in args.size.lower().split("x"))
    except ValueError:
        raise ConfigError(f"--size {args.size!r}: expected WIDTHxHEIGHT, e.g. 960x540") from None
    if not (16 <= width <= 8192 and 16 <= height <= 8192):
        raise ConfigError(f"--size {args.size}: expected 16..8192 pixels per side")
    if width % 2 or height % 2:
        raise ConfigError(f"--size {args.size}: both sides must be even for H.264 (yuv420p)")
    video_fps = float(args.video_fps)
    if not 0 < video_fps <= args.fps:
        raise ConfigError(f"--video-fps: expected a number in (0, --fps = {args.fps:g}], got {video_fps:g}")
    jobs = usable_cores() if args.video_jobs is None else args.video_jobs
    if jobs < 1:
        raise ConfigError(f"--video-jobs: expected at least 1, got {jobs}")
    find_ffmpeg()
    audio = song_audio(args.audio, args.db, db.header.get("song", {}))
    return VideoPlan(VideoSettings(width, height, video_fps, args.x264_preset, VIDEO_CRF), jobs, audio)


def dancer_height(db) -> float:
    """The figure height the video frames the dancer by: the build's, else measured on the skeleton."""
    height = float(db.header.get("skeleton", {}).get("figure_height") or 0.0)
    if height > 0:
        return height
    from ..motion import figure_height

    return figure_height(db.skeleton())
