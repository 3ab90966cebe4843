"""Music analysis compiles librosa's numba kernels one process at a time (numba issue #10128)."""

from __future__ import annotations

import fcntl
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from offline_tools import numba_guard


def test_a_second_process_waits_for_the_compile_lock_then_succeeds(tmp_path):
    # The cache itself stays this test worker's (NUMBA_CACHE_DIR from conftest), so the kernels load
    # rather than compile; only the lock moves to a private folder that this test holds.
    env = dict(os.environ, XDG_CACHE_HOME=str(tmp_path))
    lock_file = tmp_path / "dancebox" / "numba-compile.lock"
    lock_file.parent.mkdir()
    with open(lock_file, "a") as held:
        fcntl.flock(held, fcntl.LOCK_EX)
        process = subprocess.Popen([sys.executable, "-m", "offline_tools.music_analysis"], env=env,
                                   stderr=subprocess.PIPE, text=True)
        waiting = process.stderr.readline()
        assert "waiting for another dancebox process" in waiting and str(lock_file) in waiting
        time.sleep(0.5)
        assert process.poll() is None  # still blocked while the lock is held
    _, rest = process.communicate(timeout=300)
    assert process.returncode == 0, rest
    assert "compiled and cached" in rest


def test_lock_lives_in_the_user_cache_folder(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert numba_guard.lock_path() == tmp_path / "dancebox" / "numba-compile.lock"
    assert (tmp_path / "dancebox").is_dir()


def test_an_unwritable_cache_folder_falls_back_to_the_temporary_folder(tmp_path, monkeypatch):
    blocked = tmp_path / "not-a-folder"
    blocked.write_text("a file where the cache folder should be")
    monkeypatch.setenv("XDG_CACHE_HOME", str(blocked))
    path = numba_guard.lock_path()
    assert path.parent == Path(tempfile.gettempdir()) and str(os.getuid()) in path.name
