"""OSC show control over real UDP on loopback: start, stop, next song, intensity override, gain;
off by default, bound to the configured interface, senders outside allow_from ignored."""

from __future__ import annotations

import socket
import time

import pytest
from pythonosc.udp_client import SimpleUDPClient

from appliance.audio import VirtualClock
from appliance.daemon import Daemon
from appliance.osc_control import interface_address, parse_message

from engine_fixtures import synthetic_database

BASE = {"audio.backend": "null", "display.backend": "none", "sensor.url": ["none"], "control.socket": ""}


def free_port() -> int:
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    return port


@pytest.fixture(scope="module")
def dbs(tmp_path_factory):
    folder = tmp_path_factory.mktemp("dbs")
    return synthetic_database(folder / "a.dbx"), synthetic_database(folder / "b.dbx", segments=3)


def run_for(daemon: Daemon, clock: VirtualClock, seconds: float, dt: float = 1 / 30) -> None:
    for _ in range(int(round(seconds / dt))):
        clock.advance(dt)
        daemon.step()


def deliver(daemon: Daemon, client: SimpleUDPClient, address: str, *args) -> None:
    """Send one message and let the main loop act on it."""
    osc = daemon.installation.osc
    before = osc.received + osc.rejected
    client.send_message(address, list(args) if args else [])
    deadline = time.monotonic() + 5
    while osc.received + osc.rejected == before and time.monotonic() < deadline:
        time.sleep(0.01)
    daemon.step()


def test_off_by_default():
    daemon = Daemon(None, dict(BASE), clock=VirtualClock())
    try:
        daemon.start()
        assert daemon.status()["osc_input"]["listening"] is None
    finally:
        daemon.close()


def test_show_control_messages_steer_the_dance(dbs):
    clock = VirtualClock()
    port = free_port()
    daemon = Daemon(None, {**BASE, "song.playlist": [str(dbs[0]), str(dbs[1])], "osc_input.enabled": True,
                           "osc_input.bind": "lo", "osc_input.port": port}, clock=clock)
    client = SimpleUDPClient("127.0.0.1", port)
    try:
        daemon.start()
        assert daemon.status()["osc_input"]["listening"] == f"127.0.0.1:{port}"  # "lo" is 127.0.0.1
        run_for(daemon, clock, 2.0)
        deliver(daemon, client, "/dancebox/stop")
        assert not daemon.status()["playing"] and daemon.waiting_for_start
        deliver(daemon, client, "/dancebox/start")
        assert daemon.status()["playing"] and daemon.session.player.position() < 0.1
        deliver(daemon, client, "/dancebox/next")
        assert daemon.playlist.index == 1 and daemon.session.database == str(dbs[1])
        deliver(daemon, client, "/dancebox/intensity", 0.9)
        engine = daemon.session.engine
        assert engine.settings.neutral_intensity == pytest.approx(0.9) and not engine.user.present
        run_for(daemon, clock, 1.0)
        assert daemon.last_frame.user_intensity == pytest.approx(0.9, abs=0.05)
        assert "intensity held at 0.90" in daemon.status_line()
        deliver(daemon, client, "/dancebox/intensity", -1.0)
        assert engine.settings.neutral_intensity == pytest.approx(0.5)
        alpha, beta = daemon.config["engine.alpha"], daemon.config["engine.beta"]
        deliver(daemon, client, "/dancebox/gain", 1.25)
        assert daemon.config["engine.alpha"] == pytest.approx(alpha * 1.25)
        assert daemon.config["engine.beta"] == pytest.approx(beta * 1.25)
        deliver(daemon, client, "/dancebox/gain", "loud")  # malformed: counted, not acted on
        deliver(daemon, client, "/dancebox/jump")
        status = daemon.status()["osc_input"]
        assert status["received"] == 6 and status["rejected"] == 2 and "unknown address" in status["last_error"]
    finally:
        daemon.close()


def test_senders_outside_allow_from_are_ignored(dbs):
    clock = VirtualClock()
    port = free_port()
    daemon = Daemon(None, {**BASE, "song.database": str(dbs[0]), "osc_input.enabled": True,
                           "osc_input.port": port, "osc_input.allow_from": ["10.0.0.0/8"]}, clock=clock)
    try:
        daemon.start()
        run_for(daemon, clock, 0.5)
        deliver(daemon, SimpleUDPClient("127.0.0.1", port), "/dancebox/stop")
        assert daemon.status()["playing"]
        assert "not in allow_from" in daemon.status()["osc_input"]["last_error"]
    finally:
        daemon.close()


def test_a_port_in_use_disables_the_part_with_a_note_and_the_dance_goes_on(dbs):
    taken = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    taken.bind(("127.0.0.1", 0))
    clock = VirtualClock()
    daemon = Daemon(None, {**BASE, "song.database": str(dbs[0]), "osc_input.enabled": True,
                           "osc_input.port": taken.getsockname()[1]}, clock=clock)
    try:
        daemon.start()
        run_for(daemon, clock, 0.5)
        assert daemon.status()["playing"] and daemon.halted is None
        assert any("OSC input cannot listen on 127.0.0.1" in n for n in daemon.status()["notes"])
    finally:
        daemon.close()
        taken.close()


def test_message_parsing_and_interfaces():
    assert parse_message("/dancebox/intensity", [0.25], "/dancebox") == ("intensity", 0.25)
    assert parse_message("/show/start", [], "/show/") == ("start", None)
    with pytest.raises(ValueError, match="needs a number"):
        parse_message("/dancebox/gain", [], "/dancebox")
    with pytest.raises(ValueError, match="at most 1"):
        parse_message("/dancebox/intensity", [3], "/dancebox")
    assert interface_address("lo") == "127.0.0.1"
    with pytest.raises(Exception, match="interface 'nosuch0' has no IPv4 address"):
        interface_address("nosuch0")
