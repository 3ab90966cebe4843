"""``dancebox render`` end to end: a small database, no sensor or a replayed take, BVH and log out."""

from __future__ import annotations

import json

import numpy as np
import pytest

from appliance.cli import main as dancebox
from appliance.database import SongDatabase
from appliance.motion import load_bvh
from appliance.sensors import recording
from engine_fixtures import synthetic_database
from offline_tools.sensor_take import make_take

LOG_KEYS = {"t", "music_segment", "clip", "start_frame", "scale", "I_usr", "I_motion", "d"}


@pytest.fixture(scope="module")
def db_path(tmp_path_factory):
    return synthetic_database(tmp_path_factory.mktemp("render") / "song.dbx")


@pytest.fixture(scope="module")
def take_url(tmp_path_factory):
    rng = np.random.default_rng(0)
    rate, seconds = 100.0, 8.0
    t = np.arange(int(rate * seconds)) / rate
    sigma = np.where((t > 2.5) & (t < 5.5), 0.9, 0.03)
    g = np.array([0.0, 1.0, 0.0]) + rng.normal(size=(len(t), 3)) * sigma[:, None]
    header, records = make_take(np.clip(g, -3.0, 3.0), "wiimote", rate)
    path = tmp_path_factory.mktemp("take") / "take.jsonl"
    recording.write_take(path, header, records)
    return f"replay://{path}"


def _render(tmp_path, db_path, sensor, *extra):
    out, log = tmp_path / "dance.bvh", tmp_path / "decisions.jsonl"
    code = dancebox(["render", "--db", str(db_path), "--sensor", sensor, "--out", str(out),
                     "--log", str(log), "--fps", "30", *extra])
    assert code == 0
    return out, [json.loads(line) for line in log.read_text().splitlines()]


def test_render_without_sensor_writes_bvh_on_the_database_skeleton(tmp_path, db_path, capsys):
    out, records = _render(tmp_path, db_path, "none", "--json")
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["ok"] and summary["frames"] == 8 * 30 + 1
    dance = load_bvh(out)
    db = SongDatabase.load(db_path)
    assert dance.joint_names == db.joint_names
    assert dance.num_frames == summary["frames"] and dance.fps == pytest.approx(30.0, rel=1e-4)
    assert records and all(LOG_KEYS <= set(r) for r in records)
    assert all(r["I_usr"] == 0.5 for r in records)    # no sensor: a constant, neutral user
    assert np.ptp(dance.world_positions(), axis=0).max() > 0.1  # it moved


def test_render_with_a_replayed_take_follows_the_user(tmp_path, db_path, take_url):
    _, records = _render(tmp_path, db_path, take_url, "--set", "switch_at=beat")
    levels = {round(r["t"], 2): r["I_usr"] for r in records}
    calm = [v for t, v in levels.items() if t < 2.4]
    energetic = [v for t, v in levels.items() if 3.6 < t < 5.5]
    assert energetic and calm and min(energetic) > max(calm)


def test_render_is_reproducible(tmp_path, db_path, take_url):
    first, _ = _render(tmp_path, db_path, take_url)
    text = first.read_text()
    second, _ = _render(tmp_path / "again" if (tmp_path / "again").mkdir() is None else tmp_path, db_path, take_url)
    assert second.read_text() == text


def test_render_refuses_bad_input_with_a_clear_message(tmp_path, db_path, capsys):
    out = str(tmp_path / "x.bvh")
    assert dancebox(["render", "--db", str(db_path), "--out", out, "--set", "alpah=2"]) == 2
    assert "did you mean 'alpha'" in capsys.readouterr().err
    assert dancebox(["render", "--db", str(tmp_path / "missing.dbx"), "--out", out]) == 2
    assert "cannot open the song database" in capsys.readouterr().err
    assert dancebox(["render", "--db", str(db_path), "--out", out, "--sensor", "hid://057e:0306"]) == 2
    assert "recorded take" in capsys.readouterr().err


@pytest.mark.skipif(__import__("shutil").which("ffmpeg") is None, reason="Debian's ffmpeg is not installed")
def test_render_video_writes_an_mp4(tmp_path, db_path):
    import subprocess

    video = tmp_path / "dance.mp4"
    out, _ = _render(tmp_path, db_path, "none", "--video", str(video), "--seconds", "1", "--size", "320x240")
    probe = subprocess.run(["ffprobe", "-v", "error", "-count_frames", "-select_streams", "v:0",
                            "-show_entries", "stream=nb_read_frames,width,height", "-of", "json", str(video)],
                           capture_output=True, text=True, check=True)
    stream = json.loads(probe.stdout)["streams"][0]
    assert (stream["width"], stream["height"]) == (320, 240) and int(stream["nb_read_frames"]) == 31


def test_render_and_eval_of_a_real_build(tmp_path, shared_data, capsys):
    """The builder's own database of a shared song: the dance keeps to the beat, never jumps."""
    from offline_tools.cli import main as dancebox_build

    db = tmp_path / "blues.dbx"
    song = shared_data / "music" / "gtzan" / "blues.00017.wav"
    assert dancebox_build(["db", "--music", str(song), "--library", str(shared_data / "mocap" / "cmu_60_61_salsa"),
                           "--out", str(db), "--json"]) == 0
    dance, log = tmp_path / "dance.bvh", tmp_path / "log.jsonl"
    assert dancebox(["render", "--db", str(db), "--out", str(dance), "--log", str(log), "--seconds", "20"]) == 0
    capsys.readouterr()
    assert dancebox_build(["eval", "--db", str(db), "--dance", str(dance), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["beat_alignment"] > 1.3 * report["baseline_random"]["beat_alignment"]
    assert report["joint_jump_ratio"] <= 1.0
