"""The video of ``dancebox render --video``, drawn and encoded in pieces by parallel worker processes.

One process drawing in llvmpipe, reading back and feeding one ffmpeg keeps two cores only partly
busy: each step waits on the one before. So the engine dances the whole render without drawing and
keeps, per video frame, what the display needs (:class:`VideoFrames`: joint positions, status line,
meters, time, facing: small arrays), and drawing jobs (:class:`VideoJobs`), started with the dance,
draw it: each is this module run as a program with its own offscreen display, handed contiguous
pieces of the frames one after another, each piece encoded by its own ffmpeg to a video-only
segment, as soon as the dance has reached the piece's end. The segments are joined by stream copy
and the song muxed in (:func:`~appliance.display.video.join_segments`).

The camera follows the dancer with a lag and the tracked floor rises slowly, so a frame depends on
the frames before it: a job passes the frames between its last piece and its next one through
``Display.advance`` (no drawing, microseconds a frame) and so draws exactly what one serial render
would draw.

Jobs are fresh interpreters rather than forks (the parent may hold GL or numba threads) and the
frames reach them in ``.npz`` files (arrays only, no pickle). A job says ``ready`` on stdout when it
can take a piece (a JSON line on its stdin), ``drawn N`` as it writes frames and, on a DanceboxError,
one ``error {json}`` line that the parent raises again as the same error.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import queue
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

import numpy as np

from .. import errors
from ..errors import DanceboxError
from .scene import Scene

# Frames a job draws between two progress lines: a line costs a write, and the bar redraws twice a second.
_REPORT_EVERY = 10
# Seconds a job is given to stop its ffmpeg when asked to stop, before it is killed (which would
# leave that ffmpeg running on its own).
_STOP_WAIT_S = 10.0


def usable_cores() -> int:
    """Cores this process may run on (its CPU affinity, e.g. under taskset or a container's cpuset); at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


class VideoFrames:
    """What the display needs of each video frame, collected while the engine dances (phase one).

    Attributes
    ----------
    positions : list of np.ndarray [shape=(J, 3), dtype=float32]
        World joint positions per video frame (float32: what the renderer draws from).
    time, user, motion : list of float
        Song second and the two meters per frame.
    facing : list of float or None
        The dancer's heading per frame (radians about Y), or None.
    status : list of str
        The status line per frame.
    parents : np.ndarray [shape=(J,), dtype=int64]
    joint_names : tuple of str or None
    figure_height : float
    """

    def __init__(self, parents, joint_names, figure_height: float):
        self.parents = np.asarray(parents, dtype=np.int64)
        self.joint_names = tuple(joint_names) if joint_names is not None else None
        self.figure_height = float(figure_height)
        self.positions: list = []
        self.time: list = []
        self.user: list = []
        self.motion: list = []
        self.facing: list = []
        self.status: list = []

    @property
    def count(self) -> int:
        return len(self.time)

    def add(self, positions: np.ndarray, time: float, status: str, user: float, motion: float,
            facing: float | None) -> None:
        """Append a frame: ``positions`` np.ndarray [shape=(J, 3)], the rest as in `Scene`."""
        self.positions.append(np.asarray(positions, dtype=np.float32))
        self.time.append(float(time))
        self.status.append(str(status))
        self.user.append(float(user))
        self.motion.append(float(motion))
        self.facing.append(None if facing is None else float(facing))

    def scene(self, k: int) -> Scene:
        """The :class:`Scene` of frame ``k``."""
        return Scene(positions=self.positions[k], parents=self.parents, figure_height=self.figure_height,
                     status=self.status[k], user_intensity=self.user[k], motion_intensity=self.motion[k],
                     joint_names=self.joint_names, time=self.time[k], facing=self.facing[k])

    def save(self, path: str | os.PathLike, first: int = 0, stop: int | None = None) -> None:
        """Write frames ``first:stop`` to an ``.npz`` file (arrays only: no pickle) for a job."""
        joints = self.parents.shape[0]
        part = slice(first, stop)
        positions = self.positions[part]
        positions = np.stack(positions) if positions else np.zeros((0, joints, 3), np.float32)
        facing = np.array([np.nan if f is None else f for f in self.facing[part]], dtype=np.float64)
        np.savez(path, positions=positions, time=np.array(self.time[part], np.float64),
                 user=np.array(self.user[part], np.float64), motion=np.array(self.motion[part], np.float64),
                 facing=facing, status=np.array(self.status[part], dtype=str), parents=self.parents,
                 joint_names=np.array(self.joint_names or (), dtype=str),
                 has_names=np.array(self.joint_names is not None),
                 figure_height=np.array(self.figure_height))

    @classmethod
    def load(cls, path: str | os.PathLike) -> "VideoFrames":
        """Read frames written by `save`."""
        with np.load(path, allow_pickle=False) as data:
            names = tuple(str(n) for n in data["joint_names"]) if bool(data["has_names"]) else None
            frames = cls(data["parents"], names, float(data["figure_height"]))
            frames.positions = list(data["positions"])
            frames.time = [float(t) for t in data["time"]]
            frames.user = [float(v) for v in data["user"]]
            frames.motion = [float(v) for v in data["motion"]]
            frames.facing = [None if np.isnan(f) else float(f) for f in data["facing"]]
            frames.status = [str(s) for s in data["status"]]
        return frames


def draw_piece(frames: VideoFrames, first: int, stop: int, display, writer, progress=None) -> int:
    """Draw frames ``first:stop`` of ``frames`` into ``display`` and write them to ``writer``.

    The frames before ``first`` pass through ``display.advance`` so the camera and floor stand
    where a render from frame 0 would have them. With two framebuffers each frame is read back one
    frame late, once the next is drawn: llvmpipe's threads rasterize a frame while Python builds
    the next, instead of Python waiting on every readback. Frames are read as GL holds them (RGBA,
    bottom row first) into one reused buffer; ffmpeg flips them and drops alpha. ``progress(n)`` is
    called with the frames written since its last call. Returns the frames written.
    """
    for k in range(first):
        display.advance(frames.scene(k))
    behind = getattr(display, "framebuffers", 1) == 2
    pixels, written, reported = None, 0, 0
    for k in range(first, stop):
        display.draw(frames.scene(k))
        if not behind:
            pixels = display.snapshot_rgba(pixels)
        elif k > first:
            pixels = display.previous_rgba(pixels)
        else:
            continue
        writer.write(pixels)
        written += 1
        if progress is not None and written - reported >= _REPORT_EVERY:
            progress(written - reported)
            reported = written
    if behind and stop > first:
        writer.write(display.snapshot_rgba(pixels))  # the last frame, still unread
        written += 1
    if progress is not None and written > reported:
        progress(written - reported)
    return written


def split(count: int, jobs: int) -> list[tuple[int, int]]:
    """``count`` frames in at most ``jobs`` contiguous, non-empty pieces of nearly equal length."""
    jobs = max(1, min(int(jobs), count))
    edges = [round(i * count / jobs) for i in range(jobs + 1)]
    return [(a, b) for a, b in zip(edges, edges[1:]) if b > a]


class VideoSettings:
    """How the jobs draw and encode: frame size, frame rate and x264 options.

    Parameters
    ----------
    width, height : int
    fps : float
        Video frames per second.
    preset : str
        x264 speed preset.
    quality : int
        x264 CRF.
    """

    def __init__(self, width: int, height: int, fps: float, preset: str, quality: int):
        self.width, self.height, self.fps = int(width), int(height), float(fps)
        self.preset, self.quality = preset, int(quality)

    def argv(self) -> list[str]:
        return ["--size", f"{self.width}x{self.height}", "--fps", repr(self.fps), "--preset", self.preset,
                "--crf", str(self.quality)]


class VideoJobs:
    """The drawing jobs of one video: started before the dance, handed pieces of it as it goes.

    Each job starts at once and opens its display (seconds of start-up, spent while the engine
    dances). The video's frames are cut into pieces of about `PIECE_S` seconds, at least two per
    job, handed out in order to whichever job is free as soon as the dance has reached the piece's
    end (`poll`, called while the engine dances, then `encode`): a job that starts early or runs on
    a less busy core simply draws more pieces, so the jobs end together. Each piece becomes one
    video-only segment; `encode` joins them into ``path``. Used as a context manager: leaving it
    stops any job still running and removes the hidden temporary folder beside ``path`` that holds
    the frames files and the segments (as large as the video), whether the render succeeded,
    failed or was interrupted.

    Parameters
    ----------
    path : str or PathLike
        The MP4 to write.
    settings : VideoSettings
    jobs : int
        Processes to start.
    count : int
        Video frames the dance will give; pieces beyond what it gives in the end are cut to it.
    """

    # Seconds of video per piece: each costs an ffmpeg start (~50 ms) and a key frame, and the
    # last piece to end is at most this long, while the other jobs have run out of work.
    PIECE_S = 10.0

    def __init__(self, path: str | os.PathLike, settings: VideoSettings, jobs: int, count: int):
        self.path, self.settings = path, settings
        jobs = max(1, int(jobs))
        pieces = max(2 * jobs, math.ceil(count / (self.PIECE_S * settings.fps)))
        self.pieces = split(count, pieces)
        self._next = 0  # the next piece to hand out
        self._written = 0
        self._idle: list[int] = []    # jobs waiting for the dance to reach the next piece
        self._ended: set[int] = set()
        self.folder = Path(tempfile.mkdtemp(prefix=".dancebox-video-", dir=Path(path).resolve().parent))
        self._events: queue.Queue = queue.Queue()
        self._jobs: list[_Job] = []
        try:
            env = _job_environment(jobs)
            for i in range(jobs):
                argv = [sys.executable, "-m", __name__, *settings.argv()]
                self._jobs.append(_Job(i, argv, env, tempfile.TemporaryFile(dir=self.folder), self._events))
        except BaseException:
            self.close()
            raise

    def poll(self, frames: VideoFrames, progress=None) -> None:
        """Take the jobs' news without waiting, and hand free jobs the pieces ``frames`` holds by now."""
        while True:
            try:
                event = self._events.get_nowait()
            except queue.Empty:
                break
            self._handle(event, frames, progress, final=False)
        self._offer_idle(frames, final=False)

    def encode(self, frames: VideoFrames, audio: str | None = None, audio_offset: float = 0.0,
               progress=None) -> int:
        """Draw and encode the rest of ``frames`` (the whole dance), join the pieces (with ``audio``
        from ``audio_offset`` on, as `VideoWriter` takes them); returns the frames written.

        ``progress`` (an object with ``update(frames)``) is advanced as the jobs write frames.

        Raises
        ------
        DanceboxError
            The first job's failure as a serial render would have raised it (DisplayError: no EGL,
            ffmpeg failed), or the join's.
        """
        from .video import join_segments

        self._trim(frames.count)
        if progress is not None and self._written:
            progress.update(self._written)  # drawn while the engine danced
        self._offer_idle(frames, final=True)
        while len(self._ended) < len(self._jobs):
            self._handle(self._events.get(), frames, progress, final=True)
        segments = [self.folder / f"segment{i:03d}.mp4" for i in range(len(self.pieces))]
        join_segments(segments, self.path, audio=audio, audio_offset=audio_offset,
                      duration=self._written / self.settings.fps)
        return self._written

    def _trim(self, count: int) -> None:
        """Make the pieces not handed out yet end at ``count``, the frames the dance gave."""
        handed, rest = self.pieces[:self._next], self.pieces[self._next:]
        start = handed[-1][1] if handed else 0
        if rest and rest[-1][1] != count:
            self.pieces = handed + [(start + a, start + b) for a, b in split(count - start, len(rest))]

    def _handle(self, event: tuple[int, str, int], frames: VideoFrames, progress, final: bool) -> None:
        index, word, value = event
        job = self._jobs[index]
        if word == "drawn":
            self._written += value
            if progress is not None:
                progress.update(value)
        elif word == "ready":
            self._hand_out(index, frames, final)
        elif word == "exit":
            self._ended.add(index)
            if value in (130, -signal.SIGINT):
                # Ctrl-C reaches the whole terminal's group: a job may see it (and end) before this
                # process does. The render was interrupted, not broken.
                raise KeyboardInterrupt
            if value != 0:
                raise job.failure()  # the others are stopped on leaving: their work is lost anyway

    def _offer_idle(self, frames: VideoFrames, final: bool) -> None:
        waiting, self._idle = self._idle, []
        for index in waiting:
            self._hand_out(index, frames, final)

    def _hand_out(self, index: int, frames: VideoFrames, final: bool) -> None:
        """Give job ``index`` the next piece if the dance has reached its end; no pieces left: let it end."""
        job = self._jobs[index]
        if self._next == len(self.pieces):
            job.finish()
            return
        first, stop = self.pieces[self._next]
        if not final and frames.count < stop:
            self._idle.append(index)  # offered again by the next poll, or by encode
            return
        data = self.folder / f"frames{self._next:03d}.npz"
        # The job's camera stands where its last piece ended: it needs the frames from there on.
        frames.save(data, job.at, stop)
        job.assign(data, first - job.at, stop - job.at, self.folder / f"segment{self._next:03d}.mp4")
        job.at = stop
        self._next += 1

    def close(self) -> None:
        """Stop the jobs still running and remove the temporary folder."""
        try:
            for job in self._jobs:
                job.stop()
        finally:
            shutil.rmtree(self.folder, ignore_errors=True)

    def __enter__(self) -> "VideoJobs":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _job_environment(jobs: int) -> dict:
    env = dict(os.environ)
    # With several jobs the cores are kept busy by the jobs themselves: llvmpipe then rasterizes in
    # the job's own thread (0 rasterizer threads) rather than handing each frame to threads that
    # only contend with the other jobs. That took the least CPU: 22.2-22.3 CPU s for 60 s of song
    # against 22.7-25.9 with one thread and 23.9-24.1 with two (two rounds each, alternated, on
    # the shared 2-core machine; bench/bench_video.py compares them too). A caller's own setting is kept.
    if jobs > 1:
        env.setdefault("LP_NUM_THREADS", "0")
    return env


class _Job:
    """One worker process, with a thread that turns its stdout lines into events on a queue:
    ``(index, "ready", 0)`` when it can take a piece, ``(index, "drawn", n)``, ``(index, "exit", code)``."""

    def __init__(self, index: int, argv: list[str], env: dict, log, events: queue.Queue):
        self.index, self.log = index, log
        self.at = 0  # the frame its camera and floor stand at
        self.error: tuple[str, str] | None = None
        self.process = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=log,
                                        env=env, text=True)
        self._reader = threading.Thread(target=self._read, args=(events,), daemon=True)
        self._reader.start()

    def _read(self, events: queue.Queue) -> None:
        for line in self.process.stdout:
            word, _, rest = line.strip().partition(" ")
            if word == "drawn":
                events.put((self.index, "drawn", int(rest)))
            elif word == "ready":
                events.put((self.index, "ready", 0))
            elif word == "error":
                record = json.loads(rest)
                self.error = (record["type"], record["message"])
        events.put((self.index, "exit", self.process.wait()))

    def assign(self, frames: Path, first: int, stop: int, segment: Path) -> None:
        """Have the job draw frames ``first:stop`` of the file ``frames`` into ``segment``."""
        piece = {"frames": str(frames), "first": first, "stop": stop, "segment": str(segment)}
        try:
            self.process.stdin.write(json.dumps(piece) + "\n")
            self.process.stdin.flush()
        except (BrokenPipeError, OSError):
            pass  # the job has ended already: its exit says why

    def finish(self) -> None:
        """No more pieces: the job ends once its stdin is closed."""
        try:
            self.process.stdin.close()
        except (BrokenPipeError, OSError):
            pass

    def stop(self) -> None:
        """Stop the job if it still runs: asked first, so it stops its own ffmpeg, then killed."""
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=_STOP_WAIT_S)
            except subprocess.TimeoutExpired:
                self.process.kill()
        self.process.wait()
        self._reader.join(timeout=_STOP_WAIT_S)
        for stream in (self.process.stdin, self.process.stdout, self.log):
            try:
                stream.close()
            except (BrokenPipeError, OSError):
                pass

    def failure(self) -> DanceboxError:
        """The job's error as the serial render would have raised it, else its exit and last words."""
        self._reader.join(timeout=_STOP_WAIT_S)
        if self.error is not None:
            kind = getattr(errors, self.error[0], None)
            if not (isinstance(kind, type) and issubclass(kind, DanceboxError)):
                kind = DanceboxError
            return kind(self.error[1])
        from .video import last_words

        self.log.seek(0)
        said = last_words(self.log.read().decode(errors="replace"))
        return DanceboxError(f"video: drawing job {self.index + 1} stopped (exit {self.process.returncode}): {said}")


def _job_main(argv: list[str] | None = None) -> int:
    """A job: open a display, then draw each piece named on stdin (a JSON line) into its segment."""
    parser = argparse.ArgumentParser(prog="python -m appliance.display.video_jobs", description=_job_main.__doc__)
    parser.add_argument("--size", required=True)
    parser.add_argument("--fps", type=float, required=True)
    parser.add_argument("--preset", required=True)
    parser.add_argument("--crf", type=int, required=True)
    args = parser.parse_args(argv)
    # Ctrl-C reaches the jobs too, and the parent asks a job to stop with SIGTERM when another one
    # failed: either way the job stops drawing and kills its ffmpeg, once (a second signal must
    # not cut that short).
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, _interrupted)
    try:
        _draw_job(args)
    except DanceboxError as exc:
        print("error " + json.dumps({"type": type(exc).__name__, "message": str(exc)}), flush=True)
        return 2
    except KeyboardInterrupt:
        return 130
    return 0


def _interrupted(signum, frame) -> None:
    for other in (signal.SIGINT, signal.SIGTERM):
        signal.signal(other, signal.SIG_IGN)
    raise KeyboardInterrupt


def _draw_job(args: argparse.Namespace) -> None:
    try:
        from . import _gl

        _gl.batch_rendering()  # before PyOpenGL's first import
        from . import open_display
        from .video import VideoWriter
    except ImportError as exc:
        raise DanceboxError(f"--video: the display module is not available here ({exc})") from None
    width, height = (int(v) for v in args.size.split("x"))
    display = open_display("offscreen", width, height, framebuffers=2)
    try:
        print("ready", flush=True)
        for line in sys.stdin:
            piece = json.loads(line)
            with VideoWriter(piece["segment"], width, height, args.fps, rgba_bottom_up=True, preset=args.preset,
                             quality=args.crf) as writer:
                draw_piece(VideoFrames.load(piece["frames"]), piece["first"], piece["stop"], display, writer,
                           progress=lambda n: print(f"drawn {n}", flush=True))
            print("ready", flush=True)
    finally:
        display.close()


if __name__ == "__main__":
    sys.exit(_job_main())
