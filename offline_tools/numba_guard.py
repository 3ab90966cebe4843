"""An exclusive file lock for compiling librosa's numba kernels, one process at a time.

librosa compiles parts of its beat tracker and peak picking with numba and caches the machine code
on disk (beside the package, or under ``NUMBA_CACHE_DIR``). Two processes compiling the same
generalized ufunc at once can leave a cache whose halves come from different compilations, and
from then on every process that loads it crashes with a segmentation fault (numba issue #10128).
That is what happens on a fresh install when a script builds several songs in parallel.

This module is only the lock (`compile_lock`); what runs under it - the music analysis of a short
synthetic drum loop, which compiles or loads every kernel the real analysis uses - is
`music_analysis.warm_up`, and ``python -m offline_tools.music_analysis`` runs it once at setup.
The build's own kernels (:mod:`offline_tools._build_kernels`) are imported under it too
(`import_compiled`).
"""

from __future__ import annotations

import contextlib
import fcntl
import importlib
import os
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType


def lock_path(name: str = "numba-compile") -> Path:
    """The lock file, in the user's cache folder (one lock whatever ``NUMBA_CACHE_DIR`` says).

    Where that folder cannot be made (a read-only or missing home), a per-user file in the system's
    temporary folder serves instead.
    """
    base = Path(os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache")) / "dancebox"
    try:
        base.mkdir(parents=True, exist_ok=True)
    except OSError:
        return Path(tempfile.gettempdir()) / f"dancebox-{name}-{os.getuid()}.lock"
    return base / f"{name}.lock"


@contextlib.contextmanager
def compile_lock(name: str = "numba-compile") -> Iterator[None]:
    """Hold the exclusive compile lock, saying so on stderr when another process has it first.

    ``name`` picks the lock: one per set of kernels sharing cache files (librosa's by default).
    Without a lock file to be had it yields unguarded rather than refuse to analyse the song.
    """
    path = lock_path(name)
    try:
        lock = open(path, "a")
    except OSError as error:
        print(f"cannot open the numba compile lock {path} ({error.strerror}); compiling without it",
              file=sys.stderr, flush=True)
        yield
        return
    with lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            whose = "librosa's" if name == "numba-compile" else "the build's"
            print(f"waiting for another dancebox process to finish compiling {whose} numba kernels "
                  f"(lock {path})", file=sys.stderr, flush=True)
            fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def import_compiled(name: str) -> ModuleType:
    """Import a module of dancebox's own numba kernels under the compile lock, once per process.

    Such a module gives every kernel an explicit signature, so that numba compiles it (or loads it
    from its on-disk cache) during the import: the same race as librosa's kernels. Its own lock,
    though: its cache files are not librosa's, and a build need not wait for a song's analysis.
    """
    module = sys.modules.get(name)
    if module is None:
        with compile_lock("numba-compile-" + name.rsplit(".", 1)[-1].strip("_")):
            module = importlib.import_module(name)
    return module
