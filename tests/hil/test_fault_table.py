"""The fault table on the real process: ``dancebox run`` as systemd runs it (sd_notify, watchdog,
$STATE_DIRECTORY), faults made as an operator or a device makes them. For each: the process stays
up, READY=1 and WATCHDOG=1 go on, ``ctl status`` names the cause, and it recovers by itself once
the cause is fixed. One process serves a chain of faults (the suite stays fast)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import pytest

from daemon_rig import REPO, DaemonProcess, line_take, replace_file
from engine_fixtures import synthetic_database
from fault_fixtures import flipped_dtype_database, song_database, wrong_contents_database, write_wav

pytestmark = [pytest.mark.hil, pytest.mark.slow]


def config(db, *, song_file: str = "", extra: str = "") -> str:
    return (f'[song]\ndatabase = "{db}"\nsong_file = "{song_file}"\n[sensor]\nurl = "none"\n'
            f'[control]\ngroup = ""\n{extra}')


@pytest.fixture(scope="module")
def good_db(tmp_path_factory):
    return synthetic_database(tmp_path_factory.mktemp("src") / "good.dbx", segments=8)


def test_faults_at_start_halt_with_the_cause_and_each_fix_is_picked_up(tmp_path, good_db):
    """Bad config value -> damaged database -> wrong contents -> missing song file -> dancing."""
    current = tmp_path / "current.dbx"
    flipped_dtype_database(good_db, current)
    daemon = DaemonProcess(tmp_path, config(current, extra="[engine]\nrecent_count = inf\n"))
    try:
        _, status = daemon.wait_status(lambda s: s["halted"] is not None)
        assert "recent_count: expected a finite number, got inf" in status["halted"]
        assert daemon.notify.wait_ready(), "READY=1 is sent while halted (no crash loop)"

        daemon.rewrite_config(config(current), hup=False)  # the fix alone is enough: the file is watched
        _, status = daemon.wait_status(lambda s: "checksum mismatch" in (s["halted"] or ""))

        replace_file(current, wrong_contents_database(good_db, tmp_path / "w.dbx").read_bytes())
        took, status = daemon.wait_status(lambda s: "inconsistent contents" in (s["halted"] or ""))
        assert "a transition points to no candidate" in status["halted"] and took < 5

        song = tmp_path / "song.wav"
        paired = song_database(good_db, tmp_path / "paired.dbx", write_wav(tmp_path / "made.wav"))
        daemon.rewrite_config(config(paired, song_file=str(song)))  # SIGHUP while halted: try again
        _, status = daemon.wait_status(lambda s: "does not exist" in (s["halted"] or ""))
        assert "song_file" in status["halted"]

        os.replace(tmp_path / "made.wav", song)
        took, status = daemon.wait_status(lambda s: s["halted"] is None and s["playing"])
        assert took < 5 and status["song"] == "synthetic"
        assert daemon.notify.longest_watchdog_gap() < 2.0
    finally:
        assert daemon.stop() == 0


@pytest.fixture(scope="module")
def dancing(tmp_path_factory, good_db):
    """One healthy daemon shared by the faults that happen while it dances."""
    folder = tmp_path_factory.mktemp("box")
    current = folder / "current.dbx"
    current.write_bytes(good_db.read_bytes())
    daemon = DaemonProcess(folder, config(current))
    daemon.wait_status(lambda s: s["playing"])
    yield daemon
    gap = daemon.notify.longest_watchdog_gap()
    assert daemon.stop() == 0
    assert gap < 2.0, f"the watchdog went quiet for {gap:.1f} s"


def _still_dancing(daemon, before: dict) -> dict:
    """The song plays on from where it was (a loop aside), nothing halted."""
    status = daemon.status()
    assert daemon.alive() and status["halted"] is None and status["playing"]
    assert status["song_opens"] == before["song_opens"], "the song was reopened"
    return status


def test_bad_reloads_are_refused_and_the_song_plays_on(dancing):
    before = dancing.status()
    good = dancing.config.read_text()
    for bad in ("[engine]\nshortlist = inf\n", '[outputs]\nbvh_record = "/tmp/a\\u0000b"\n',
                "[audio]\nlatency = " + "9" * 400 + "\n", "[display]\nfps = " + "[" * 3000 + "]" * 3000 + "\n"):
        notes = len(dancing.status()["notes"])
        dancing.rewrite_config(good + bad)
        dancing.wait_status(lambda s: any("reload refused" in n for n in s["notes"]) and
                            (len(s["notes"]) > notes or len(s["notes"]) == 4))
        _still_dancing(dancing, before)
        dancing.rewrite_config(good)  # and back
        dancing.wait_status(lambda s: s["halted"] is None)


def test_bad_databases_and_paths_over_the_socket_are_refused(dancing, good_db):
    before = dancing.status()
    folder = dancing.folder
    flipped = flipped_dtype_database(good_db, folder / "flipped.dbx")
    wrong = wrong_contents_database(good_db, folder / "wrong.dbx")
    for path, why in ((flipped, "checksum mismatch"), (wrong, "a transition points to no candidate"),
                      (folder / "a\0b.dbx", "NUL"), ("/etc/passwd", "is outside")):
        reply = dancing.ctl("load", path=str(path))
        assert not reply["ok"] and why in reply["error"] and "root:" not in reply["error"]
    for key, value in (("outputs.bvh_record", "/tmp/dancebox-anywhere"), ("control.socket", "/tmp/x.sock"),
                       ("sensor.url", "replay:///etc/passwd")):
        reply = dancing.ctl("set", key=key, value=value)
        assert not reply["ok"] and ("is outside" in reply["error"] or "cannot be changed" in reply["error"])
    assert not os.path.exists("/tmp/dancebox-anywhere")
    _still_dancing(dancing, before)


def test_an_unusable_take_is_named_and_its_fix_is_read_within_two_seconds(dancing):
    take = dancing.folder / "remote.jsonl"
    take.write_text('{"format": "dancebox-sensor-take", "version": 1, "transport": "serial", "baud": "fast"}\n')
    reply = dancing.ctl("set", key="sensor.url", value=f"replay://{take}")
    assert not reply["ok"] and "baud must be a whole number" in reply["error"]
    # Status is rebuilt once per frame: the reply may come before the frame that publishes it.
    dancing.wait_status(lambda s: "baud" in (s["sensor_error"] or ""), timeout=5)
    line_take(take, [b"0.0,0.0,1.0\n"] * 3000)
    took, status = dancing.wait_status(lambda s: s["sensor_error"] is None and s["sensor_present"], timeout=10)
    assert took < 3.0  # retried every second, then connected
    dancing.ctl("set", key="sensor.url", value="none")


def test_an_imu_printing_huge_numbers_is_dropped_and_the_song_never_jumps_back(dancing):
    before = dancing.status()
    take = line_take(dancing.folder / "huge.jsonl", [b"1e308,1e308,1e308\n", b"0.1,0.0,1.0\n"] * 1500)
    assert dancing.ctl("set", key="sensor.url", value=f"replay://{take}")["ok"]
    positions = []
    for _ in range(20):
        status = dancing.status()
        positions.append((status["position"], status["duration"]))
        time.sleep(0.1)
    assert status["samples_dropped"] > 20 and status["engine_error"] is None
    jumps = [b[0] - a[0] for a, b in zip(positions, positions[1:])]
    assert all(j >= 0 or a[0] > a[1] - 1.0 for j, a in zip(jumps, positions))  # back only at the song's end
    _still_dancing(dancing, before)
    dancing.ctl("set", key="sensor.url", value="none")


def test_the_control_socket_holds_under_a_flood(dancing):
    import socket as sockets
    import threading

    rss = dancing.rss_mb()
    with sockets.socket(sockets.AF_UNIX) as client:  # 8 MiB without a newline
        client.connect(dancing.socket)
        client.settimeout(10)
        try:
            for _ in range(128):
                client.sendall(b"x" * 65536)
        except (BrokenPipeError, ConnectionResetError):
            pass
        reply = client.makefile("rb").readline()
    assert b"request longer than" in reply
    replies, errors = [], []

    def one():
        try:
            replies.append(dancing.status())
        except Exception as exc:
            errors.append(exc)

    threads = [threading.Thread(target=one) for _ in range(300)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert not errors and len(replies) == 300
    assert dancing.rss_mb() < rss + 30
    result = subprocess.run([sys.executable, "-m", "appliance", "ctl", "status", "--json", "--socket",
                             dancing.socket], cwd=REPO, capture_output=True, text=True, timeout=30)
    assert result.returncode == 0 and json.loads(result.stdout)["config"] == str(dancing.config)
