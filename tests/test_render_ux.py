"""What a user of ``dancebox render`` and ``eval`` meets: the song's audio, speed, a short take, wrong input."""

from __future__ import annotations

import json
import resource
import shutil
import subprocess
import wave

import numpy as np
import pytest

from appliance.cli import main as dancebox
from appliance.sensors import recording
from engine_fixtures import synthetic_database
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


def _tone(path, seconds: float = 9.0) -> None:
    rate = 8000
    samples = (0.2 * np.sin(2 * np.pi * 440 * np.arange(int(rate * seconds)) / rate) * 32767).astype(np.int16)
    with wave.open(str(path), "wb") as out:
        out.setnchannels(1), out.setsampwidth(2), out.setframerate(rate)
        out.writeframes(samples.tobytes())


@needs_ffmpeg
def test_the_video_has_the_song_found_beside_the_database(tmp_path, db_path, capsys):
    db = tmp_path / "song.dbx"
    shutil.copy(db_path, db)
    _tone(tmp_path / "synthetic.wav")    # the header's song name, as dancebox-deploy places it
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
