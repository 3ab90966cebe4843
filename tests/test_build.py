"""A real build from a shared song and part of the shared library, read back by the box's loader."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from appliance.database import load_database
from appliance.errors import AnalysisError
from offline_tools.cli import main

SUMMARY_KEYS = ("music_seconds", "music_segments", "beats", "library_seconds", "candidates_per_segment_mean",
                "transitions", "timings")


@pytest.fixture(scope="module")
def salsa_subset(shared_data, tmp_path_factory):
    folder = tmp_path_factory.mktemp("salsa")
    for name in ("60_01_scaled.bvh", "60_02_scaled.bvh", "61_03_scaled.bvh"):
        shutil.copy(shared_data / "mocap" / "cmu_60_61_salsa" / name, folder / name)
    return folder


@pytest.fixture(scope="module")
def built(shared_data, salsa_subset, tmp_path_factory):
    out = tmp_path_factory.mktemp("db")
    cache = out / "cache"
    song = shared_data / "music" / "gtzan" / "blues.00017.wav"
    mp = pytest.MonkeyPatch()
    mp.setenv("DANCEBOX_CACHE", str(cache))
    try:
        import io
        from contextlib import redirect_stdout

        buffer = io.StringIO()
        with redirect_stdout(buffer):
            code = main(["db", "--music", str(song), "--library", str(salsa_subset), "--out", str(out / "song.dbx"),
                         "--json", "--report", str(out / "report"), "--jobs", "2"])
    finally:
        mp.undo()
    return code, json.loads(buffer.getvalue()), out


def test_db_command_writes_a_database_the_box_reads(built):
    code, summary, out = built
    assert code == 0
    for key in SUMMARY_KEYS:
        assert key in summary
    assert {"music", "library", "candidates", "connectivity", "total"} <= set(summary["timings"])
    db = load_database(out / "song.dbx")
    a = db.arrays
    assert len(db.header["song"]["sha256"]) == 64 and db.header["clips"][0]["name"].endswith(".bvh")
    assert db.num_segments == summary["music_segments"] and len(a["beats"]) == summary["beats"]
    assert db.num_candidates > 0 and len(a["trans_target"]) == summary["transitions"]
    # Every candidate of a segment spans the segment's duration at its scale, inside the pool.
    fps = db.fps
    for s in range(db.num_segments):
        cands = db.segment_candidates(s)
        assert len(cands) > 0
        duration = a["segments"][s, 1] - a["segments"][s, 0]
        expected = duration / a["cand_scale"][cands] * fps
        assert np.abs(a["cand_frames"][cands] - expected).max() <= 1.0
    assert (a["cand_start"] + a["cand_frames"] <= len(a["pool_rotations"])).all()
    assert ((a["cand_scale"] >= 0.9 - 1e-6) & (a["cand_scale"] <= 1.1 + 1e-6)).all()
    # Every candidate but the last segment's has a way on, into the next segment.
    offsets = a["segment_cand_offsets"]
    last = db.segment_candidates(db.num_segments - 1)
    for c in range(offsets[-2]):
        targets, costs, _ = db.transitions(c)
        s = np.searchsorted(offsets, c, side="right") - 1
        assert len(targets) >= 1 and ((targets >= offsets[s + 1]) & (targets < offsets[s + 2])).all()
    assert all(len(db.transitions(c)[0]) == 0 for c in last)
    # Pool frames are unit quaternions, Y up (the hips above the floor), keyframes inside the pool.
    norms = np.linalg.norm(a["pool_rotations"], axis=-1)
    assert np.abs(norms - 1).max() < 1e-4
    assert np.median(a["pool_root"][:, 1]) > 0.3 * db.header["skeleton"]["figure_height"]
    keys = a["pool_keyframes"]
    assert len(keys) > 0 and keys.min() >= 0 and keys.max() < len(a["pool_rotations"])
    assert np.isclose(a["cand_intensity"], [a["pool_weight_effort"][s:s + n].mean()
                                            for s, n in zip(a["cand_start"], a["cand_frames"])], rtol=1e-4).all()
    assert len(db.joint_names) == len(a["parents"])
    assert sorted(p.name for p in (out / "report").iterdir()) == ["candidates.png", "song.png", "weight_effort.png"]


def test_library_command_lists_files_and_errors(salsa_subset, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("DANCEBOX_CACHE", str(tmp_path / "cache"))
    (tmp_path / "lib").mkdir()
    shutil.copy(salsa_subset / "60_01_scaled.bvh", tmp_path / "lib" / "good.bvh")
    (tmp_path / "lib" / "broken.bvh").write_text("HIERARCHY\nROOT hip\n{\n  OFFSET 0 0\n")
    code = main(["library", str(tmp_path / "lib"), "--json"])
    report = json.loads(capsys.readouterr().out)
    assert code == 1 and not report["ok"]
    assert [f["path"].endswith("good.bvh") for f in report["files"]] == [True]
    good = report["files"][0]
    assert good["fps"] == pytest.approx(60, abs=0.01) and good["joints"] == 43 and good["skeleton"].startswith("daz")
    assert 0 < good["intensity_min"] < good["intensity_max"]
    assert len(report["errors"]) == 1 and "broken.bvh" in report["errors"][0]["error"]


def test_empty_library_is_a_clear_error(shared_data, tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    code = main(["db", "--music", str(shared_data / "music" / "gtzan" / "blues.00017.wav"), "--library",
                 str(tmp_path / "empty"), "--out", str(tmp_path / "x.dbx"), "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code == 2 and out["kind"] == "AnalysisError" and "empty" in out["error"]
    assert not (tmp_path / "x.dbx").exists()


def test_a_mixed_library_builds_onto_the_family_with_most_motion(shared_data, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("DANCEBOX_CACHE", str(tmp_path / "cache"))
    mocap = shared_data / "mocap"
    for path in (mocap / "cmu_60_61_salsa" / "60_01_scaled.bvh", mocap / "cmu_005_modern_dance" / "005_03.bvh"):
        shutil.copy(path, tmp_path / path.name)
    song = shared_data / "music" / "gtzan" / "blues.00017.wav"
    code = main(["db", "--music", str(song), "--library", str(tmp_path), "--out", str(tmp_path / "x.dbx"), "--json"])
    summary = json.loads(capsys.readouterr().out)
    assert code == 0 and summary["skeleton"].startswith("daz-43")  # 37 s of salsa against 3.6 s of modern
    db = load_database(tmp_path / "x.dbx")
    assert len(db.parents) == 43
    by_name = {c["name"]: c for c in db.header["clips"]}
    assert by_name["005_03.bvh"]["family"].startswith("cc_base-100") and by_name["005_03.bvh"]["retargeted"]
    assert by_name["60_01_scaled.bvh"]["family"].startswith("daz-43") and not by_name["60_01_scaled.bvh"]["retargeted"]
    mix = db.summary()["skeleton_mix"]
    assert {name.split("-")[0]: m["retargeted"] for name, m in mix.items()} == {"daz": False, "cc_base": True}
    assert sum(m["candidates"] for m in mix.values()) == db.num_candidates
    assert mix == {k: dict(v) for k, v in summary["skeleton_mix"].items()}

    # --skeleton picks the other family, by a prefix in any letter case; an unknown one lists the families.
    code = main(["db", "--music", str(song), "--library", str(tmp_path), "--out", str(tmp_path / "y.dbx"),
                 "--skeleton", "CC_Base", "--json"])
    assert code == 0 and json.loads(capsys.readouterr().out)["skeleton"].startswith("cc_base-100")
    assert len(load_database(tmp_path / "y.dbx").parents) == 100
    code = main(["db", "--music", str(song), "--library", str(tmp_path), "--out", str(tmp_path / "x.dbx"),
                 "--skeleton", "nosuch"])
    err = capsys.readouterr().err
    assert code == 2 and "matches none" in err and "daz-43" in err and "cc_base-100" in err


def test_no_candidate_names_the_segment_and_a_threshold(shared_data, salsa_subset, tmp_path, monkeypatch):
    from offline_tools.build import BuildSettings, build_database
    from offline_tools.candidates import CandidateSettings

    monkeypatch.setenv("DANCEBOX_CACHE", str(tmp_path / "cache"))
    settings = BuildSettings(candidates=CandidateSettings(threshold=0.999))
    with pytest.raises(AnalysisError, match=r"music segment 0 .* threshold 0.999.*--threshold"):
        build_database(shared_data / "music" / "gtzan" / "blues.00017.wav", [str(salsa_subset / "60_01_scaled.bvh")],
                       tmp_path / "x.dbx", settings)
