"""The library scan: symbolic links followed (loops end), empty libraries named, and one bad file,
whatever it raises, listed with what and where while the rest is analysed."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from appliance.errors import AnalysisError
from appliance.motion import load_bvh, save_bvh
from offline_tools import library as library_module
from offline_tools.cli import main as dancebox_build
from offline_tools.library import find_bvh_files, load_library, select_family


@pytest.fixture(scope="module")
def short_clip(shared_data, tmp_path_factory) -> Path:
    """Two seconds of a shared salsa file, small enough to analyse in a moment."""
    path = tmp_path_factory.mktemp("clip") / "salsa.bvh"
    save_bvh(load_bvh(shared_data / "mocap" / "cmu_60_61_salsa" / "60_01_scaled.bvh").slice(60, 180), path)
    return path


@pytest.fixture(autouse=True)
def no_cache(monkeypatch):
    monkeypatch.setenv("DANCEBOX_CACHE", "off")


def _linked_library(root: Path, clip: Path) -> Path:
    """``library/`` made of links: to two real folders, one of them twice, and one back to itself."""
    for name in ("salsa", "modern"):
        (root / "real" / name / "deeper").mkdir(parents=True)
        os.link(clip, root / "real" / name / "deeper" / f"{name}.BVH")
    library = root / "library"
    library.mkdir()
    (library / "salsa").symlink_to(root / "real" / "salsa", target_is_directory=True)
    (library / "salsa again").symlink_to(root / "real" / "salsa", target_is_directory=True)
    (library / "modern").symlink_to(root / "real" / "modern", target_is_directory=True)
    (root / "real" / "modern" / "deeper" / "loop").symlink_to(library, target_is_directory=True)
    return library


def test_symlinked_folders_are_followed_and_loops_end(tmp_path, short_clip):
    library = _linked_library(tmp_path, short_clip)
    assert list(library.rglob("*.BVH")) == []  # what Python 3.11's rglob sees through the links
    found = find_bvh_files([library])
    assert sorted(p.name for p in found) == ["modern.BVH", "salsa.BVH"]
    loaded = load_library([library])
    assert len(loaded.clips) == 2 and loaded.errors == []
    (library / "gone.bvh").symlink_to(tmp_path / "moved away.bvh")  # a dangling link is listed, not lost
    loaded = load_library([library])
    assert len(loaded.clips) == 2 and [Path(e.path).name for e in loaded.errors] == ["gone.bvh"]
    assert "a link to nothing" in loaded.errors[0].error


def test_an_empty_library_names_its_folders(tmp_path, shared_data, capsys):
    (tmp_path / "empty" / "sub").mkdir(parents=True)
    (tmp_path / "empty" / "notes.txt").write_text("no motion here")
    with pytest.raises(AnalysisError) as info:
        select_family(load_library([tmp_path / "empty"]))
    assert str(tmp_path / "empty") in str(info.value) and "empty" in str(info.value)
    code = dancebox_build(["db", "--music", str(shared_data / "music" / "gtzan" / "blues.00017.wav"), "--library",
                           str(tmp_path / "empty"), "--out", str(tmp_path / "x.dbx"), "--json"])
    out = json.loads(capsys.readouterr().out.splitlines()[-1])
    assert code == 2 and str(tmp_path / "empty") in out["error"]
    code = dancebox_build(["library", str(tmp_path / "empty")])
    assert code == 2 and str(tmp_path / "empty") in capsys.readouterr().err


def test_a_malformed_file_is_listed_with_its_line_and_the_rest_goes_on(tmp_path, short_clip, capsys):
    folder = tmp_path / "lib"
    folder.mkdir()
    os.link(short_clip, folder / "good.bvh")
    text = short_clip.read_text()
    (folder / "digits.bvh").write_text(text.replace("CHANNELS 3", "CHANNELS ³", 1))
    (folder / "bom.bvh").write_bytes(b"\xef\xbb\xbf" + text.encode())
    code = dancebox_build(["library", str(folder), "--json"])
    report = json.loads(capsys.readouterr().out.splitlines()[-1])
    assert code == 1 and sorted(Path(f["path"]).name for f in report["files"]) == ["bom.bvh", "good.bvh"]
    (error,) = report["errors"]
    line = next(n for n, s in enumerate(text.splitlines(), start=1) if "CHANNELS 3" in s)
    assert error["where"] == f"{error['path']}:{line}" and "channel count" in error["error"]


@pytest.mark.parametrize("jobs", [1, 2])
def test_an_unexpected_exception_in_one_file_never_stops_the_scan(tmp_path, short_clip, monkeypatch, jobs):
    """A bug the fuzz has not found yet (simulated: the analysis of one file divides by zero) makes
    that file an error entry naming the exception and the line of code; the other files load."""
    for name in ("a.bvh", "b.bvh", "c.bvh"):
        os.link(short_clip, tmp_path / name)
    real = library_module.analyse_file

    def analyse(path, *args, **kwargs):
        if Path(path).name == "b.bvh":
            return 1 / 0
        return real(path, *args, **kwargs)

    monkeypatch.setattr(library_module, "analyse_file", analyse)
    loaded = load_library([tmp_path], jobs=jobs)
    assert [Path(c.path).name for c in loaded.clips] == ["a.bvh", "c.bvh"]
    (error,) = loaded.errors
    assert Path(error.path).name == "b.bvh" and "unexpected ZeroDivisionError" in error.error
    assert error.where.startswith(__file__) and "in analyse" in error.where
