"""Each fault of the fault table, in-process on a virtual clock: the loop goes on, status names
the cause, and the daemon recovers by itself once the cause is fixed (the real process is in
tests/hil/test_fault_table.py)."""

from __future__ import annotations

import logging
import queue

import numpy as np
import pytest

from appliance.audio import VirtualClock
from appliance.daemon import Daemon, SensorLink
from appliance.sensors import Sample, SensorState

from engine_fixtures import synthetic_database
from fault_fixtures import (flipped_dtype_database, old_format_database, song_database, wrong_contents_database,
                            write_wav)

BASE = {"audio.backend": "null", "display.backend": "none", "sensor.url": ["none"], "control.socket": ""}


class _NoReader:
    def stop(self):
        pass


@pytest.fixture(scope="module")
def db(tmp_path_factory):
    return synthetic_database(tmp_path_factory.mktemp("db") / "a.dbx")


def run_for(daemon: Daemon, clock: VirtualClock, seconds: float, dt: float = 1 / 30) -> None:
    for _ in range(int(round(seconds / dt))):
        clock.advance(dt)
        daemon.step()


def make(clock, path=None, **overrides) -> Daemon:
    daemon = Daemon(path, {**BASE, **overrides}, clock=clock)
    daemon.start()
    return daemon


def test_a_missing_song_file_halts_and_the_song_starts_when_it_appears(db, tmp_path):
    song = tmp_path / "song.wav"
    paired = song_database(db, tmp_path / "paired.dbx", write_wav(tmp_path / "made.wav"))
    clock = VirtualClock()
    daemon = make(clock, **{"song.database": str(paired), "song.song_file": str(song)})
    try:
        run_for(daemon, clock, 0.2)
        assert "song_file" in daemon.halted and "does not exist" in daemon.status()["halted"]
        (tmp_path / "made.wav").rename(song)
        run_for(daemon, clock, 0.2)  # the watched file appeared: tried at once, not in 30 s
        assert daemon.halted is None and daemon.session.song_file == str(song)
    finally:
        daemon.close()


@pytest.mark.parametrize("damage, why", [(flipped_dtype_database, "checksum mismatch"),
                                         (wrong_contents_database, "a transition points to no candidate"),
                                         (old_format_database, "current.dbx: database format version 1 is older "
                                                               "than this dancebox's 2")])
def test_a_damaged_database_halts_and_a_new_one_is_picked_up(db, tmp_path, damage, why):
    target = damage(db, tmp_path / "current.dbx")
    clock = VirtualClock()
    daemon = make(clock, **{"song.database": str(target)})
    try:
        run_for(daemon, clock, 0.2)
        assert why in daemon.status()["halted"]
        if damage is old_format_database:  # the daemon stays up and says how to fix it
            assert "rebuild it with dancebox-build db" in daemon.status()["halted"]
        target.write_bytes(db.read_bytes())  # a new database is deployed
        run_for(daemon, clock, 0.2)
        assert daemon.halted is None and daemon.session is not None
    finally:
        daemon.close()


def test_an_engine_fault_holds_the_pose_keeps_the_song_and_retries_at_the_next_beat(db, caplog):
    clock = VirtualClock()
    daemon = make(clock, **{"song.database": str(db)})
    try:
        run_for(daemon, clock, 2.0)
        engine, opens = daemon.session.engine, daemon.playlist.reopens
        real_frame, calls = engine.frame, []

        def failing(t):
            calls.append(t)
            raise FloatingPointError("injected")

        engine.frame = failing
        held = daemon.last_frame
        with caplog.at_level(logging.ERROR, logger="dancebox.daemon"):
            run_for(daemon, clock, 2.0)
        assert daemon.last_frame is held and daemon.session.engine is engine  # no reopen, pose held
        assert daemon.playlist.reopens == opens and daemon.session.player.position() == pytest.approx(4.0, abs=0.05)
        assert 3 <= len(calls) <= 6  # tried at each beat (0.5 s apart), not every frame
        assert np.all(np.diff(calls) > 0.2) and np.all(np.diff(calls)[1:] > 0.4)  # beat to beat
        assert "FloatingPointError: injected" in daemon.status()["engine_error"]
        assert len([r for r in caplog.records if "injected" in r.getMessage()]) == 1  # logged once
        engine.frame = real_frame
        run_for(daemon, clock, 0.6)
        assert daemon.last_frame is not held and daemon.last_frame.t == pytest.approx(4.6, abs=0.05)
        assert daemon.status()["engine_error"] is None  # the song went on from where it was
    finally:
        daemon.close()


def test_bad_samples_are_dropped_and_counted(db):
    clock = VirtualClock()
    daemon = make(clock, **{"song.database": str(db)})
    link = SensorLink("test://", _NoReader(), queue.Queue())
    daemon.links.append(link)
    pushed = []
    original = daemon.session.engine.push_samples
    daemon.session.engine.push_samples = lambda s: (pushed.append(s.copy()), original(s))
    try:
        link.queue.put(SensorState(0.0, "connected", ""))
        for k in range(30):
            link.queue.put(Sample(k * 0.01, 1e308, 1e308, 1e308) if k % 3 else Sample(k * 0.01, 0.0, 1.0, 0.0))
        link.queue.put(Sample(0.31, float("nan"), 0.0, 1.0))
        link.queue.put(Sample(0.32, 0.0, 17.0, 0.0))  # beyond any supported device's range
        run_for(daemon, clock, 0.1)
        assert sum(len(p) for p in pushed) == 10 and all(np.abs(p[:, 1:]).max() <= 1.0 for p in pushed)
        status = daemon.status()
        assert status["samples_dropped"] == 22 and status["sensors"][0]["dropped"] == 22
        assert daemon.halted is None and daemon.status()["engine_error"] is None
    finally:
        daemon.close()


def test_a_bad_config_value_halts_at_start_and_is_refused_on_reload(db, tmp_path):
    path = tmp_path / "config.toml"
    good = f'[song]\ndatabase = "{db}"\n'
    path.write_text(good + "[engine]\nrecent_count = inf\n")
    clock = VirtualClock()
    daemon = make(clock, str(path))
    try:
        daemon.step()
        assert "recent_count: expected a finite number, got inf" in daemon.halted
        path.write_text(good)
        run_for(daemon, clock, 0.1)
        assert daemon.halted is None and daemon.session is not None
        for bad in ("[engine]\nshortlist = inf\n", '[song]\nsong_file = "/tmp/a\\u0000b.wav"\n',
                    "[audio]\nlatency = " + "9" * 400 + "\n", "[song]\nplaylist = " + "[" * 3000 + "]" * 3000 + "\n"):
            path.write_text(good + bad)
            daemon.request_reload()  # SIGHUP
            run_for(daemon, clock, 0.1)
            assert daemon.halted is None and daemon.session is not None, bad
            assert "reload refused" in daemon.status()["notes"][-1]
    finally:
        daemon.close()


def test_ctl_load_with_a_nul_is_refused_and_the_retry_does_no_harm(db):
    clock = VirtualClock()
    daemon = make(clock, **{"song.database": str(db)})
    try:
        reply = daemon.load("/tmp/a\0b.dbx")
        assert not reply["ok"] and "NUL" in reply["error"]
        run_for(daemon, clock, 31.0, dt=0.5)  # past the 30 s retry
        assert daemon.halted is None and daemon.session.database == str(db)
    finally:
        daemon.close()


def test_a_sensor_url_that_cannot_be_used_is_shown_and_retried(db, tmp_path):
    take = tmp_path / "take.jsonl"
    take.write_text('{"format": "dancebox-sensor-take", "version": 1, "transport": "hid", "vendor_id": "zz"}\n')
    clock = VirtualClock()
    daemon = make(clock, **{"song.database": str(db), "sensor.url": [f"replay://{take}"]})
    try:
        daemon.step()
        status = daemon.status()
        assert "vendor_id must be 1 to 4 hex digits" in status["sensor_error"] and status["halted"] is None
        take.write_text('{"format": "dancebox-sensor-take", "version": 1, "transport": "hid"}\n')
        daemon.sensors.links[0].retry_at = 0.0  # the retry, without waiting for it
        daemon.step()
        assert daemon.status()["sensor_error"] is None and daemon.links[0].reader is not None
    finally:
        daemon.close()


def test_a_part_that_throws_is_degraded_and_the_loop_goes_on(db):
    clock = VirtualClock()
    daemon = make(clock, **{"song.database": str(db)})
    try:
        def broken(scene):
            raise KeyError("no such GL thing")
        daemon.screen.display.draw = broken
        run_for(daemon, clock, 0.5)
        status = daemon.status()
        assert "KeyError" in status["display_error"] and status["display"] == "none"
        assert daemon.halted is None and daemon.last_frame.t == pytest.approx(0.5, abs=0.05)
        assert "KeyError" in daemon.status_line()
    finally:
        daemon.close()


def test_status_names_a_config_file_only_when_one_was_read(tmp_path, db):
    clock = VirtualClock()
    missing = str(tmp_path / "nowhere.toml")
    daemon = Daemon(missing, {**BASE, "song.database": str(db)}, clock=clock, config_missing_ok=True)
    daemon.start()
    try:
        assert daemon.status()["config"] == f"defaults ({missing} does not exist)"
    finally:
        daemon.close()
    present = tmp_path / "c.toml"
    present.write_text(f'[song]\ndatabase = "{db}"\n')
    daemon = make(clock, str(present))
    try:
        assert daemon.status()["config"] == str(present)
    finally:
        daemon.close()
