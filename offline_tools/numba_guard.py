"""One process at a time compiles librosa's numba kernels.

librosa compiles parts of its beat tracker and peak picking with numba and caches the machine code
on disk (beside the package, or under ``NUMBA_CACHE_DIR``). Two processes compiling the same
generalized ufunc at once can leave a cache whose halves come from different compilations, and
from then on every process that loads it crashes with a segmentation fault (numba issue #10128).
That is what happens on a fresh install when a script builds several songs in parallel.

So the first music analysis in a process runs under an exclusive file lock: it analyses a short
synthetic drum loop, which compiles (or loads) every kernel the real analysis uses, while any other
process waits. Once the cache is written, later processes take the lock only for the ~0.3 s it
takes to load it. ``make setup`` runs this module once so a new box starts with a full cache:

    python -m offline_tools.numba_guard
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np

SR = 22050
_state = {"ready": False, "busy": False}


def lock_path() -> Path:
    """The lock file, in the user's cache folder (one lock whatever ``NUMBA_CACHE_DIR`` says).

    Where that folder cannot be made (a read-only or missing home), a per-user file in the system's
    temporary folder serves instead.
    """
    base = Path(os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache")) / "dancebox"
    try:
        base.mkdir(parents=True, exist_ok=True)
    except OSError:
        return Path(tempfile.gettempdir()) / f"dancebox-numba-compile-{os.getuid()}.lock"
    return base / "numba-compile.lock"


def compile_kernels() -> None:
    """Compile or load librosa's numba kernels in this process, one process at a time."""
    if _state["ready"] or _state["busy"]:
        return
    _state["busy"] = True
    try:
        with _compile_lock():
            _analyse_drum_loop()
        _state["ready"] = True
    finally:
        _state["busy"] = False


@contextlib.contextmanager
def _compile_lock() -> Iterator[None]:
    """Hold the exclusive compile lock, saying so when another process has it first.

    Without a lock file to be had it compiles unguarded rather than refuse to analyse the song.
    """
    path = lock_path()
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
            print(f"waiting for another dancebox process to finish compiling librosa's numba kernels "
                  f"(lock {path})", file=sys.stderr, flush=True)
            fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def _analyse_drum_loop() -> None:
    """Run the real music analysis on 16 s of kick, snare and hi-hat at 120 BPM."""
    import soundfile

    from appliance.errors import AnalysisError

    from .music_analysis import analyse_music

    rng = np.random.default_rng(0)
    y = np.zeros(16 * SR)
    for i, start in enumerate(np.arange(0.1, 15.5, 0.5)):
        at = int(start * SR)
        t = np.arange(int(0.12 * SR)) / SR
        hit = np.sin(2 * np.pi * 60 * t) if i % 2 == 0 else rng.standard_normal(len(t)) * 0.5
        y[at:at + len(t)] += hit * np.exp(-t / 0.04)
        hat = int((start + 0.25) * SR)
        y[hat:hat + 800] += 0.2 * rng.standard_normal(800) * np.exp(-np.arange(800) / 130.0)
    with tempfile.TemporaryDirectory() as folder:
        path = os.path.join(folder, "loop.wav")
        soundfile.write(path, (0.5 * y / np.abs(y).max()).astype(np.float32), SR)
        try:
            analyse_music(path, sr=SR)
        except AnalysisError:
            pass  # a loop has no phrases to find; the kernels ran all the same


def main() -> int:
    # Run as ``python -m`` this file is __main__, a second copy of the module beside the one that
    # music_analysis imports; going through the package keeps one lock state, not a self-deadlock.
    from offline_tools import numba_guard

    numba_guard.compile_kernels()
    print(f"librosa's numba kernels are compiled and cached (lock {lock_path()})", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
