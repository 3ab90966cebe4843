"""The files in deploy/: checked by the tools that will read them on the box, and against each other."""

from __future__ import annotations

import fnmatch
import os
import re
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from appliance.config import load_config
from offline_tools import deploy as dep

REPO = Path(__file__).resolve().parent.parent
DEPLOY = REPO / "deploy"
UNIT = DEPLOY / "dancebox.service"
RULES = DEPLOY / "99-dancebox-wiimote.rules"
INSTALL = DEPLOY / "install.sh"


def _unit_settings(text: str) -> dict[str, list[str]]:
    """``Section.Key -> [values]`` of a systemd unit (keys may repeat)."""
    settings: dict[str, list[str]] = {}
    section = ""
    for line in text.splitlines():
        line = line.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            section = line.strip("[]")
            continue
        key, _, value = line.partition("=")
        settings.setdefault(f"{section}.{key.strip()}", []).append(value.strip())
    return settings


UNIT_SETTINGS = _unit_settings(UNIT.read_text())


def _one(key: str) -> str:
    values = UNIT_SETTINGS.get(key)
    assert values, f"{UNIT.name}: {key} is not set"
    return values[-1]


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_systemd_analyze_verify_passes(tmp_path):
    # verify wants ExecStart to exist: the same unit, pointing at this checkout's dancebox.
    real = Path(sys.executable).parent / "dancebox"
    exec_start = _one("Service.ExecStart").split()[0]
    unit = tmp_path / "dancebox.service"
    unit.write_text(UNIT.read_text().replace(exec_start, str(real)))
    proc = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    # verify only warns (exit 0) on an unknown key or a bad value: a warning is a failure here.
    assert proc.stderr.strip() == "", proc.stderr


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_systemd_analyze_verify_catches_a_typo(tmp_path):
    # The check above can fail: a misspelt key gives a warning on stderr.
    unit = tmp_path / "dancebox.service"
    unit.write_text(UNIT.read_text().replace("ProtectHome=", "ProtectHomes=")
                    .replace(_one("Service.ExecStart").split()[0], "/bin/true"))
    proc = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True)
    assert "ProtectHomes" in proc.stderr


def test_unit_runs_the_daemon_as_a_notify_service_with_a_watchdog():
    assert _one("Service.Type") == "notify"
    assert int(_one("Service.WatchdogSec")) > 0
    assert _one("Service.Restart") == "on-failure"
    assert int(_one("Unit.StartLimitBurst")) >= 2 and int(_one("Unit.StartLimitIntervalSec")) > 0
    assert "HUP" in _one("Service.ExecReload")
    argv = _one("Service.ExecStart").split()
    assert argv[0] == "/opt/dancebox/bin/dancebox" and argv[1] == "run"
    assert argv[argv.index("--config") + 1] == "/etc/dancebox/config.toml"
    assert _one("Install.WantedBy") == "multi-user.target"


def test_unit_is_hardened_and_writes_only_its_state():
    assert _one("Service.User") == "dancebox"
    assert set(_one("Service.SupplementaryGroups").split()) >= {"input", "dialout", "audio", "video", "render"}
    for key, value in (("ProtectSystem", "strict"), ("ProtectHome", "yes"), ("PrivateTmp", "yes"),
                       ("NoNewPrivileges", "yes"), ("StateDirectory", "dancebox"),
                       ("ConfigurationDirectory", "dancebox"), ("RuntimeDirectory", "dancebox")):
        assert _one(f"Service.{key}") == value, key
    assert UNIT_SETTINGS["Service.ReadWritePaths"] == ["/var/lib/dancebox"]


def test_default_config_loads_and_matches_the_unit_and_the_deploy_tool():
    config = load_config(DEPLOY / "config.toml")
    # The daemon plays what dancebox-deploy --activate points at ...
    assert config["song.database"] == f"{dep.DEFAULT_REMOTE_DIR}/{dep.CURRENT_LINK}"
    assert config["song.database"].startswith(UNIT_SETTINGS["Service.ReadWritePaths"][0] + "/")
    # ... and listens where systemd makes its runtime directory, for the service's group.
    assert config["control.socket"] == f"/run/{_one('Service.RuntimeDirectory')}/control.sock"
    assert config["control.group"] == _one("Service.Group")
    assert config["display.width"] == 1280 and config["display.height"] == 720


def test_the_shipped_config_dances_with_the_engine_defaults_the_benches_measure():
    # The benches (and the figures in the README) measure EngineSettings' defaults; an [engine]
    # value written into the shipped file would quietly keep a box on an older choice when a
    # default moves (beta stayed 1.0 here after the engine's moved to 2.0). Read as the box reads it.
    from appliance.engine import EngineSettings

    config = load_config(DEPLOY / "config.toml")
    written = sorted(key for key in config.given if key.startswith("engine."))
    defaults = EngineSettings()
    assert written, "the shipped config shows the steering settings a technician tunes"
    for key in written:
        name = key.partition(".")[2]
        assert hasattr(defaults, name), f"{key} is not an engine setting"
        assert config[key] == getattr(defaults, name), f"{key} = {config[key]!r}, default {getattr(defaults, name)!r}"


def test_sysusers_creates_the_user_in_its_device_groups(tmp_path):
    if shutil.which("systemd-sysusers") is None:
        pytest.skip("systemd-sysusers not installed")
    root = tmp_path / "root"
    (root / "etc").mkdir(parents=True)
    for name in ("passwd", "group"):
        shutil.copy(f"/etc/{name}", root / "etc" / name)
    conf = (DEPLOY / "sysusers.d" / "dancebox.conf").read_text()
    proc = subprocess.run(["systemd-sysusers", f"--root={root}", "-"], input=conf,
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    passwd = (root / "etc" / "passwd").read_text()
    user = next(line for line in passwd.splitlines() if line.startswith("dancebox:"))
    assert user.endswith(":/var/lib/dancebox:/usr/sbin/nologin")
    groups = {line.split(":")[0]: line.split(":")[3].split(",")
              for line in (root / "etc" / "group").read_text().splitlines()}
    for group in ("input", "dialout", "audio", "video", "render"):
        assert "dancebox" in groups[group], group


def test_tmpfiles_makes_a_shared_songs_directory(tmp_path):
    if shutil.which("systemd-tmpfiles") is None:
        pytest.skip("systemd-tmpfiles not installed")
    root = tmp_path / "root"
    (root / "etc").mkdir(parents=True)
    # The service user, with our own ids so that the chown works without root.
    (root / "etc" / "passwd").write_text(f"dancebox:x:{os.getuid()}:{os.getgid()}::/:/bin/false\n")
    (root / "etc" / "group").write_text(f"dancebox:x:{os.getgid()}:\n")
    conf = (DEPLOY / "tmpfiles.d" / "dancebox.conf").read_text()
    proc = subprocess.run(["systemd-tmpfiles", f"--root={root}", "--create", "-"], input=conf,
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    songs = root / dep.DEFAULT_REMOTE_DIR.lstrip("/")
    mode = songs.stat().st_mode
    # Group-writable and setgid: the operator's uploads belong to the daemon's group.
    assert mode & stat.S_ISGID and mode & stat.S_IWGRP, oct(mode)


# ------------------------------------------------------------------------------- udev rule
MATCH_KEYS = {"ACTION", "DEVPATH", "KERNEL", "KERNELS", "NAME", "SYMLINK", "SUBSYSTEM",
              "SUBSYSTEMS", "DRIVER", "DRIVERS", "TAG", "TAGS", "TEST", "PROGRAM", "RESULT"}
MATCH_PREFIXES = ("ATTR{", "ATTRS{", "ENV{", "SYSCTL{", "TEST{")
ASSIGN_KEYS = {"NAME", "SYMLINK", "OWNER", "GROUP", "MODE", "TAG", "RUN", "LABEL", "GOTO",
               "IMPORT", "OPTIONS", "SECLABEL"}
ASSIGN_PREFIXES = ("ATTR{", "ENV{", "SYSCTL{", "RUN{", "IMPORT{", "SECLABEL{")
TOKEN = re.compile(r'\s*([A-Z]+(?:\{[^}]*\})?)\s*(==|!=|\+=|-=|:=|=)\s*"([^"]*)"\s*(,|$)')


def parse_udev_rule(line: str) -> list[tuple[str, str, str]]:
    """``[(key, operator, value)]`` of one rule line, checked as udev would; ValueError if not."""
    tokens, pos = [], 0
    while pos < len(line):
        m = TOKEN.match(line, pos)
        if not m:
            raise ValueError(f"cannot parse from column {pos + 1}: {line[pos:pos + 30]!r}")
        key, op, value = m.group(1), m.group(2), m.group(3)
        is_match = op in ("==", "!=")
        known = (MATCH_KEYS if is_match else ASSIGN_KEYS)
        prefixes = MATCH_PREFIXES if is_match else ASSIGN_PREFIXES
        if key not in known and not key.startswith(prefixes):
            raise ValueError(f"{key} cannot be used with {op}")
        tokens.append((key, op, value))
        pos = m.end()
    return tokens


def _rules() -> list[list[tuple[str, str, str]]]:
    lines = [line for line in RULES.read_text().splitlines() if line.strip() and not line.startswith("#")]
    return [parse_udev_rule(line) for line in lines]


def test_udev_rule_parses():
    rules = _rules()
    assert rules
    for rule in rules:
        assert any(op == "==" for _, op, _ in rule), "a rule without a match applies to every device"
        mode = [v for k, op, v in rule if k == "MODE"]
        assert mode == ["0660"]
        assert ("GROUP", "=", "dancebox") in rule


def test_the_parse_check_can_fail():
    with pytest.raises(ValueError):
        parse_udev_rule('SUBSYSTEM="hidraw", MODE=="0660"')  # assignment and match swapped
    with pytest.raises(ValueError):
        parse_udev_rule('KERNELS=="0005:057E:0306.*" GROUP="dancebox"')  # missing comma


def _hidraw_rule_for(kernel_name: str):
    for rule in _rules():
        matches = {k: v for k, op, v in rule if op == "=="}
        if matches.get("SUBSYSTEM") == "hidraw" and fnmatch.fnmatchcase(kernel_name, matches["KERNELS"]):
            return rule
    return None


@pytest.mark.parametrize("product", ["0306", "0330"])
def test_udev_rule_grants_the_wii_remote_over_bluetooth(product):
    # The kernel names a HID device BUS:VENDOR:PRODUCT.INSTANCE in upper-case hex; its
    # uevent's HID_ID=0005:0000057E:0000{product} is the same id, zero-padded.
    assert _hidraw_rule_for(f"0005:057E:{product}.000A") is not None
    assert _hidraw_rule_for(f"0003:057E:{product}.0001") is None  # USB bus: not a Wii Remote
    assert _hidraw_rule_for("0005:046D:B01E.0002") is None  # another Bluetooth HID device


@pytest.mark.skipif(shutil.which("udevadm") is None, reason="udevadm not installed (no udev in this container)")
def test_udevadm_verify_accepts_the_rule():
    if subprocess.run(["udevadm", "verify", "--help"], capture_output=True).returncode != 0:
        pytest.skip("this udevadm has no verify command (systemd < 254)")
    proc = subprocess.run(["udevadm", "verify", str(RULES)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr


# ------------------------------------------------------------------------------- install.sh
def test_install_script_is_valid_bash():
    proc = subprocess.run(["bash", "-n", str(INSTALL)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr


@pytest.mark.skipif(shutil.which("shellcheck") is None, reason="shellcheck not installed (apt-get install shellcheck)")
def test_install_script_passes_shellcheck():
    proc = subprocess.run(["shellcheck", str(INSTALL)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout


def _fake_dpkg(folder: Path, installed: set[str]) -> dict:
    """PATH with a dpkg-query that knows exactly `installed` (as dpkg would answer for them)."""
    script = folder / "dpkg-query"
    script.write_text("#!/bin/sh\nfor p; do :; done\ncase \" $INSTALLED \" in *\" $p \"*) "
                      "echo 'install ok installed'; exit 0;; esac\nexit 1\n")
    script.chmod(0o755)
    return dict(os.environ, PATH=f"{folder}:{os.environ['PATH']}", INSTALLED=" ".join(sorted(installed)))


def test_install_script_runs_apt_only_for_missing_packages(tmp_path):
    listed = re.search(r"APT_PACKAGES=\((.*?)\)", INSTALL.read_text(), re.S).group(1).split()
    # Everything present (running install.sh again to upgrade): no apt-get update at all.
    proc = subprocess.run(["bash", str(INSTALL), "--dry-run"], capture_output=True, text=True,
                          env=_fake_dpkg(tmp_path, set(listed)))
    assert proc.returncode == 0, proc.stderr
    assert "apt-get" not in proc.stdout and f"all {len(listed)} installed already" in proc.stdout
    # Two missing: the index is refreshed and exactly those two are installed.
    proc = subprocess.run(["bash", str(INSTALL), "--dry-run"], capture_output=True, text=True,
                          env=_fake_dpkg(tmp_path, set(listed) - {"bluez", "libhidapi-hidraw0"}))
    steps = [line[2:] for line in proc.stdout.splitlines() if line.startswith("+ ")]
    assert steps[0] == "apt-get update -q"
    assert steps[1].endswith("--no-install-recommends libhidapi-hidraw0 bluez")


def test_install_script_dry_run_installs_the_repo_files_in_order():
    env = dict(os.environ, SUDO_USER="pi")
    proc = subprocess.run(["bash", str(INSTALL), "--dry-run"], capture_output=True, text=True, env=env)
    assert proc.returncode == 0, proc.stderr
    steps = [line[2:] for line in proc.stdout.splitlines() if line.startswith("+ ")]

    def index(fragment: str) -> int:
        found = [i for i, step in enumerate(steps) if fragment in step]
        assert found, f"no step with {fragment!r} in:\n" + "\n".join(steps)
        return found[0]

    # The unit and the rule are copied from the repo (no heredocs), the user exists before
    # anything names its group, and systemd reloads before enabling.
    assert f"{UNIT} /etc/systemd/system/dancebox.service" in steps[index("dancebox.service /etc")]
    assert str(RULES) in steps[index("/etc/udev/rules.d/")]
    assert index("systemd-sysusers") < index("/etc/udev/rules.d/") < index("systemctl daemon-reload")
    assert index("systemctl daemon-reload") < index("systemctl enable dancebox.service")
    pip = steps[index("pip install -q --upgrade --no-build-isolation " + str(REPO))]
    assert pip.endswith(f"{REPO}[device]") and "offline" not in pip  # no librosa on the box
    assert "usermod -aG dancebox pi" in steps


# ----------------------------------------------------------------- install.sh's config step
CONFIG_STEP = DEPLOY / "install-config.sh"
SHIPPED_LIST = DEPLOY / "config-shipped.sha256"


def _config_step(repo: Path, config_dir: Path) -> str:
    """Run install-config.sh's config_setup for ``repo``'s deploy/ into ``config_dir``; its output."""
    script = (f'set -euo pipefail; run() {{ echo "+ $*"; "$@"; }}; REPO="{repo}"; CONFIG_DIR="{config_dir}"; '
              f'. "{CONFIG_STEP}"; config_setup')
    proc = subprocess.run(["bash", "-c", script], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout


def _release(folder: Path, config: str, earlier: list[str]) -> Path:
    """A checkout whose deploy/ ships ``config`` and lists ``earlier`` configs as shipped before."""
    import hashlib

    (folder / "deploy").mkdir(parents=True)
    (folder / "deploy" / "config.toml").write_text(config)
    sums = [hashlib.sha256(text.encode()).hexdigest() + " earlier" for text in [config, *earlier]]
    (folder / "deploy" / "config-shipped.sha256").write_text("\n".join(sums) + "\n")
    return folder


def test_an_upgrade_replaces_an_unedited_earlier_config_and_keeps_an_edited_one(tmp_path):
    old, new = "[engine]\nalpha = 1.5\n", "[engine]\nalpha = 1.8\n"
    repo = _release(tmp_path / "repo", new, [old])
    etc = tmp_path / "etc"
    # A first install writes the shipped config.
    _config_step(repo, etc)
    assert (etc / "config.toml").read_text() == new
    # Installing the same release again touches nothing.
    out = _config_step(repo, etc)
    assert "this release's already" in out and not (etc / "config.toml.dist").exists()
    # A box installed by the earlier release, never edited: it gets this release's values.
    (etc / "config.toml").write_text(old)
    out = _config_step(repo, etc)
    assert (etc / "config.toml").read_text() == new and (etc / "config.toml.old").read_text() == old
    assert "never edited: replaced" in out
    # An edited config (the earlier alpha kept, the sensor changed) is never overwritten.
    edited = old + "[sensor]\nurl = \"serial:///dev/dancebox-imu\"\n"
    (etc / "config.toml").write_text(edited)
    out = _config_step(repo, etc)
    assert (etc / "config.toml").read_text() == edited and (etc / "config.toml.dist").read_text() == new
    assert f"diff {etc / 'config.toml'} {etc / 'config.toml.dist'}" in out


def test_every_config_a_release_shipped_is_known_to_the_upgrade():
    import hashlib

    listed = {line.split()[0] for line in SHIPPED_LIST.read_text().splitlines()
              if line.strip() and not line.startswith("#")}
    current = hashlib.sha256((DEPLOY / "config.toml").read_bytes()).hexdigest()
    assert current in listed, (f"deploy/config.toml changed: add its SHA-256 to {SHIPPED_LIST.name} "
                               f"({current}), so that an upgrade replaces it where it was not edited")
    history = subprocess.run(["git", "-C", str(REPO), "log", "--format=%H", "--", "deploy/config.toml"],
                             capture_output=True, text=True)
    if history.returncode != 0 or not history.stdout.strip():
        pytest.skip("not a git checkout: the shipped configs' history is not here")
    for commit in history.stdout.split():
        text = subprocess.run(["git", "-C", str(REPO), "show", f"{commit}:deploy/config.toml"],
                              capture_output=True, check=True).stdout
        assert hashlib.sha256(text).hexdigest() in listed, f"the config.toml of {commit[:7]} is not listed"
