"""The user's own beats: ``--beats FILE`` and ``--bpm N [--first-beat T]`` reach the database exactly."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from appliance.cli import main as dancebox_main
from appliance.database import load_database
from appliance.errors import AnalysisError
from offline_tools.cli import main
from offline_tools.given_beats import read_beat_file, tempo_grid


@pytest.fixture(scope="module")
def one_clip_library(shared_data, tmp_path_factory):
    folder = tmp_path_factory.mktemp("library")
    shutil.copy(shared_data / "mocap" / "cmu_60_61_salsa" / "60_01_scaled.bvh", folder / "60_01_scaled.bvh")
    return folder


@pytest.fixture(scope="module")
def song(shared_data):
    return shared_data / "music" / "gtzan" / "blues.00017.wav"


def run(argv, capsys) -> tuple[int, str, str]:
    code = main(argv)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_beat_file_with_bar_numbers_comments_and_blank_lines(tmp_path):
    path = tmp_path / "song.beats"
    path.write_text("# my song\n0.5\t1\n\n1.0 2\n1.5  3   # a comment\n2.0 4\n2.5 1\n")
    given = read_beat_file(path)
    np.testing.assert_array_equal(given.times, [0.5, 1.0, 1.5, 2.0, 2.5])
    np.testing.assert_array_equal(given.beat_in_bar, [1, 2, 3, 4, 1])
    np.testing.assert_array_equal(given.lines, [2, 4, 5, 6, 7])
    assert given.source == "file song.beats"
    (tmp_path / "plain.beats").write_text("0.25\n0.75\n1.25\n")
    plain = read_beat_file(tmp_path / "plain.beats")
    assert plain.beat_in_bar is None and plain.times.tolist() == [0.25, 0.75, 1.25]


@pytest.mark.parametrize("text, message", [
    ("0.5 1\n1.0 2\nabc 3\n", "line 3: the beat time must be a number, got 'abc'"),
    ("0.5\n1.0\n0.9\n", "line 3: beat at 0.9 s is not after the one before (1 s, line 2)"),
    ("0.5 1\n1.0\n", "line 2: every line must have a beat_in_bar number or none does"),
    ("0.5 1\n1.0 0\n", "line 2: beat_in_bar must be a whole number >= 1"),
    ("0.5 1\n1.0 2.5\n", "line 2: beat_in_bar must be a whole number >= 1"),
    ("0.5 1 x\n", "line 1: expected 'time [beat_in_bar]', found 3 fields"),
    ("-1\n0.5\n", "line 1: the beat time must be a finite number of seconds >= 0"),
    ("nan\n0.5\n", "line 1: the beat time must be a finite number of seconds >= 0"),
    ("# nothing\n0.5\n", "holds 1 beat(s); at least 2 are needed"),
])
def test_a_bad_beat_file_names_the_line(tmp_path, text, message):
    path = tmp_path / "bad.beats"
    path.write_text(text)
    with pytest.raises(AnalysisError) as error:
        read_beat_file(path)
    assert str(path) in str(error.value) and message in str(error.value)


def test_bad_tempo_options_are_refused():
    with pytest.raises(AnalysisError, match="--bpm must be between 20 and 400"):
        tempo_grid(1000.0)
    with pytest.raises(AnalysisError, match="--first-beat must be a time in seconds >= 0"):
        tempo_grid(120.0, -1.0)


def test_cli_reports_a_bad_file_and_a_beat_past_the_end(song, tmp_path, capsys):
    bad = tmp_path / "bad.beats"
    bad.write_text("0.5\n1.0\n1,5\n")
    code, _, err = run(["music", str(song), "--beats", str(bad)], capsys)
    assert code == 2 and f"{bad} line 3: the beat time must be a number, got '1,5'" in err
    late = tmp_path / "late.beats"
    late.write_text("".join(f"{t}\n" for t in np.arange(1.0, 40.0, 0.5)))
    code, _, err = run(["music", str(song), "--beats", str(late)], capsys)
    assert code == 2 and "late.beats line 60: beat at 30.5 s is past the end of" in err
    code, _, err = run(["music", str(song), "--first-beat", "0.5"], capsys)
    assert code == 2 and "--first-beat needs --bpm" in err


def test_db_built_with_a_beat_file_holds_exactly_those_beats(song, one_clip_library, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("DANCEBOX_CACHE", str(tmp_path / "cache"))
    annotation = song.with_suffix(".beats")  # the shared annotation: time and beat-in-bar per line
    expected = np.loadtxt(annotation, ndmin=2)
    out = tmp_path / "song.dbx"
    code, stdout, _ = run(["db", "--music", str(song), "--library", str(one_clip_library), "--out", str(out),
                           "--beats", str(annotation), "--json"], capsys)
    assert code == 0, stdout
    db = load_database(out)
    np.testing.assert_array_equal(db.arrays["beats"], expected[:, 0])
    np.testing.assert_array_equal(db.arrays["beat_in_bar"], expected[:, 1].astype(int))
    assert db.header["song"]["beats_source"] == f"file {annotation.name}"
    assert db.header["song"]["tempo"] == pytest.approx(60.0 / np.median(np.diff(expected[:, 0])))
    # the segments start on the given downbeats
    downbeats = expected[expected[:, 1] == 1, 0]
    inner = db.arrays["segments"][1:, 0]
    assert np.all(np.min(np.abs(inner[:, None] - downbeats[None, :]), axis=1) < 0.03)
    code, stdout, _ = run_dancebox(["db", "info", str(out)], capsys)
    assert code == 0 and f"file {annotation.name}" in stdout
    # `music` announces the same segments that `db` (and its plots) use, not the uncut phrases
    code, stdout, _ = run(["music", str(song), "--beats", str(annotation), "--json"], capsys)
    np.testing.assert_allclose([[s["start"], s["end"]] for s in json.loads(stdout)["db_segments"]],
                               db.arrays["segments"], atol=1e-4)
    code, stdout, _ = run(["music", str(song), "--beats", str(annotation)], capsys)
    assert f"cut into {len(db.arrays['segments'])} segments" in stdout
    assert "excitement 0.00 (calmest)" in stdout and "excitement 1.00 (liveliest)" in stdout


def run_dancebox(argv, capsys) -> tuple[int, str, str]:
    code = dancebox_main(argv)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_db_built_with_a_tempo_holds_that_grid(song, one_clip_library, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("DANCEBOX_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "song.dbx"
    code, stdout, _ = run(["db", "--music", str(song), "--library", str(one_clip_library), "--out", str(out),
                           "--bpm", "150", "--first-beat", "0.3", "--json"], capsys)
    assert code == 0, stdout
    db = load_database(out)
    grid = 0.3 + 0.4 * np.arange(len(db.arrays["beats"]))
    np.testing.assert_allclose(db.arrays["beats"], grid, rtol=0, atol=1e-12)
    assert grid[-1] < db.header["song"]["duration"] <= grid[-1] + 0.4
    assert db.header["song"]["beats_source"] == "--bpm 150 --first-beat 0.3"
    assert db.header["song"]["tempo"] == pytest.approx(150.0)
    info = json.loads(run_dancebox(["db", "info", str(out), "--json"], capsys)[1])
    assert info["beats_source"] == "--bpm 150 --first-beat 0.3"


def test_a_tempo_without_first_beat_is_phased_to_the_onsets(tmp_path, capsys):
    import soundfile

    sr, bpm, first = 22050, 100.0, 0.37
    rng = np.random.default_rng(5)
    y = np.zeros(int(20 * sr))
    for t in np.arange(first, 19.8, 60.0 / bpm):
        at = int(round(t * sr))
        y[at:at + 600] += 0.5 * rng.standard_normal(600) * np.exp(-np.arange(600) / 100.0)
    path = tmp_path / "clicks.wav"
    soundfile.write(path, y.astype(np.float32), sr)
    code, stdout, _ = run(["music", str(path), "--bpm", "100", "--json"], capsys)
    assert code == 0
    info = json.loads(stdout)
    beats = np.array(info["beats"])
    assert info["tempo"] == pytest.approx(100.0)
    assert np.allclose(np.diff(beats), 0.6, atol=1e-4)
    assert abs(beats[0] - first) < 0.03  # the grid sits on the clicks, within a frame or so
    assert info["beats_source"].startswith("--bpm 100 (first beat")
