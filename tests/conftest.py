"""Shared fixtures: where the shared data lives (``$DANCEBOX_DATA``, default ``../shared/data``)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent

# librosa's numba functions cache their machine code beside the package, and numba's cache is not
# safe against two processes compiling at once: pytest-xdist workers racing on a fresh venv left an
# index pointing at the wrong code, and every later process segfaulted in beat tracking. Each worker
# gets its own cache (set before anything imports librosa; reused by the next run's same worker).
os.environ.setdefault(
    "NUMBA_CACHE_DIR", str(REPO / ".cache" / "numba" / os.environ.get("PYTEST_XDIST_WORKER", "main")))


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
