"""install.sh's installation options, by its dry run: BlueZ settings, the kernel command line,
the read-only root with its data partition, and the way back."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
INSTALL = REPO / "deploy" / "install.sh"
GALLERY = REPO / "deploy" / "install-gallery.sh"


def dry_run(*options: str) -> tuple[list[str], str]:
    proc = subprocess.run(["bash", str(INSTALL), "--dry-run", "--no-apt", *options], capture_output=True,
                          text=True, env=dict(os.environ, SUDO_USER="pi"))
    assert proc.returncode == 0, proc.stderr
    return [line[2:] for line in proc.stdout.splitlines() if line.startswith("+ ")], proc.stdout + proc.stderr


def test_every_install_writes_the_bluez_settings_before_the_service_starts():
    steps, _ = dry_run()
    bluez = [i for i, s in enumerate(steps) if "appliance.bluetooth configure-bluez --folder /etc/bluetooth" in s]
    enable = [i for i, s in enumerate(steps) if s == "systemctl enable dancebox.service"]
    assert bluez and enable and bluez[0] < enable[0]
    assert not any("overlayroot" in s or "update-initramfs" in s or "/etc/fstab" in s for s in steps)


def test_read_only_root_mounts_the_data_partition_first_then_the_overlay(tmp_path):
    steps, text = dry_run("--read-only-root", "--data-device=/dev/mmcblk0p3")
    fstab = next(i for i, s in enumerate(steps) if "/var/lib/dancebox ext4 defaults,noatime,commit=5 0 2' >> /etc/fstab" in s)
    mount = steps.index("mount /var/lib/dancebox")
    initramfs = steps.index("update-initramfs -u")
    assert fstab < mount < initramfs
    assert "reboot to take it into use" in text
    cmdline = [s for s in steps if "appliance.bootcmd" in s]
    if cmdline:  # only where a Raspberry Pi OS boot partition exists
        assert cmdline[0].endswith("--read-only-root")


def test_without_a_data_partition_the_read_only_root_is_refused_with_the_way_out():
    _, text = dry_run("--read-only-root")
    assert "needs /var/lib/dancebox on a partition of its own" in text and "--data-device=" in text


def test_writable_root_and_unknown_options():
    _, text = dry_run("--writable-root")
    assert "Writable root again after the next reboot" in text
    proc = subprocess.run(["bash", str(INSTALL), "--read-only"], capture_output=True, text=True)
    assert proc.returncode == 2 and "unknown option '--read-only'" in proc.stderr


@pytest.mark.skipif(shutil.which("shellcheck") is None, reason="shellcheck not installed")
def test_the_sourced_part_passes_shellcheck_with_install_sh():
    sourced = [str(GALLERY), str(REPO / "deploy" / "install-config.sh")]
    proc = subprocess.run(["shellcheck", "-x", str(INSTALL), *sourced], capture_output=True, text=True,
                          cwd=REPO / "deploy")
    assert proc.returncode == 0, proc.stdout
