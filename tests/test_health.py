"""Health readings from the sources a Pi has (vcgencmd, the firmware's sysfs file, hwmon, thermal
zones), the status line and journal when something is wrong, `ctl status --json` of a running
daemon, and the clean restart between songs past the memory ceiling."""

from __future__ import annotations

import json
import logging
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from appliance.audio import VirtualClock
from appliance.daemon import Daemon
from appliance.health import Health, Readers, parse_throttled, throttled_fields

from engine_fixtures import synthetic_database

BASE = {"audio.backend": "null", "display.backend": "none", "sensor.url": ["none"], "control.socket": ""}
REPO = Path(__file__).resolve().parent.parent


def write(root: Path, relative: str, text: str) -> None:
    path = root / relative
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


def test_throttled_word_bits_as_the_firmware_documents_them():
    word = parse_throttled("throttled=0x50005\n")
    assert word == 0x50005
    f = throttled_fields(word)
    assert f["undervoltage"] and f["throttled"] and not f["freq_capped"]
    assert f["undervoltage_since_boot"] and f["throttled_since_boot"]
    calm = throttled_fields(parse_throttled("throttled=0x0"))
    assert not any(calm.values())
    assert throttled_fields(None)["undervoltage"] is None


def test_readings_from_a_pi_sysfs_tree(tmp_path):
    write(tmp_path, "devices/platform/soc/soc:firmware/get_throttled", "10001\n")  # hex, no prefix
    write(tmp_path, "class/thermal/thermal_zone0/type", "cpu-thermal\n")
    write(tmp_path, "class/thermal/thermal_zone0/temp", "61850\n")
    readers = Readers(str(tmp_path), vcgencmd="")
    word, source = readers.throttled()
    assert (word, source) == (0x10001, "sysfs") and readers.temperature_c() == pytest.approx(61.9)


def test_undervoltage_from_the_rpi_volt_hwmon_when_nothing_else_is_there(tmp_path):
    write(tmp_path, "class/hwmon/hwmon0/name", "cpu_thermal\n")
    write(tmp_path, "class/hwmon/hwmon0/temp1_input", "85500\n")
    write(tmp_path, "class/hwmon/hwmon1/name", "rpi_volt\n")
    write(tmp_path, "class/hwmon/hwmon1/in0_lcrit_alarm", "1\n")
    readers = Readers(str(tmp_path), vcgencmd="")
    word, source = readers.throttled()
    assert source == "hwmon" and throttled_fields(word)["undervoltage"] is True
    assert readers.temperature_c() == pytest.approx(85.5)


def test_vcgencmd_is_asked_first(tmp_path):
    tool = tmp_path / "vcgencmd"
    tool.write_text("#!/bin/sh\n[ \"$1\" = get_throttled ] && echo throttled=0x4 && exit 0\nexit 1\n")
    tool.chmod(0o755)
    write(tmp_path, "devices/platform/soc/soc:firmware/get_throttled", "0\n")
    word, source = Readers(str(tmp_path), vcgencmd=str(tool)).throttled()
    assert (word, source) == (0x4, "vcgencmd")


def test_a_pc_without_any_source_says_unknown(tmp_path):
    health = Health({}, readers=Readers(str(tmp_path), vcgencmd=""))
    try:
        status = health.status()
        assert status["undervoltage"] is None and status["throttled"] is None and status["temperature_c"] is None
        assert status["rss_mb"] > 10 and status["uptime_s"] >= 0 and status["problems"] == []
    finally:
        health.close()


def test_problems_reach_the_journal_and_the_status_line_and_clear(tmp_path, caplog):
    write(tmp_path, "devices/platform/soc/soc:firmware/get_throttled", "50005\n")
    write(tmp_path, "class/thermal/thermal_zone0/temp", "82000\n")
    db = synthetic_database(tmp_path / "song.dbx")
    daemon = Daemon(None, {**BASE, "song.database": str(db)}, clock=VirtualClock())
    daemon.installation.health.readers = Readers(str(tmp_path), vcgencmd="")
    caplog.set_level(logging.INFO, logger="appliance.health")
    try:
        daemon.start()
        daemon.installation.health.sample()
        daemon.step()
        line = daemon.status_line()
        assert "UNDERVOLTAGE" in line and "throttled" in line and "hot 82 C" in line
        health = daemon.status()["health"]
        assert health["undervoltage"] is True and health["temperature_c"] == 82.0 and health["source"] == "sysfs"
        assert any("health: UNDERVOLTAGE" in r.getMessage() and r.levelno == logging.WARNING for r in caplog.records)
        write(tmp_path, "devices/platform/soc/soc:firmware/get_throttled", "50000\n")  # only "since boot" left
        write(tmp_path, "class/thermal/thermal_zone0/temp", "55000\n")
        daemon.installation.health.sample()
        daemon.step()
        assert "UNDERVOLTAGE" not in daemon.status_line()
        assert daemon.status()["health"]["undervoltage_since_boot"] is True
        assert any("no longer UNDERVOLTAGE" in r.getMessage() for r in caplog.records)
    finally:
        daemon.close()


def test_ctl_status_json_of_a_running_daemon_has_the_health_object(tmp_path):
    db = synthetic_database(tmp_path / "song.dbx")
    sock = tmp_path / "control.sock"
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen([sys.executable, "-m", "appliance", "run", "--config", str(tmp_path / "none.toml"),
                             "--db", str(db), "--audio", "null", "--display", "none", "--sensor", "none",
                             "--socket", str(sock), "--duration", "30"], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 20
        while not sock.exists() and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.1)
        time.sleep(0.5)
        out = subprocess.run([sys.executable, "-m", "appliance", "ctl", "--socket", str(sock), "--json", "status"],
                             env=env, capture_output=True, text=True, timeout=20)
        status = json.loads(out.stdout)
        health = status["health"]
        for key in ("undervoltage", "throttled", "temperature_c", "rss_mb", "uptime_s", "over_budget"):
            assert key in health, key
        assert health["undervoltage"] in (True, False, None) and health["throttled"] in (True, False, None)
        assert isinstance(health["rss_mb"], float) and health["rss_mb"] > 10 and 0 < health["uptime_s"] < 30
        assert status["schedule"]["open"] is True and status["osc_input"]["listening"] is None
        assert status["storage"]["configured"] is False and status["storage"]["active"] is False  # no overlay here
        assert set(status["screen"]) >= {"connector", "mode", "connected"}
        print(json.dumps({k: status[k] for k in ("health", "storage", "schedule", "screen")}, indent=1))
    finally:
        proc.terminate()
        proc.wait(10)


def test_memory_ceiling_restarts_cleanly_between_songs_in_the_same_process(tmp_path):
    db = synthetic_database(tmp_path / "song.dbx", segments=2, segment_s=1.0)
    config = tmp_path / "config.toml"
    config.write_text("[health]\nmemory_limit_mb = 1.0\n")  # any real process is past 1 MB
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env.pop("DANCEBOX_RESTARTS", None)
    notify = tmp_path / "notify.sock"
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    listener.bind(str(notify))
    listener.settimeout(30)
    env["NOTIFY_SOCKET"] = str(notify)
    proc = subprocess.Popen([sys.executable, "-m", "appliance", "run", "--config", str(config), "--db", str(db),
                             "--audio", "null", "--display", "none", "--sensor", "none", "--socket", "",
                             "--duration", "60"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True)
    try:
        messages = []
        while sum(m.startswith("READY=1") for m in messages) < 3:
            message = listener.recv(4096).decode()
            if "WATCHDOG" not in message:
                messages.append(message)
        assert proc.poll() is None  # the same process (systemd's main PID) all along
        ready = [m for m in messages if m.startswith("READY=1")]
        reloading = [m for m in messages if m.startswith("RELOADING=1")]
        assert len(reloading) >= 2 and not any(m.startswith("STOPPING=1") for m in messages)
        assert "synthetic 0.0/2 s" in ready[-1]  # the new program plays the song from the top
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=20)
        listener.close()
    assert err.count("restarting cleanly between songs: resident memory") >= 2, err[-2000:]
