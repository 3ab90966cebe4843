"""What a user of ``dancebox render`` and ``eval`` meets: the song's audio, speed, a short take, wrong input."""

from __future__ import annotations

import json
import resource
import shutil
import subprocess

import numpy as np
import pytest

from appliance.cli import main as dancebox
from appliance.sensors import recording
from engine_fixtures import synthetic_database
from fault_fixtures import write_wav
from offline_tools.sensor_take import make_take

needs_ffmpeg = pytest.mark.skipif(shutil.which("ffmpeg") is None, reason="Debian's ffmpeg is not installed")


@pytest.fixture(scope="module")
def db_path(tmp_path_factory):
    return synthetic_database(tmp_path_factory.mktemp("render_ux") / "song.dbx")


def _take(path, seconds: float) -> str:
    rng = np.random.default_rng(1)
    g = np.array([0.0, 1.0, 0.0]) + rng.normal(size=(int(100 * seconds), 3)) * 0.3
    header, records = make_take(np.clip(g, -3, 3), "wiimote", 100.0)
    recording.write_take(path, header, records)
    return f"replay://{path}"


def _streams(video) -> list[dict]:
    probe = subprocess.run(["ffprobe", "-v", "error", "-count_frames", "-show_entries",
                            "stream=codec_type,nb_read_frames,width,height", "-of", "json", str(video)],
                           capture_output=True, text=True, check=True)
    return json.loads(probe.stdout)["streams"]


@needs_ffmpeg
def test_the_video_has_the_song_found_beside_the_database(tmp_path, db_path, capsys):
    db = tmp_path / "song.dbx"
    shutil.copy(db_path, db)
    write_wav(tmp_path / "synthetic.wav", seconds=9.0)    # the header's song name, as dancebox-deploy places it
    video = tmp_path / "dance.mp4"
    assert dancebox(["render", "--db", str(db), "--out", str(tmp_path / "d.bvh"), "--video", str(video),
                     "--seconds", "1"]) == 0
    assert "silent" not in capsys.readouterr().err
    assert {s["codec_type"] for s in _streams(video)} == {"video", "audio"}


@needs_ffmpeg
def test_a_missing_song_is_named_with_the_option_that_gives_it(tmp_path, db_path, capsys):
    video = tmp_path / "dance.mp4"
    assert dancebox(["render", "--db", str(db_path), "--out", str(tmp_path / "d.bvh"), "--video", str(video),
                     "--seconds", "1"]) == 0
    err = capsys.readouterr().err
    assert "silent" in err and "--audio" in err and "synthetic" in err
    assert {s["codec_type"] for s in _streams(video)} == {"video"}


@needs_ffmpeg
def test_video_is_drawn_at_its_own_rate_upright_and_cheaply(tmp_path, db_path):
    video = tmp_path / "dance.mp4"
    before = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    assert dancebox(["render", "--db", str(db_path), "--out", str(tmp_path / "d.bvh"), "--video", str(video),
                     "--seconds", "4", "--fps", "60"]) == 0
    after = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = sum(a.ru_utime + a.ru_stime - b.ru_utime - b.ru_stime for a, b in zip(after, before))
    (stream,) = _streams(video)
    assert (stream["width"], stream["height"]) == (640, 360) and int(stream["nb_read_frames"]) == 4 * 30 + 1
    # Upright: the floor (lit) fills the bottom of the frame, the dark background the top.
    raw = subprocess.run(["ffmpeg", "-v", "error", "-i", str(video), "-frames:v", "1", "-f", "rawvideo",
                          "-pix_fmt", "rgb24", "-"], capture_output=True, check=True).stdout
    frame = np.frombuffer(raw, np.uint8).reshape(360, 640, 3).astype(float)
    assert frame[300:340].mean() > frame[30:80].mean() + 10
    # CPU (this process, its GL threads and ffmpeg) per second of song: under 1 s, i.e. at least
    # 2x real time on two free cores (the old 960x540, 60 fps, RGB path took about 1.8 s).
    assert cpu / 4.0 < 1.0, f"{cpu / 4.0:.2f} CPU seconds per song second"


def _frames(video, width: int = 640, height: int = 360) -> np.ndarray:
    raw = subprocess.run(["ffmpeg", "-v", "error", "-i", str(video), "-f", "rawvideo", "-pix_fmt", "rgb24", "-"],
                         capture_output=True, check=True).stdout
    return np.frombuffer(raw, np.uint8).reshape(-1, height, width, 3)


@needs_ffmpeg
def test_every_video_frame_shows_the_dancer_in_order_with_the_song(tmp_path, db_path):
    # The render reads each frame back one frame late (two framebuffers): the video must still hold
    # every frame, the last one too, each where it belongs; compared with the same dance drawn
    # straight into a display and read back at once.
    from appliance.display import open_display
    from appliance.engine import DanceEngine
    from appliance.display.video_jobs import draw_piece
    from appliance.engine.render import _VideoOut, dancer_height, render_frames
    from appliance.database import SongDatabase
    from display_helpers import figure_mask

    write_wav(tmp_path / "song.wav", seconds=9.0)
    video = tmp_path / "dance.mp4"
    assert dancebox(["render", "--db", str(db_path), "--out", str(tmp_path / "d.bvh"), "--video", str(video),
                     "--audio", str(tmp_path / "song.wav"), "--seconds", "2", "--fps", "30"]) == 0
    assert {s["codec_type"] for s in _streams(video)} == {"video", "audio"}
    encoded = _frames(video).astype(np.int16)

    class Frames:
        drawn = []

        def write(self, pixels):
            self.drawn.append(pixels[::-1, :, :3].copy())  # RGBA bottom row first, as piped

    db = SongDatabase.load(db_path)
    engine = DanceEngine(db)
    engine.set_sensor_present(False)
    writer = Frames()
    out = _VideoOut(db, dancer_height(db), 30.0, 0.0)
    render_frames(engine, None, 0.0, 30.0, 61, video=out)
    with open_display("offscreen", 640, 360) as display:
        draw_piece(out.frames, 0, out.frames.count, display, writer)
    drawn = np.stack(writer.drawn).astype(np.int16)
    assert encoded.shape == drawn.shape == (61, 360, 640, 3)
    for image in encoded:
        assert figure_mask(image).mean() > 0.005  # the dancer in every frame
    # Each frame is closest to its own drawing (x264 blurs, a frame early or late differs more).
    error = np.array([[np.abs(encoded[k] - drawn[j]).mean() for j in (k - 1, k, k + 1)] for k in range(1, 60)])
    moving = np.array([np.abs(drawn[k + 1] - drawn[k - 1]).mean() > 0.5 for k in range(1, 60)])
    assert moving.sum() > 30
    assert (error[moving].argmin(axis=1) == 1).mean() > 0.9
    assert np.abs(encoded[-1] - drawn[-1]).mean() < np.abs(encoded[-1] - drawn[-2]).mean()


def test_a_take_shorter_than_the_render_is_announced(tmp_path, db_path, capsys):
    take = _take(tmp_path / "take.jsonl", 3.0)
    assert dancebox(["render", "--db", str(db_path), "--sensor", take, "--out", str(tmp_path / "d.bvh"),
                     "--fps", "30"]) == 0
    err = capsys.readouterr().err
    assert "the take ends at 3.0 s" in err and "neutral intensity" in err


def test_a_missing_output_folder_is_refused_before_the_render(tmp_path, db_path, capsys):
    assert dancebox(["render", "--db", str(db_path), "--out", str(tmp_path / "nodir" / "d.bvh")]) == 2
    err = capsys.readouterr().err
    assert "does not exist" in err and "mkdir -p" in err


def test_eval_refuses_a_dance_rendered_from_another_database(tmp_path, db_path, capsys):
    from engine_fixtures import synthetic_database as make
    from offline_tools.cli import main as dancebox_build

    other = make(tmp_path / "other.dbx", amplitudes=(0.3, 0.6, 1.0, 1.4))
    dance = tmp_path / "d.bvh"
    assert dancebox(["render", "--db", str(db_path), "--out", str(dance), "--fps", "30"]) == 0
    assert json.loads((tmp_path / "d.render.json").read_text())["db_sha256"]
    capsys.readouterr()
    assert dancebox_build(["eval", "--db", str(other), "--dance", str(dance), "--baseline", "none"]) == 2
    err = capsys.readouterr().err
    assert "another build" in err and str(db_path) in err
    assert dancebox_build(["eval", "--db", str(db_path), "--dance", str(dance), "--baseline", "none"]) == 0
    out = capsys.readouterr().out
    assert "on the beat" in out and "library's own 99.9th percentile" in out


def test_video_encodes_with_the_fastest_x264_preset_and_refuses_an_unknown_one(tmp_path, db_path, capsys):
    from appliance.engine.render import VIDEO_PRESET, X264_PRESETS

    assert VIDEO_PRESET == X264_PRESETS[0] == "ultrafast"
    with pytest.raises(SystemExit):
        dancebox(["render", "--db", str(db_path), "--out", str(tmp_path / "d.bvh"), "--video",
                  str(tmp_path / "v.mp4"), "--x264-preset", "warpspeed"])
    assert "warpspeed" in capsys.readouterr().err and not (tmp_path / "v.mp4").exists()


def test_a_gl_error_is_caught_once_per_frame_when_per_call_checks_are_off():
    # A fresh interpreter: PyOpenGL reads the flag at its first import only.
    code = """
import numpy as np
from appliance.display import _gl
assert _gl.batch_rendering()
from appliance.display import Scene, open_display
from appliance.errors import DisplayError
display = open_display("offscreen", 64, 36)
scene = Scene(positions=np.zeros((0, 3), np.float32), parents=np.zeros(0, int), figure_height=1.7)
display.draw(scene)                         # a good frame passes
_gl.gles2().glEnable(0x1234)                # not a capability: GL_INVALID_ENUM, raised by no call now
try:
    display.draw(scene)
except DisplayError as exc:
    print("caught:", exc)
"""
    import os
    import sys

    env = dict(os.environ)
    env.pop("PYOPENGL_ERROR_CHECKING", None)
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "caught: GL error 0x0500" in done.stdout


def test_the_progress_line_times_the_frames_not_the_start_up(monkeypatch):
    import io

    from appliance.engine import render

    clock = iter([0.0, 20.0, 21.0, 22.0])   # 20 s of start-up, then 30 frames a second
    monkeypatch.setattr(render.time, "perf_counter", lambda: next(clock))
    out = io.StringIO()
    bar = render._Progress(300, 30.0, "dancebox render: video", stream=out)
    bar.update(30)            # the first frames: nothing to time yet
    bar.update(30)
    bar.update(30)
    line = out.getvalue().split("\r")[-1]
    # 210 frames left at 30 a second: 7 s (counting the start-up it read 70 s).
    assert "1.0x real time" in line and "   7 s left" in line, line
