"""dancebox pair driving one bluetoothctl session (a replay of BlueZ's wording: no radio here),
the stored binding, reconnection while the remote is gone, and the BlueZ settings install.sh writes."""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import pytest

from appliance import cli
from appliance.bluetooth import (Binding, PairError, RemoteKeeper, bluez_settings, load_bindings, pair_remote,
                                 set_ini, store_binding)

REPLAY = [sys.executable, str(Path(__file__).with_name("bluetoothctl_replay.py"))]


@pytest.fixture
def scenario(monkeypatch, tmp_path):
    log = tmp_path / "commands.log"
    monkeypatch.setenv("BTCTL_LOG", str(log))

    def choose(name: str) -> Path:
        monkeypatch.setenv("BTCTL_SCENARIO", name)
        return log
    return choose


def test_pair_runs_every_step_in_one_session_and_stores_the_binding(scenario, tmp_path, capsys):
    log = scenario("ok")
    state = tmp_path / "state" / "remotes.json"
    code = cli.main(["pair", "--timeout", "10", "--state-file", str(state), "--bluetoothctl", " ".join(REPLAY)])
    assert code == 0
    assert log.read_text().split("\n")[:-1] == ["power on", "agent NoInputNoOutput", "default-agent", "scan on",
                                                "scan off", "pair 00:1F:32:B3:7A:11", "trust 00:1F:32:B3:7A:11",
                                                "connect 00:1F:32:B3:7A:11", "quit"]
    assert "paired, trusted and connected Nintendo RVL-CNT-01-TR 00:1F:32:B3:7A:11" in capsys.readouterr().out
    stored = json.loads(state.read_text())
    assert [e["address"] for e in stored] == ["00:1F:32:B3:7A:11"] and stored[0]["name"] == "Nintendo RVL-CNT-01-TR"
    # Pairing the same remote again refreshes its entry; another one is added.
    store_binding(Binding("00:1F:32:00:00:02", "Nintendo RVL-CNT-01", time.time()), str(state))
    store_binding(Binding("00:1F:32:B3:7A:11", "Nintendo RVL-CNT-01-TR", time.time()), str(state))
    assert [b.address for b in load_bindings(str(state))] == ["00:1F:32:00:00:02", "00:1F:32:B3:7A:11"]


def test_a_refused_pairing_still_trusts_and_connects(scenario):
    log = scenario("pair-refused")
    said = []
    binding = pair_remote(scan_timeout=10, command=REPLAY, say=said.append)
    assert binding.address == "00:1F:32:B3:7A:11"
    assert any("AuthenticationFailed" in s and "trusting and connecting" in s for s in said)
    assert "trust 00:1F:32:B3:7A:11" in log.read_text() and "connect 00:1F:32:B3:7A:11" in log.read_text()


@pytest.mark.parametrize("name, message", [
    ("no-adapter", "'power on': BlueZ says 'No default controller'.*rfkill unblock bluetooth"),
    ("no-remote", "no Wii Remote seen in 1 s: press SYNC"),
    ("asleep", "'connect 00:1F:32:B3:7A:11': BlueZ says 'org.bluez.Error.Failed br-connection-page-timeout'"),
])
def test_failures_say_which_step_and_what_to_do(scenario, name, message):
    scenario(name)
    with pytest.raises(PairError, match=message):
        pair_remote(scan_timeout=1, step_timeout=5, command=REPLAY, say=lambda _: None)


def test_missing_bluetoothctl_is_a_clear_error():
    with pytest.raises(PairError, match="not found: install BlueZ"):
        pair_remote(command=["/nonexistent/bluetoothctl"], say=lambda _: None)


def test_corrupt_state_file_means_no_remotes_not_a_crash(tmp_path):
    state = tmp_path / "remotes.json"
    state.write_text('[{"addr')
    assert load_bindings(str(state)) == []


def test_keeper_reconnects_stored_remotes_only_while_no_sensor_is_connected(scenario, tmp_path):
    log = scenario("asleep")
    state = tmp_path / "remotes.json"
    store_binding(Binding("00:1F:32:B3:7A:11", "Nintendo RVL-CNT-01", 0.0), str(state))
    keeper = RemoteKeeper({"reconnect_every_s": 10.0, "state_file": str(state)}, command=[*REPLAY, "--timeout", "8"])
    keeper.tick(100.0, sensor_present=True)
    keeper.tick(100.0, sensor_present=False)
    keeper.tick(105.0, sensor_present=False)  # not due yet
    deadline = time.monotonic() + 10
    while keeper.last_result is None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert keeper.attempts == 1 and "page-timeout" in keeper.last_result
    assert log.read_text().splitlines() == ["connect 00:1F:32:B3:7A:11"]
    assert keeper.status()["remotes"] == ["00:1F:32:B3:7A:11"]


DEBIAN_INPUT_CONF = """# Configuration file for the input service

[General]

# Set idle timeout (in minutes) before the connection will
# be disconnect (defaults to 0 for no timeout)
#IdleTimeout=30

# Limit HID connections to bonded devices
# The HID Profile does not specify that devices must be bonded, however some
# platforms may want to make sure that input connections only come from bonded
# device connections. Several older mice have been known for not supporting
# pairing/encryption.
# Defaults to true for security.
#ClassicBondedOnly=true
"""


def test_bluez_settings_keep_the_files_comments_and_are_idempotent(tmp_path):
    (tmp_path / "input.conf").write_text(DEBIAN_INPUT_CONF)
    (tmp_path / "main.conf").write_text("[General]\n#Name = BlueZ\n\n[Policy]\nAutoEnable=false\n")
    changed = bluez_settings(str(tmp_path))
    assert len(changed) == 2
    text = (tmp_path / "input.conf").read_text()
    assert "ClassicBondedOnly = false" in text and "#ClassicBondedOnly=true" not in text
    assert "#IdleTimeout=30" in text and "Defaults to true for security." in text
    main = (tmp_path / "main.conf").read_text()
    assert "AutoEnable = true" in main and "AutoEnable=false" not in main
    assert "ReconnectIntervals = 1,2,4,8,16,32,64" in main and "FastConnectable = true" in main
    assert bluez_settings(str(tmp_path)) == []
    assert set_ini("", "General", "A", "1") == "[General]\nA = 1\n"
