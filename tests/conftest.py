"""Shared fixtures: where the shared data lives (``$DANCEBOX_DATA``, default ``../shared/data``)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


def pytest_configure(config: pytest.Config) -> None:
    """Give each xdist worker its own numba cache, before anything imports librosa.

    librosa's numba functions cache their machine code beside the package, and numba's cache is not
    safe against two processes compiling at once: workers racing on a fresh venv left an index
    pointing at the wrong code, after which every process segfaulted in beat tracking. The next
    run's same-named worker reuses its cache; subprocesses a test starts inherit it.
    """
    worker = getattr(config, "workerinput", {}).get("workerid", "main")
    os.environ["NUMBA_CACHE_DIR"] = str(REPO / ".cache" / "numba" / worker)


def data_dir() -> Path:
    """The shared data folder: ``$DANCEBOX_DATA`` or ``../shared/data`` beside the repo."""
    return Path(os.environ.get("DANCEBOX_DATA") or REPO.parent / "shared" / "data").resolve()


@pytest.fixture(scope="session")
def shared_data() -> Path:
    path = data_dir()
    if not (path / "mocap").is_dir():
        pytest.fail(f"shared data not found at {path}: set DANCEBOX_DATA to the folder holding mocap/ and music/")
    return path


@pytest.fixture(scope="session")
def mocap_files(shared_data: Path) -> list[Path]:
    files = sorted((shared_data / "mocap").rglob("*.bvh"))
    assert files, f"no BVH files under {shared_data / 'mocap'}"
    return files


@pytest.fixture(scope="session")
def salsa_bvh(shared_data: Path) -> Path:
    return shared_data / "mocap" / "cmu_60_61_salsa" / "60_01_scaled.bvh"


@pytest.fixture(scope="session")
def modern_bvh(shared_data: Path) -> Path:
    return shared_data / "mocap" / "cmu_005_modern_dance" / "005_03.bvh"
