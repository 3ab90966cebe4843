"""The kernel command line install.sh writes (console blanking, forced HDMI mode, read-only root),
the connector and mode in status, and a screen switched on after the box."""

from __future__ import annotations

import logging
import subprocess
import sys
from pathlib import Path

import pytest

from appliance.audio import VirtualClock
from appliance.bootcmd import edit, main as bootcmd_main, plan
from appliance.config import ConfigError, parse_config
from appliance.daemon import Daemon
from appliance.screen import ScreenWatch, connectors, forced_modes

from engine_fixtures import synthetic_database

PI_CMDLINE = ("console=serial0,115200 console=tty1 root=PARTUUID=4e639091-02 rootfstype=ext4 fsck.repair=yes "
              "rootwait quiet splash plymouth.ignore-serial-consoles cfg80211.ieee80211_regdom=GB\n")


def test_screen_parameters_are_set_once_and_the_rest_kept():
    display = parse_config('[display]\nmode = "1280x720@60"\n').section("display")
    line = plan(PI_CMDLINE, display, read_only_root=None)
    assert line.endswith("consoleblank=0 video=HDMI-A-1:1280x720@60D\n")
    assert line.startswith("console=serial0,115200 console=tty1 root=PARTUUID=4e639091-02")
    assert plan(line, display, None) == line  # running install.sh again changes nothing
    second = parse_config('[display]\nconnector = "HDMI-A-2"\nmode = "1920x1080"\nforce_on = false\n')
    changed = plan(line, second.section("display"), None).split()
    # Only the configured connector's parameter is touched (a second screen keeps its own).
    assert "video=HDMI-A-2:1920x1080" in changed and "video=HDMI-A-1:1280x720@60D" in changed
    # Without a mode the connector's video= is removed: the screen's own mode again.
    assert "video=HDMI-A-1" not in plan(line, parse_config("").section("display"), None)


def test_read_only_root_is_added_and_removed():
    display = parse_config("").section("display")
    on = plan(PI_CMDLINE, display, read_only_root=True)
    assert "overlayroot=tmpfs:recurse=0" in on.split()
    assert plan(on, display, True) == on
    off = plan(on, display, read_only_root=False)
    assert "overlayroot" not in off and "rootwait" in off.split()
    assert edit("a overlayroot=tmpfs b overlayroot=disabled", {"overlayroot": "tmpfs:recurse=0"}) == \
        "a overlayroot=tmpfs:recurse=0 b\n"


def test_bad_modes_are_config_errors():
    with pytest.raises(ConfigError, match=r"display.mode: expected text like '1280x720@60', got '720p'"):
        parse_config('[display]\nmode = "720p"\n')
    with pytest.raises(ConfigError, match="display.connector"):
        parse_config('[display]\nconnector = "hdmi 1"\n')


def test_bootcmd_command_rewrites_the_file_atomically(tmp_path):
    cmdline = tmp_path / "cmdline.txt"
    cmdline.write_text(PI_CMDLINE)
    config = tmp_path / "config.toml"
    config.write_text('[display]\nmode = "1024x768@60"\n')
    assert bootcmd_main(["--config", str(config), "--cmdline", str(cmdline), "--dry-run"]) == 0
    assert cmdline.read_text() == PI_CMDLINE
    assert bootcmd_main(["--config", str(config), "--cmdline", str(cmdline), "--read-only-root"]) == 0
    words = cmdline.read_text().split()
    assert {"consoleblank=0", "video=HDMI-A-1:1024x768@60D", "overlayroot=tmpfs:recurse=0"} <= set(words)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cmdline.txt", "config.toml"]  # no temporary left
    cmdline.write_text("a\nb\n")
    assert bootcmd_main(["--config", str(config), "--cmdline", str(cmdline)]) == 2
    assert cmdline.read_text() == "a\nb\n"


def drm_tree(root: Path, status: str) -> None:
    for name, state, modes in (("card1-HDMI-A-1", status, "1920x1080\n1280x720\n"),
                               ("card1-HDMI-A-2", "disconnected", ""), ("card0-Writeback-1", "unknown", "")):
        folder = root / "class" / "drm" / name
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "status").write_text(state + "\n")
        (folder / "modes").write_text(modes)


def test_connector_and_mode_in_status(tmp_path):
    drm_tree(tmp_path / "sys", "connected")
    (tmp_path / "proc").mkdir()
    (tmp_path / "proc" / "cmdline").write_text("quiet video=HDMI-A-1:1280x720@60D consoleblank=0\n")
    watch = ScreenWatch(str(tmp_path / "sys"), str(tmp_path / "proc"))
    watch.configure({"connector": "HDMI-A-1"})
    status = watch.status()
    assert status["connector"] == "HDMI-A-1" and status["connected"] and status["mode"] == "1280x720@60D"
    assert status["forced"] == "1280x720@60D"
    assert status["outputs"] == {"card0-Writeback-1": False, "card1-HDMI-A-1": True, "card1-HDMI-A-2": False}
    assert forced_modes("video=HDMI-A-2:1920x1080@50 x") == {"HDMI-A-2": "1920x1080@50"}
    assert [c["connector"] for c in connectors(str(tmp_path / "sys"))] == ["Writeback-1", "HDMI-A-1", "HDMI-A-2"]


def test_a_screen_switched_on_later_makes_the_daemon_open_the_display(tmp_path, caplog):
    sys_root = tmp_path / "sys"
    drm_tree(sys_root, "disconnected")
    db = synthetic_database(tmp_path / "song.dbx")
    clock = VirtualClock()
    daemon = Daemon(None, {"audio.backend": "null", "display.backend": "hdmi", "sensor.url": ["none"],
                           "control.socket": "", "song.database": str(db)}, clock=clock)
    opened = []
    real_open = daemon.screen.reopen
    daemon.screen.reopen = lambda: (opened.append(clock()), real_open())
    daemon.installation.screen = ScreenWatch(str(sys_root), str(tmp_path))
    caplog.set_level(logging.INFO)
    try:
        daemon.start()
        if not daemon.screen.fault:
            pytest.skip("this machine has a screen the hdmi display could open")
        start_count = len(opened)
        for _ in range(200):
            clock.advance(0.05)
            daemon.step()
        assert len(opened) == start_count  # no screen: no retries, no flicker
        drm_tree(sys_root, "connected")
        daemon.installation.screen._next_check = 0.0
        daemon.step()
        assert len(opened) == start_count + 1
        assert any("a screen appeared on HDMI-A-1" in r.getMessage() for r in caplog.records)
        assert daemon.status()["screen"]["connector"] == "HDMI-A-1"
        daemon.step()  # still no DRM device here: the dance goes on, drawing nowhere
        assert daemon.halted is None and daemon.status()["playing"]
    finally:
        daemon.close()


# ---------------------------------------------------------------------------------- read-only root
from appliance.rootfs import check as check_rootfs  # noqa: E402

OVERLAY_MOUNTS = """/dev/mmcblk0p2 /media/root-ro ext4 ro,relatime 0 0
tmpfs-root /media/root-rw tmpfs rw,relatime 0 0
overlayroot / overlay rw,relatime,lowerdir=/media/root-ro,upperdir=/media/root-rw/overlay,workdir=/media/root-rw/overlay-workdir/_ 0 0
/dev/mmcblk0p1 /boot/firmware vfat ro,relatime 0 0
{data}
"""


def proc_tree(root: Path, cmdline: str, mounts: str) -> str:
    (root / "proc").mkdir(parents=True, exist_ok=True)
    (root / "proc" / "cmdline").write_text(cmdline)
    (root / "proc" / "mounts").write_text(mounts)
    return str(root / "proc")


def test_read_only_root_active_with_a_writable_data_partition(tmp_path):
    data = tmp_path / "data"
    data.mkdir()
    proc = proc_tree(tmp_path, "quiet overlayroot=tmpfs:recurse=0\n",
                     OVERLAY_MOUNTS.format(data=f"/dev/mmcblk0p3 {data} ext4 rw,noatime 0 0"))
    state = check_rootfs("auto", data_dir=str(data), proc_root=proc)
    assert state["configured"] and state["active"] and state["data_writable"]
    assert state["data_mount"] == str(data) and state["problems"] == []


def test_overlay_asked_for_but_not_in_force_is_said(tmp_path):
    proc = proc_tree(tmp_path, "quiet overlayroot=tmpfs:recurse=0\n", "/dev/mmcblk0p2 / ext4 rw,noatime 0 0\n")
    state = check_rootfs("auto", data_dir=str(tmp_path), proc_root=proc)
    assert state["configured"] and not state["active"]
    assert state["problems"][0].startswith("read-only root configured but NOT active: / is ext4")
    assert check_rootfs("no", data_dir=str(tmp_path), proc_root=proc)["problems"] == []


def test_songs_on_the_ram_overlay_are_a_problem(tmp_path):
    proc = proc_tree(tmp_path, "overlayroot=tmpfs\n", OVERLAY_MOUNTS.format(data=""))
    state = check_rootfs("auto", data_dir="/var/lib/dancebox", proc_root=proc)
    assert state["active"] and "on the RAM overlay" in state["problems"][0]


def test_a_writable_root_without_overlay_is_fine_unless_required(tmp_path):
    proc = proc_tree(tmp_path, "quiet\n", "/dev/sda2 / ext4 rw 0 0\n")
    assert check_rootfs("auto", data_dir=str(tmp_path), proc_root=proc)["problems"] == []
    assert "NOT active" in check_rootfs("yes", data_dir=str(tmp_path), proc_root=proc)["problems"][0]
