"""The first hour with one's own material: messages a new user of the workstation tools meets."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from appliance.errors import AnalysisError
from offline_tools import sensor_take as st
from offline_tools.cli import main as build_main
from offline_tools.motion_analysis import cache_dir


def test_the_cache_honours_xdg_cache_home_and_dancebox_cache(tmp_path, monkeypatch):
    monkeypatch.delenv("DANCEBOX_CACHE", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache_dir() == tmp_path / "xdg" / "dancebox"
    monkeypatch.setenv("XDG_CACHE_HOME", "relative/path")   # invalid per XDG: ignored
    assert cache_dir().parts[-2:] == (".cache", "dancebox")
    monkeypatch.setenv("DANCEBOX_CACHE", str(tmp_path / "mine"))
    assert cache_dir() == tmp_path / "mine"
    monkeypatch.setenv("DANCEBOX_CACHE", "off")
    assert cache_dir() is None


def test_help_says_where_the_cache_is_and_how_to_clear_it():
    out = subprocess.run([sys.executable, "-m", "offline_tools.cli", "db", "--help"], capture_output=True,
                         text=True).stdout
    flat = " ".join(out.split())
    assert "XDG_CACHE_HOME" in flat and "delete that folder" in flat and "Fallbacks:" in flat


def test_db_refuses_a_missing_output_folder_before_any_work(tmp_path, capsys):
    # The song does not even exist: the output folder is checked first, in no time.
    code = build_main(["db", "--music", str(tmp_path / "none.mp3"), "--library", str(tmp_path),
                       "--out", str(tmp_path / "nodir" / "x.dbx")])
    err = capsys.readouterr().err
    assert code == 2 and "nodir" in err and "does not exist" in err and "Traceback" not in err


def test_a_text_file_named_mp3_is_one_clean_line(tmp_path, capfd):
    from offline_tools.music_analysis import analyse_music

    song = tmp_path / "song.mp3"
    song.write_text("hello, this is not a song\n")
    with pytest.raises(AnalysisError) as caught:
        analyse_music(song)
    message = str(caught.value)
    assert "text file" in message and "BytesIO" not in message
    assert "Illegal Audio-MPEG-Header" not in capfd.readouterr().err


def test_undecodable_bytes_name_the_file_not_a_memory_buffer(tmp_path, capfd):
    from offline_tools.audio_io import load_audio

    song = tmp_path / "noise.mp3"
    song.write_bytes(bytes(range(256)) * 40)
    with pytest.raises(AnalysisError) as caught:
        load_audio(song)
    assert "BytesIO" not in str(caught.value) and "noise.mp3" in str(caught.value)
    assert "Note:" not in capfd.readouterr().err


def test_clip_ranges_with_seconds_units_or_refused_clearly(salsa_bvh):
    assert st.parse_clip_spec(f"{salsa_bvh}:10s-20s") == st.ClipSpec(str(salsa_bvh), 10.0, 20.0)
    assert st.parse_clip_spec(f"{salsa_bvh}:10-") == st.ClipSpec(str(salsa_bvh), 10.0, None)
    with pytest.raises(AnalysisError, match="cannot read the range 'ten-20'"):
        st.parse_clip_spec(f"{salsa_bvh}:ten-20")


def test_sensor_take_says_which_joint_and_warns_of_a_range_past_the_end(tmp_path, salsa_bvh, capsys):
    out = tmp_path / "take.jsonl"
    assert build_main(["sensor-take", "--bvh", f"{salsa_bvh}:2-900", "--joint", "right_hand", "--as", "csv",
                       "--out", str(out), "--json"]) == 0
    captured = capsys.readouterr()
    assert "--joint right_hand is the joint rHand" in captured.err
    assert "ends at 900 s" in captured.err and "cut at" in captured.err
    assert json.loads(captured.out)["notes"]


def test_a_wrong_joint_lists_the_roles_too(salsa_bvh):
    with pytest.raises(AnalysisError, match=r"roles: hips, spine.*right_hand.*joints: hip"):
        st.simulate_force([st.ClipSpec(str(salsa_bvh))], "wrist", 100.0)


def test_db_info_says_the_skeleton_mix_in_words(tmp_path, capsys):
    # Not a Python dict: per family its clips, minutes, candidates, and whether it was retargeted.
    from appliance.cli import main as dancebox
    from engine_fixtures import synthetic_database

    path = synthetic_database(tmp_path / "song.dbx")
    assert dancebox(["db", "info", str(path)]) == 0
    line = next(row for row in capsys.readouterr().out.splitlines() if row.startswith("skeleton_mix"))
    assert "{" not in line and " clips, " in line and " min, " in line and "the database's skeleton" in line
