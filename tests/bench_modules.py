"""Import a module of ``bench/`` (the benches' shared passages, takes and fuzzing) from a test."""

from __future__ import annotations

import importlib
import sys
from pathlib import Path
from types import ModuleType

BENCH = Path(__file__).resolve().parent.parent / "bench"


def bench_module(name: str) -> ModuleType:
    """``bench/<name>.py``, imported with ``bench/`` on the path only while it loads (its own
    imports of its neighbours, such as ``_data``, resolve there)."""
    sys.path.insert(0, str(BENCH))
    try:
        return importlib.import_module(name)
    finally:
        sys.path.remove(str(BENCH))
