"""The daemon's loop in-process, on a virtual clock: halts and recovery, loops, playlists, buttons,
sensor time, frame budget, command line."""

from __future__ import annotations

import logging
import queue
import socket

import pytest

from appliance import cli
from appliance.audio import VirtualClock
from appliance.daemon import Daemon, FrameStats, SensorLink
from appliance.notify import Notifier
from appliance.sensors import ButtonEvent, Sample, SensorState

from engine_fixtures import synthetic_database

BASE = {"audio.backend": "null", "display.backend": "none", "sensor.url": ["none"], "control.socket": ""}


class _NoReader:
    def stop(self):
        pass


@pytest.fixture(scope="module")
def dbs(tmp_path_factory):
    folder = tmp_path_factory.mktemp("dbs")
    return synthetic_database(folder / "a.dbx"), synthetic_database(folder / "b.dbx", segments=3)


def make(dbs, clock, **overrides) -> Daemon:
    daemon = Daemon(None, {**BASE, "song.database": str(dbs[0]), **overrides}, clock=clock)
    daemon.start()
    return daemon


def run_for(daemon: Daemon, clock: VirtualClock, seconds: float, dt: float = 1 / 30) -> None:
    for _ in range(int(round(seconds / dt))):
        clock.advance(dt)
        daemon.step()


def attach_sensor(daemon: Daemon) -> SensorLink:
    link = SensorLink("test://", _NoReader(), queue.Queue())
    daemon.links.append(link)
    return link


def test_bad_config_halts_sends_ready_and_recovers_when_the_file_is_fixed(tmp_path, dbs):
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    listener.bind(str(tmp_path / "notify.sock"))
    listener.settimeout(2)
    path = tmp_path / "config.toml"
    path.write_text(f'[song]\ndatabase = "{dbs[0]}"\nloop = maybe\n')
    clock = VirtualClock()
    daemon = Daemon(str(path), BASE, clock=clock, notifier=Notifier({"NOTIFY_SOCKET": str(tmp_path / "notify.sock")}))
    try:
        daemon.start()
        message = listener.recv(4096).decode()
        assert message.startswith("READY=1\nSTATUS=halted: bad config") and "not valid TOML" in message
        daemon.step()
        assert daemon.session is None and daemon.halted.startswith("bad config")
        assert daemon.status()["halted"].startswith("bad config")
        path.write_text(f'[song]\ndatabase = "{dbs[0]}"\nloop = true\n')
        daemon.step()  # the file changed: read again
        assert daemon.halted is None and daemon.session is not None
        run_for(daemon, clock, 1.0)
        assert daemon.last_frame.t == pytest.approx(1.0, abs=0.04)
    finally:
        daemon.close()
        listener.close()


def test_missing_database_waits_and_loads_when_it_appears(tmp_path, dbs):
    clock = VirtualClock()
    target = tmp_path / "later.dbx"
    daemon = make(dbs, clock, **{"song.database": str(target)})
    try:
        daemon.step()
        assert "cannot open the song database" in daemon.halted and daemon.last_frame is None
        target.write_bytes(dbs[0].read_bytes())
        daemon.step()
        assert daemon.halted is None and daemon.session.name == "synthetic"
    finally:
        daemon.close()


def test_song_loops_and_the_dance_follows_the_clock(dbs):
    clock = VirtualClock()
    daemon = make(dbs, clock)
    try:
        duration = daemon.session.player.duration
        run_for(daemon, clock, duration - 0.5)
        late = daemon.last_frame.t
        run_for(daemon, clock, 1.0)
        assert late > duration - 0.6 and daemon.last_frame.t < 0.6  # started again from the top
        assert daemon.last_frame.t == daemon.session.player.position()
    finally:
        daemon.close()


def test_without_loop_the_song_waits_for_the_start_button(dbs):
    clock = VirtualClock()
    daemon = make(dbs, clock, **{"song.loop": False})
    link = attach_sensor(daemon)
    try:
        run_for(daemon, clock, daemon.session.player.duration + 0.5)
        assert daemon.waiting_for_start and "waiting for start" in daemon.status_line()
        held = daemon.last_frame
        run_for(daemon, clock, 0.5)
        assert daemon.last_frame is held  # the pose holds, nothing is recorded twice
        link.queue.put(ButtonEvent(1.0, "A", True))
        run_for(daemon, clock, 0.5)
        assert not daemon.waiting_for_start and daemon.last_frame.t == pytest.approx(0.5, abs=0.04)
    finally:
        daemon.close()


def test_playlist_moves_on_to_the_next_song(dbs):
    clock = VirtualClock()
    daemon = make(dbs, clock, **{"song.playlist": [str(dbs[0]), str(dbs[1])]})
    try:
        assert daemon.session.database == str(dbs[0])
        run_for(daemon, clock, daemon.session.player.duration + 0.2)
        assert daemon.session.database == str(dbs[1]) and daemon.session.player.duration == pytest.approx(6.0)
        run_for(daemon, clock, 6.2)
        assert daemon.session.database == str(dbs[0])  # loop = true: round again
    finally:
        daemon.close()


def test_buttons_reach_the_engine(dbs):
    clock = VirtualClock()
    daemon = make(dbs, clock)
    link = attach_sensor(daemon)
    alpha, beta = daemon.session.engine.settings.alpha, daemon.session.engine.settings.beta
    try:
        link.queue.put(ButtonEvent(0.0, "plus", True))
        link.queue.put(ButtonEvent(0.1, "plus", False))  # releases do nothing
        daemon.step()
        assert daemon.session.engine.settings.alpha == pytest.approx(1.25 * alpha)
        assert daemon.session.engine.settings.beta == pytest.approx(1.25 * beta)
        link.queue.put(ButtonEvent(0.2, "minus", True))
        link.queue.put(ButtonEvent(0.3, "minus", True))
        daemon.step()
        assert daemon.config["engine.alpha"] == pytest.approx(0.8 * alpha)
        run_for(daemon, clock, 2.0)
        link.queue.put(ButtonEvent(0.4, "A", True))  # start: from the top
        daemon.step()
        assert daemon.last_frame.t < 0.05
    finally:
        daemon.close()


def test_sensor_samples_arrive_on_song_time(dbs):
    clock = VirtualClock()
    daemon = make(dbs, clock)
    link = attach_sensor(daemon)
    pushed = []
    engine = daemon.session.engine
    original = engine.push_samples
    engine.push_samples = lambda s: (pushed.append(s.copy()), original(s))
    try:
        link.queue.put(SensorState(0.0, "connected", ""))
        run_for(daemon, clock, 1.0)
        assert daemon.sensors.present
        # The device's own clock is at 500 s; its spacing is kept, anchored at the song's 1.0 s.
        for k in range(10):
            link.queue.put(Sample(500.0 + k * 0.01, 0.0, 1.0, 0.0))
        run_for(daemon, clock, 0.1, dt=0.1)
        times = pushed[-1][:, 0]
        assert times[-1] == pytest.approx(daemon.session.player.position(), abs=1e-9)
        assert times[1] - times[0] == pytest.approx(0.01)
        link.queue.put(SensorState(2.0, "waiting", "gone"))
        daemon.step()
        assert not daemon.sensors.present and link.offset is None  # re-anchored when it returns
    finally:
        daemon.close()


def test_frames_over_budget_are_counted_and_logged(caplog):
    stats = FrameStats(30.0)
    with caplog.at_level(logging.WARNING, logger="dancebox.daemon"):
        stats.record(0.010, now=stats._log_at - 1)
        stats.record(0.050, now=stats._log_at - 0.5)
        stats.record(0.070, now=stats._log_at + 0.1)
    assert stats.frames == 3 and stats.over_budget == 2
    assert "2 frames over the 33.3 ms budget" in caplog.text and "worst 70.0 ms" in caplog.text


def test_command_line_typos_are_reported_before_starting(capsys):
    assert cli.main(["run", "--snapshot-every", "-3", "--duration", "0"]) == 2
    err = capsys.readouterr().err
    assert "command line" in err and "display.snapshot_every" in err and "below the minimum 0" in err


def test_the_watchdog_is_widened_until_the_first_dancer_frame_and_for_a_load(tmp_path, dbs):
    """A software renderer's first frame (shader compilation) outlasts WatchdogSec=10: without
    the widened watchdog systemd kills the daemon in it, and again after every restart."""
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    listener.bind(str(tmp_path / "notify.sock"))
    listener.settimeout(2)
    env = {"NOTIFY_SOCKET": str(tmp_path / "notify.sock"), "WATCHDOG_USEC": "10000000"}
    daemon = Daemon(None, {**BASE, "song.database": str(dbs[0])}, notifier=Notifier(env))
    try:
        daemon.run(duration=0.5)
        messages = []
        listener.settimeout(0.2)
        while True:
            try:
                messages.append(listener.recv(4096).decode())
            except TimeoutError:
                break
        widen = [i for i, m in enumerate(messages) if "WATCHDOG_USEC=300000000" in m]
        restore = [i for i, m in enumerate(messages) if "WATCHDOG_USEC=10000000" in m]
        # Widened once for the first frame (which has the dancer), restored right after it.
        assert len(widen) == 1 and len(restore) == 1 and widen[0] < restore[0]
        assert messages[0].startswith("READY=1") and widen[0] > 0
        daemon.notifier = Notifier(env)
        assert daemon.load(str(dbs[1]))["ok"]
        got = [listener.recv(4096).decode(), listener.recv(4096).decode()]
        assert "WATCHDOG_USEC=300000000" in got[0] and "WATCHDOG_USEC=10000000" in got[1]
    finally:
        listener.close()


def test_ctl_load_of_the_file_already_playing_does_not_open_it_again(tmp_path, dbs):
    """A deploy links current.dbx; the halted box opens it by itself, then the deploy's `ctl load`
    arrives: the same file is not opened a second time (on a slow box a minute with no sound)."""
    link = tmp_path / "current.dbx"
    link.symlink_to(dbs[0])
    clock = VirtualClock()
    daemon = make(dbs, clock, **{"song.database": str(link)})
    try:
        opens = daemon.playlist.reopens
        reply = daemon.load(str(link))
        assert reply["ok"] and reply.get("already_playing") and daemon.playlist.reopens == opens
        assert daemon.load(str(dbs[0]))["already_playing"]  # the link's target is the same file
        link.unlink()
        link.symlink_to(dbs[1])  # the next deploy: a different file behind the same name
        reply = daemon.load(str(link))
        assert reply["ok"] and "already_playing" not in reply and daemon.playlist.reopens == opens + 1
    finally:
        daemon.close()
