"""``dancebox render --video`` drawn in parallel pieces: the same frames as one job, joined, cleaned up."""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from appliance.cli import main as dancebox
from engine_fixtures import drifting_database
from fault_fixtures import write_wav

needs_ffmpeg = pytest.mark.skipif(shutil.which("ffmpeg") is None, reason="Debian's ffmpeg is not installed")
WIDTH, HEIGHT = 320, 180


@pytest.fixture(scope="module")
def db_path(tmp_path_factory):
    # A dancer whose heading drifts, so the camera turns after it and the tracked floor and target
    # move: state a piece drawn from the middle must take over from the frames before it.
    return drifting_database(tmp_path_factory.mktemp("video_jobs") / "drift.dbx")


def _frames(video) -> np.ndarray:
    raw = subprocess.run(["ffmpeg", "-v", "error", "-i", str(video), "-f", "rawvideo", "-pix_fmt", "rgb24", "-"],
                         capture_output=True, check=True).stdout
    return np.frombuffer(raw, np.uint8).reshape(-1, HEIGHT, WIDTH, 3)


def _probe(video) -> dict:
    probe = subprocess.run(["ffprobe", "-v", "error", "-count_frames", "-show_entries",
                            "stream=codec_type,nb_read_frames,duration:format=duration", "-of", "json", str(video)],
                           capture_output=True, text=True, check=True)
    return json.loads(probe.stdout)


def _collect(db_path, seconds: float = 6.0, fps: float = 30.0, video_fps: float = 30.0, start: float = 0.0):
    from appliance.database import SongDatabase
    from appliance.engine import DanceEngine
    from appliance.engine.render import _VideoOut, dancer_height, render_frames

    db = SongDatabase.load(db_path)
    engine = DanceEngine(db)
    engine.set_sensor_present(False)
    out = _VideoOut(db, dancer_height(db), video_fps, start)
    count = int(seconds * fps) + 1
    expected = out.count(start, fps, count)
    render_frames(engine, None, start, fps, count, video=out)
    # The jobs' pieces are cut before the dance, on this count.
    assert out.frames.count == expected
    return out.frames


class _Pixels:
    def __init__(self):
        self.frames = []

    def write(self, pixels):
        self.frames.append(pixels.copy())


def _draw(frames, first: int, stop: int) -> tuple[np.ndarray, float]:
    from appliance.display import open_display
    from appliance.display.video_jobs import draw_piece

    sink = _Pixels()
    with open_display("offscreen", WIDTH, HEIGHT, framebuffers=2) as display:
        assert draw_piece(frames, first, stop, display, sink) == stop - first
        azimuth = display._renderer.azimuth
    return np.stack(sink.frames), azimuth


def test_a_piece_drawn_from_the_middle_is_what_the_whole_render_draws_there(db_path):
    from appliance.display.video_jobs import VideoFrames

    frames = _collect(db_path)
    whole, turned = _draw(frames, 0, frames.count)
    split = frames.count // 2
    piece, azimuth = _draw(frames, split, frames.count)
    assert np.array_equal(piece, whole[split:])        # the very same pixels, the last frame too
    assert azimuth == turned
    # The state carried over matters: the same frames drawn from a fresh camera and floor differ.
    fresh = VideoFrames(frames.parents, frames.joint_names, frames.figure_height)
    for k in range(split, frames.count):
        fresh.add(frames.positions[k], frames.time[k], frames.status[k], frames.user[k], frames.motion[k],
                  frames.facing[k])
    unlinked, _ = _draw(fresh, 0, fresh.count)
    assert not np.array_equal(unlinked[0], whole[split])
    assert abs(math.degrees(turned)) > 0.1   # the camera did turn after the dancer


def test_the_frames_survive_the_file_the_jobs_read(db_path, tmp_path):
    from appliance.display.video_jobs import VideoFrames

    frames = _collect(db_path, seconds=1.0)
    frames.save(tmp_path / "frames.npz")
    back = VideoFrames.load(tmp_path / "frames.npz")
    assert back.count == frames.count == 31
    for k in (0, 30):
        a, b = frames.scene(k), back.scene(k)
        assert np.array_equal(a.positions, b.positions) and a.positions.dtype == b.positions.dtype
        assert (a.status, a.time, a.user_intensity, a.facing, a.joint_names) == \
               (b.status, b.time, b.user_intensity, b.facing, b.joint_names)


@pytest.mark.parametrize("fps, video_fps, start", [(60.0, 30.0, 0.0), (60.0, 24.0, 0.37), (50.0, 30.0, 1.1)])
def test_the_video_frames_are_counted_before_the_dance(db_path, fps, video_fps, start):
    frames = _collect(db_path, seconds=2.0, fps=fps, video_fps=video_fps, start=start)
    assert abs(frames.count - 2.0 * video_fps) <= 1


def test_the_frames_are_split_into_contiguous_pieces():
    from appliance.display.video_jobs import split

    assert split(10, 3) == [(0, 3), (3, 7), (7, 10)]
    assert split(2, 8) == [(0, 1), (1, 2)]            # never an empty piece
    assert split(5, 1) == [(0, 5)]


@needs_ffmpeg
def test_two_jobs_give_the_frames_of_one_joined_with_the_song(db_path, tmp_path, monkeypatch):
    # x264's lossless mode, so the decoded frames of both renders compare exactly: a camera or floor
    # not carried across the join would show as different pixels in the second piece.
    from appliance.engine import render

    monkeypatch.setattr(render, "VIDEO_CRF", 0)
    write_wav(tmp_path / "song.wav", seconds=9.0)
    videos = {}
    for jobs in (1, 2):
        videos[jobs] = tmp_path / f"jobs{jobs}.mp4"
        assert dancebox(["render", "--db", str(db_path), "--out", str(tmp_path / f"d{jobs}.bvh"),
                         "--video", str(videos[jobs]), "--audio", str(tmp_path / "song.wav"), "--seconds", "4",
                         "--size", f"{WIDTH}x{HEIGHT}", "--video-jobs", str(jobs)]) == 0
    one, two = _frames(videos[1]), _frames(videos[2])
    assert one.shape[0] == two.shape[0] == 4 * 30 + 1
    assert np.array_equal(one, two)
    probe = _probe(videos[2])
    kinds = {s["codec_type"]: s for s in probe["streams"]}
    assert set(kinds) == {"video", "audio"}
    assert int(kinds["video"]["nb_read_frames"]) == 121
    assert abs(float(kinds["video"]["duration"]) - 121 / 30) < 0.02
    # The song cut where the pictures end (a serial render's -shortest let it run 0.3 s on).
    assert abs(float(kinds["audio"]["duration"]) - 121 / 30) < 0.03
    # Nothing left behind: no segments, no frames file, no concat list.
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        ["song.wav", "jobs1.mp4", "jobs2.mp4", "d1.bvh", "d2.bvh", "d1.render.json", "d2.render.json"])


@needs_ffmpeg
def test_a_missing_song_file_is_named_by_the_writer_and_by_the_join(tmp_path):
    from appliance.display.video import VideoWriter, join_segments
    from appliance.errors import DisplayError

    missing = tmp_path / "gone.wav"
    with pytest.raises(DisplayError, match=r"audio file .*gone\.wav does not exist"):
        VideoWriter(tmp_path / "v.mp4", WIDTH, HEIGHT, 30.0, audio=missing)
    with pytest.raises(DisplayError, match=r"audio file .*gone\.wav does not exist"):
        join_segments([tmp_path / "segment000.mp4"], tmp_path / "v.mp4", audio=missing)
    assert not (tmp_path / "v.mp4").exists()


@needs_ffmpeg
def test_a_job_that_cannot_open_egl_fails_clearly_and_leaves_nothing(db_path, tmp_path, monkeypatch, capsys):
    # No EGL vendor library for the jobs (glvnd reads this variable): each job fails as a serial
    # render on a box without Mesa's EGL would.
    monkeypatch.setenv("__EGL_VENDOR_LIBRARY_FILENAMES", str(tmp_path / "no-such-vendor.json"))
    video = tmp_path / "dance.mp4"
    assert dancebox(["render", "--db", str(db_path), "--out", str(tmp_path / "d.bvh"), "--video", str(video),
                     "--seconds", "2", "--size", f"{WIDTH}x{HEIGHT}", "--video-jobs", "2"]) == 2
    err = capsys.readouterr().err
    assert "EGL: no display for offscreen rendering" in err and "libegl-mesa0" in err, err
    assert "Traceback" not in err
    assert not video.exists()
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".dancebox")] == []


def test_no_ffmpeg_is_said_before_the_dance_is_rendered(db_path, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("PATH", str(tmp_path))
    assert dancebox(["render", "--db", str(db_path), "--out", str(tmp_path / "d.bvh"), "--video",
                     str(tmp_path / "v.mp4"), "--seconds", "1"]) == 2
    assert "ffmpeg not found on PATH" in capsys.readouterr().err
    assert not (tmp_path / "d.bvh").exists()


def test_video_jobs_must_be_at_least_one(db_path, tmp_path, capsys):
    assert dancebox(["render", "--db", str(db_path), "--out", str(tmp_path / "d.bvh"), "--video",
                     str(tmp_path / "v.mp4"), "--video-jobs", "0"]) == 2
    assert "--video-jobs: expected at least 1, got 0" in capsys.readouterr().err


@contextlib.contextmanager
def _render_drawing(db_path, tmp_path):
    """A 2-job video render in its own session (so a signal to its group reaches the render, its
    jobs and their ffmpegs as a terminal's Ctrl-C would, and nothing else), given once the jobs
    write segments; killed with its group on the way out if still running."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(Path(__file__).parent.parent), os.environ.get("PYTHONPATH", "")]))
    render = subprocess.Popen([sys.executable, "-m", "appliance", "render", "--db", str(db_path), "--out",
                               str(tmp_path / "d.bvh"), "--video", str(tmp_path / "v.mp4"), "--size", "640x360",
                               "--video-jobs", "2"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                              start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        while not any(p.name.startswith("segment") for p in tmp_path.glob(".dancebox-video-*/*")):
            assert render.poll() is None and time.monotonic() < deadline, "the jobs never started writing"
            time.sleep(0.05)
        yield render
    finally:
        if render.poll() is None:
            os.killpg(render.pid, signal.SIGKILL)
            render.wait()


@needs_ffmpeg
def test_ctrl_c_while_the_jobs_draw_stops_them_and_removes_their_files(db_path, tmp_path):
    with _render_drawing(db_path, tmp_path) as render:
        os.killpg(render.pid, signal.SIGINT)
        assert render.wait(timeout=30) == 130, render.stderr.read().decode()
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".dancebox")] == []
    assert not (tmp_path / "v.mp4").exists()
    # No job or ffmpeg of the render's session outlives it.
    leftover = subprocess.run(["ps", "-o", "pid=", "-s", str(render.pid)], capture_output=True, text=True).stdout
    assert leftover.strip() == ""


@needs_ffmpeg
def test_a_job_interrupted_before_the_render_sees_it_is_an_interrupt_not_an_error(db_path, tmp_path):
    # A terminal's Ctrl-C reaches every process of the group in turn: a job that ends on it first
    # must not turn the render's exit into "drawing job stopped" (seen once on a loaded machine).
    with _render_drawing(db_path, tmp_path) as render:
        children = subprocess.run(["ps", "-o", "pid=,args=", "--ppid", str(render.pid)], capture_output=True,
                                  text=True).stdout.splitlines()
        jobs = [int(line.split()[0]) for line in children if "video_jobs" in line]
        assert jobs, children
        os.kill(jobs[0], signal.SIGINT)  # that job alone
        assert render.wait(timeout=30) == 130, render.stderr.read().decode()
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".dancebox")] == []
    assert not (tmp_path / "v.mp4").exists()
