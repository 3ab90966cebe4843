"""The daemon end to end, as systemd runs it: a subprocess with a replayed Wii Remote take, the null
audio clock and the offscreen EGL display, talking sd_notify to a real AF_UNIX datagram socket.

Shows: READY=1 (within 2 s, with a database for a 90 s song) and WATCHDOG=1 arrive; PNG frames show
a figure that moves; ``dancebox ctl status --json`` answers; the take's gap (remote gone) and its
return are survived; librosa and scipy are never imported; a corrupt database gives a halted state
in STATUS= and ctl status instead of an exit, and the daemon recovers when the file is fixed.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from daemon_rig import NotifyListener
from display_helpers import decode_png, figure_mask
from engine_fixtures import real_database

pytestmark = [pytest.mark.hil, pytest.mark.slow]

REPO = Path(__file__).resolve().parents[2]
TAKE = REPO / "tests" / "data" / "wiimote_wrist_gap.jsonl"
PYTHON = sys.executable


class LogWatcher:
    """Reads the daemon's stderr in a thread; waiters block until a line matches."""

    def __init__(self, stream):
        self.lines: list[str] = []
        self.changed = threading.Condition()
        self._thread = threading.Thread(target=self._run, args=(stream,), daemon=True)
        self._thread.start()

    def _run(self, stream) -> None:
        for raw in stream:
            with self.changed:
                self.lines.append(raw.decode(errors="replace").rstrip("\n"))
                self.changed.notify_all()

    def wait_for(self, pattern: str, timeout: float, after: int = 0) -> int:
        """Index of the first line from `after` on that matches `pattern`."""
        regex = re.compile(pattern)
        deadline = time.monotonic() + timeout
        with self.changed:
            while True:
                for i in range(after, len(self.lines)):
                    if regex.search(self.lines[i]):
                        return i
                left = deadline - time.monotonic()
                assert left > 0, f"no log line /{pattern}/ within {timeout} s:\n" + "\n".join(self.tail())
                self.changed.wait(left)

    def tail(self, n: int = 30) -> list[str]:
        return [l for l in self.lines if "import time:" not in l][-n:]

    def join(self) -> None:
        self._thread.join(5)


@pytest.fixture(scope="module")
def song_db(tmp_path_factory, mocap_files) -> Path:
    """A database for a 90 s song from real mocap (the startup-time claim is for that size)."""
    return real_database(tmp_path_factory.mktemp("db") / "song90.dbx", mocap_files[:3], seconds=90.0)


def start_daemon(tmp_path: Path, notify: NotifyListener, *args: str) -> tuple[subprocess.Popen, LogWatcher]:
    env = dict(os.environ, NOTIFY_SOCKET=notify.path, WATCHDOG_USEC="2000000", PYTHONUNBUFFERED="1")
    env.pop("JOURNAL_STREAM", None)
    env.pop("INVOCATION_ID", None)
    # -X importtime lists every module the process imports, all its life: the librosa/scipy check.
    command = [PYTHON, "-X", "importtime", "-m", "appliance", "run", "--config", str(tmp_path / "none.toml"),
               "--audio", "null", "--display", "offscreen", "--width", "320", "--height", "240",
               "--socket", str(tmp_path / "ctl.sock"), *args]
    (tmp_path / "none.toml").write_text("# all defaults; the command line says the rest\n")
    proc = subprocess.Popen(command, cwd=REPO, env=env, stdin=subprocess.DEVNULL,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    return proc, LogWatcher(proc.stderr)


def ctl_status(tmp_path: Path) -> dict:
    result = subprocess.run([PYTHON, "-m", "appliance", "ctl", "--socket", str(tmp_path / "ctl.sock"),
                             "--json", "status"], cwd=REPO, capture_output=True, timeout=20)
    assert result.returncode == 0, result.stderr.decode()
    return json.loads(result.stdout)


def stage_mask(image: np.ndarray) -> np.ndarray:
    """The figure's pixels, leaving out the status line (top) and the meters (bottom)."""
    mask = figure_mask(image)
    h = image.shape[0]
    mask[: int(0.1 * h)] = False
    mask[int(0.8 * h):] = False
    return mask


def test_daemon_dances_to_a_replayed_remote(tmp_path, song_db):
    notify = NotifyListener(tmp_path / "notify.sock")
    snapshots = tmp_path / "frames"
    spawned = time.monotonic()
    proc, log = start_daemon(tmp_path, notify, "--db", str(song_db), "--sensor", f"replay://{TAKE}",
                             "--snapshot-dir", str(snapshots), "--snapshot-every", "10", "--duration", "9")
    try:
        ready_at, _ = notify.wait_for(lambda m: m == "READY=1", timeout=15)
        startup = ready_at - spawned
        print(f"startup to READY=1: {startup:.2f} s (90 s song database, offscreen display, replayed remote)")
        # The claim is 2 s (bench/bench_daemon.py measures 0.4-0.8 s on an idle machine); the
        # suite runs tests side by side on 2 cores, so this guard leaves room for that.
        assert startup < 4.0

        # The take: remote connects, goes away at 2.0 s, comes back at 2.6 s, plays out at 4.5 s.
        first = log.wait_for(r"dancebox\.daemon: sensor present", timeout=10)
        gone = log.wait_for(r"dancebox\.daemon: sensor absent", timeout=10, after=first)
        back = log.wait_for(r"dancebox\.daemon: sensor present", timeout=10, after=gone)
        assert "replayed remote went away" in "\n".join(log.lines[first:back])
        assert proc.poll() is None, "the daemon must survive the remote's gap"

        status = ctl_status(tmp_path)
        assert status["ok"] and status["song"] == "steady-120bpm" and status["halted"] is None
        assert status["position"] > 0 and status["playing"] and status["fps"] > 0
        assert status["sensors"][0]["samples"] > 0
        assert 0.0 <= status["user_intensity"] <= 1.0 and 0.0 <= status["motion_intensity"] <= 1.0

        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        log.join()
        notify.close()

    lines = notify.lines()
    assert lines[0] == "READY=1"
    assert lines.count("WATCHDOG=1") >= 5, lines
    assert any(l.startswith("STATUS=steady-120bpm") and "fps" in l for l in lines), lines
    assert lines[-1] == "STOPPING=1"

    imported = [l for l in log.lines if re.search(r"\|\s+(librosa|scipy|numba)(\.|\s*$)", l)]
    assert not imported, f"the daemon imported heavy analysis modules: {imported[:3]}"
    summary = [l for l in log.lines if "stopping after" in l]
    assert summary, log.tail()
    frames, over = map(int, re.search(r"after (\d+) frames \((\d+) over budget", summary[0]).groups())
    assert frames > 150, summary  # ~9 s at 30 fps on this machine's software renderer

    pngs = sorted(snapshots.glob("frame-*.png"))
    assert len(pngs) >= 10
    masks = [stage_mask(decode_png(p.read_bytes())) for p in pngs]
    sizes = [int(m.sum()) for m in masks]
    assert min(sizes) > 300, f"figure pixels per frame: {sizes}"
    moved = [int((a ^ b).sum()) for a, b in zip(masks, masks[1:])]
    assert np.median(moved) > 100, f"pixels changed between snapshots: {moved}"


def test_corrupt_database_halts_without_exiting_and_recovers(tmp_path, song_db):
    good = song_db.read_bytes()
    db = tmp_path / "song.dbx"
    damaged = bytearray(good)
    damaged[len(damaged) // 2] ^= 0xFF
    db.write_bytes(bytes(damaged))
    notify = NotifyListener(tmp_path / "notify.sock")
    proc, log = start_daemon(tmp_path, notify, "--db", str(db), "--sensor", "none",
                             "--snapshot-dir", str(tmp_path / "frames"), "--snapshot-every", "5")
    try:
        notify.wait_for(lambda m: m == "READY=1", timeout=15)  # READY anyway: no crash loop
        notify.wait_for(lambda m: m.startswith("STATUS=halted:") and "checksum mismatch" in m, timeout=10)
        status = ctl_status(tmp_path)
        assert status["ok"] and status["song"] is None
        assert "checksum mismatch" in status["halted"] and str(db) in status["halted"]
        notify.wait_for(lambda m: m == "WATCHDOG=1", timeout=5)  # the halted loop is alive
        assert proc.poll() is None

        # Fix it the way deploy does: a complete new file renamed into place.
        fixed = tmp_path / "song.dbx.new"
        fixed.write_bytes(good)
        os.replace(fixed, db)
        notify.wait_for(lambda m: m.startswith("STATUS=steady-120bpm"), timeout=10)
        assert ctl_status(tmp_path)["halted"] is None

        (tmp_path / "none.toml").write_text("[engine]\nalpha = 2.5\n")
        proc.send_signal(signal.SIGHUP)  # systemctl reload
        log.wait_for(r"config reloaded", timeout=10)
        (tmp_path / "none.toml").write_text("[engine]\nalpha = 25.0\n")
        proc.send_signal(signal.SIGHUP)
        log.wait_for(r"reload refused, keeping the running config: .*none.toml: line 2: engine.alpha", timeout=10)
        assert proc.poll() is None and ctl_status(tmp_path)["halted"] is None

        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        log.join()
        notify.close()
    assert list((tmp_path / "frames").glob("*.png")), "the halted message is drawn too"
