"""The appliance test: a freshly flashed Debian box in QEMU, set up and abused as in a gallery.

    python -m vmtest.run [--arch amd64|arm64] [--out out/appliance] [--keep]

Steps (each one entry in out/appliance/report.json: name, ok, seconds, detail):
image (debootstrap, cached under ~/.cache/dancebox keyed by the recipe's hash), boot and SSH,
no compiler on the box, install as a technician (repository over SSH, ``sudo deploy/install.sh``),
deploy from the workstation (``dancebox-deploy --activate``) and ``dancebox ctl status``, a Wii
Remote at the kernel (uhid replaying a take; with and without hid-wiimote), real ALSA (snd-aloop,
captured by arecord, cross-correlated with the song), KMS on virtio-gpu (QMP screen dumps of a
moving dancer), then faults: SIGSTOP (watchdog), SIGKILL, a deploy cut off by pulling the
network, a power cut during activation, a reboot, and the journal's status lines.
Everything runs on the host as root (debootstrap) and needs qemu-system-x86, debootstrap,
qemu-utils and OpenSSH's client.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tarfile
import tempfile
import time
import traceback
import wave
from pathlib import Path
from typing import Callable

import numpy as np

from vmtest.qemu import Box, BoxError, Image, kvm_starts_kernel, quote

REPO = Path(__file__).resolve().parents[1]
HERE = Path(__file__).resolve().parent
CACHE = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "dancebox"
DATA = Path(os.environ.get("DANCEBOX_DATA", REPO.parent / "shared" / "data"))
SONGS = ("music/gtzan/disco.00004.wav", "music/gtzan/rock.00032.wav")
TAKE = "tests/data/wiimote_wrist_gap.jsonl"
BIN = Path(sys.executable).parent
GUEST_REPO = "/home/tech/dancebox"
SONG_DIR = "/var/lib/dancebox/songs"
# `dancebox ctl status --json` is refused by the CLI: --json belongs to `ctl`, before the command.
STATUS = "dancebox ctl --json status"
WATCHDOG_SEC = 10
# PortAudio names ALSA cards "Loopback: PCM (hw:0,0)": the daemon matches a part of that name.
GUEST_AUDIO_DEVICE = "hw:0,0"
# Under TCG the first frame (llvmpipe compiling the shaders, on an emulated CPU) takes longer
# than the unit's 10 s watchdog: the daemon widens its watchdog for that frame and for `ctl load`
# itself (Notifier.grace). What remains is an emulated CPU shared with other jobs, where an
# ordinary frame can stall for seconds and opening a database outlasts the 60 s start timeout:
# the emulated box gets a drop-in with these.
# docs/installing.md's way to keep hid-wiimote off the remote. The blacklist alone leaves the
# remote with no driver at all, so no hidraw node: hid-generic steps aside for the devices on the
# kernel's special-driver list, the Wii Remote among them. ignore_special_drivers makes it take
# them. The docs say reboot; the sysfs write is the same for an hid module loaded already.
HID_PARAM = "/sys/module/hid/parameters/ignore_special_drivers"
WIIMOTE_DRIVER_OFF = (
    "printf 'blacklist hid_wiimote\\noptions hid ignore_special_drivers=1\\n' | sudo tee "
    f"/etc/modprobe.d/dancebox-wiimote.conf >/dev/null && (sudo modprobe -r hid-wiimote 2>/dev/null;"
    f" [ ! -e {HID_PARAM} ] || echo 1 | sudo tee {HID_PARAM} >/dev/null)")
WIIMOTE_DRIVER_ON = (f"sudo rm -f /etc/modprobe.d/dancebox-wiimote.conf && ([ ! -e {HID_PARAM} ] || "
                     f"echo 0 | sudo tee {HID_PARAM} >/dev/null) && sudo modprobe hid-wiimote")
# What the arm64 box (emulated on an x86 workstation, several times slower than the amd64 one)
# does not run for now, and why: the issue asks it for the image, install, deploy, `ctl status`
# and a 30 s run; the rest is architecture-independent code the amd64 run checks.
_SAME_ON_BOTH = "checked by the amd64 run"
SKIPPED = {"arm64": {
    "remote_uhid": "uhid, the HID core and the udev rule are the same kernel and userspace code on"
                   f" both architectures, {_SAME_ON_BOTH}",
    "remote_with_hid_wiimote": f"hid-wiimote's interplay is architecture-independent kernel code, {_SAME_ON_BOTH}",
    "sigstop_watchdog": f"systemd's watchdog handling does not depend on the architecture, {_SAME_ON_BOTH}",
    "sigkill_restart": f"systemd's Restart= does not depend on the architecture, {_SAME_ON_BOTH}",
    "deploy_cut": f"dancebox-deploy's failure path runs on the workstation, {_SAME_ON_BOTH}",
    "reboot": f"a second emulated arm64 boot and first frame cost minutes; boot-enabling is {_SAME_ON_BOTH}",
    "power_cut_activation": f"the commit protocol and ext4 do not depend on the architecture, {_SAME_ON_BOTH}",
    "power_cut": f"the commit protocol and ext4 do not depend on the architecture, {_SAME_ON_BOTH}",
}}
TCG_WATCHDOG_SEC = 60  # 30 s: a frame outlasted it on a host loaded 5-fold (watchdog kill mid-check)
TCG_START_SEC = 600


def say(message: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {message}", flush=True)


class Report:
    """The checks so far, written to report.json after each one (a crash keeps what ran)."""

    def __init__(self, out: Path, arch: str):
        self.out = out
        self.data: dict = {"arch": arch, "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                           "checks": [], "boot_seconds": []}
        self.started = time.monotonic()

    def check(self, name: str, func: Callable[[], str], *, critical: bool = True) -> bool:
        say(f"-- {name}")
        start = time.monotonic()
        try:
            detail, ok = func(), True
        except (BoxError, AssertionError, subprocess.SubprocessError, OSError, ValueError,
                KeyError) as exc:
            detail, ok = f"{type(exc).__name__}: {exc}", False
            if not isinstance(exc, (BoxError, AssertionError)):
                detail += "\n" + traceback.format_exc(limit=3)
        seconds = round(time.monotonic() - start, 1)
        self.data["checks"].append({"name": name, "ok": ok, "seconds": seconds, "detail": detail})
        say(f"   {'ok' if ok else 'FAILED'} in {seconds} s: {detail.splitlines()[0] if detail else ''}")
        if not ok:
            for line in detail.splitlines()[1:20]:
                say(f"   | {line}")
        self.write()
        if not ok and critical:
            raise StopTest(name)
        return ok

    def skip(self, name: str, reason: str) -> None:
        """A check not run on this architecture, with the reason, in the report as such."""
        say(f"-- {name}: skipped ({reason})")
        self.data["checks"].append({"name": name, "ok": None, "skipped": True, "seconds": 0.0,
                                    "detail": f"skipped: {reason}"})
        self.write()

    def write(self) -> None:
        self.data["total_seconds"] = round(time.monotonic() - self.started, 1)
        ran = [c for c in self.data["checks"] if not c.get("skipped")]
        self.data["passed"] = all(c["ok"] for c in ran) and bool(ran) and not self.data.get("interrupted")
        self.out.mkdir(parents=True, exist_ok=True)
        (self.out / "report.json").write_text(json.dumps(self.data, indent=2) + "\n")


class StopTest(Exception):
    """A check the rest depends on failed."""


# ---------------------------------------------------------------------------------- image
# The files each architecture's image is made from (arm64 reads build_image.sh's package lists).
RECIPES = {"amd64": ("build_image.sh",),
           "arm64": ("build_image.sh", "build_image_arm64.sh", "guest/second_stage.sh")}
BUILDERS = {"amd64": "build_image.sh", "arm64": "build_image_arm64.sh"}


def recipe_hash(arch: str) -> str:
    digest = hashlib.sha256(arch.encode())
    for name in RECIPES[arch]:
        digest.update((HERE / name).read_bytes())
    return digest.hexdigest()[:16]


def ensure_image(arch: str, report: Report) -> Image:
    image = Image(CACHE / f"vm-{arch}-{recipe_hash(arch)}", arch)
    info = report.data.setdefault("image", {"key": image.directory.name, "path": str(image.directory)})
    if image.ready():
        info.update(cached=True, build_seconds=json.loads(
            (image.directory / "build.json").read_text()).get("build_seconds") if
            (image.directory / "build.json").exists() else None)
        return image
    say(f"building the {arch} image in {image.directory} (debootstrap; several minutes)")
    start = time.monotonic()
    log = image.directory.parent / f"{image.directory.name}.build.log"
    image.directory.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "wb") as handle:
        result = subprocess.run([str(HERE / BUILDERS[arch]), str(image.directory), arch],
                                stdout=handle, stderr=subprocess.STDOUT)
    seconds = round(time.monotonic() - start, 1)
    if result.returncode != 0 or not image.ready():
        tail = log.read_text(errors="replace").splitlines()[-20:]
        raise BoxError(f"image build failed after {seconds} s (log {log}):\n" + "\n".join(tail))
    (image.directory / "build.json").write_text(json.dumps({"build_seconds": seconds}) + "\n")
    info.update(cached=False, build_seconds=seconds)
    say(f"image built in {seconds} s")
    return image


# ---------------------------------------------------------------------------------- boot
def boot(box: Box, report: Report, timeout: float = 600) -> str:
    """Power on and wait for SSH; records the boot time. KVM is tried once, with a short
    deadline, and TCG is used from then on if it does not come up."""
    accel_info = report.data.setdefault("accel", {})
    host = {"x86_64": "amd64", "aarch64": "arm64"}.get(os.uname().machine, os.uname().machine)
    if box.accel == "kvm" and box.image.arch != host:
        accel_info.update(kvm_ok=False, used="tcg",
                          kvm_failure=f"KVM runs only the host's architecture ({host}), not {box.image.arch}")
        box.accel = "tcg"
    if box.accel == "kvm" and "kvm_ok" not in accel_info:
        started, why = kvm_starts_kernel(box.image, box.workdir)
        if not started:
            accel_info.update(kvm_ok=False, used="tcg", kvm_failure=why)
            say(f"KVM does not start the kernel ({why}): TCG (software emulation)")
            box.accel = "tcg"
    if box.accel == "kvm" and "kvm_ok" not in accel_info:
        start = box.power_on()
        try:
            seconds = box.wait_ssh(90)
            accel_info.update(kvm_ok=True, used="kvm")
            report.data["boot_seconds"].append(round(seconds, 1))
            return f"KVM: SSH after {seconds:.1f} s"
        except BoxError as exc:
            box.power_cut()
            accel_info.update(kvm_ok=False, used="tcg", kvm_failure=str(exc).splitlines()[0])
            say("KVM did not boot within 90 s: falling back to TCG (software emulation)")
            box.accel = "tcg"
    accel_info.setdefault("used", box.accel)
    box.power_on()
    seconds = box.wait_ssh(timeout)
    report.data["boot_seconds"].append(round(seconds, 1))
    return f"{box.accel.upper()}: SSH after {seconds:.1f} s"


def guest_json(box: Box, command: str, timeout: float = 60) -> dict:
    text = box.out(command, timeout=timeout)
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise BoxError(f"{command!r} did not print JSON ({exc}): {text[-500:]!r}") from None


def status(box: Box) -> dict:
    return guest_json(box, STATUS)


def wait_for(what: str, predicate: Callable[[], object], timeout: float, every: float = 2.0):
    """Poll until `predicate()` is truthy (exceptions count as not yet); AssertionError after."""
    deadline = time.monotonic() + timeout
    last: object = None
    while time.monotonic() < deadline:
        try:
            value = predicate()
            if value:
                return value
            last = value
        except (BoxError, json.JSONDecodeError, KeyError, TypeError) as exc:
            last = f"{type(exc).__name__}: {exc}"
        time.sleep(every)
    raise AssertionError(f"{what}: not within {timeout:.0f} s (last: {str(last)[:800]})")


def main_pid(box: Box) -> int:
    return int(box.out("systemctl show -p MainPID --value dancebox").strip() or 0)


# ---------------------------------------------------------------------------------- workstation side
def song_database(song: Path) -> Path:
    """The song's database, built on this workstation (cached beside the image, keyed by the song
    and the database format; a cached one this checkout's loader refuses is built again)."""
    from appliance.database import FORMAT_VERSION, load_database
    from appliance.errors import DatabaseError
    digest = hashlib.sha256(song.read_bytes()).hexdigest()[:12]
    out = CACHE / "vm-databases" / f"{song.stem}-{digest}-v{FORMAT_VERSION}.dbx"
    if out.exists():
        try:
            load_database(out)
            return out
        except DatabaseError as exc:
            say(f"the cached database is refused ({exc}): building it again")
    out.parent.mkdir(parents=True, exist_ok=True)
    say(f"building the database of {song.name}")
    start = time.monotonic()
    tmp = out.with_suffix(".tmp.dbx")
    result = subprocess.run([str(BIN / "dancebox-build"), "db", "--music", str(song), "--library",
                             str(DATA / "mocap"), "--skeleton", "daz", "--out", str(tmp), "--jobs", "2",
                             "--json"], capture_output=True, timeout=1800)
    if result.returncode != 0:
        raise BoxError(f"dancebox-build db for {song.name} exited {result.returncode}:\n"
                       + result.stderr.decode(errors="replace")[-1500:])
    tmp.replace(out)
    say(f"built {out.name} in {time.monotonic() - start:.0f} s")
    return out


class Background:
    """A workstation job run while the box boots and installs (the databases): its result or its
    exception, handed over when the test needs it."""

    def __init__(self, func: Callable[[], object]):
        import threading
        self._result: object = None
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, args=(func,), daemon=True)
        self._thread.start()

    def _run(self, func: Callable[[], object]) -> None:
        try:
            self._result = func()
        except BaseException as exc:  # handed to the caller of result()
            self._error = exc

    def result(self, timeout: float = 3600) -> object:
        self._thread.join(timeout)
        if self._thread.is_alive():
            raise BoxError(f"the workstation's background job is still running after {timeout:.0f} s")
        if self._error is not None:
            raise self._error
        return self._result


def deploy_argv(box: Box, database: Path, song: Path, *extra: str) -> list[str]:
    return [str(BIN / "dancebox-deploy"), "--host", "tech@127.0.0.1", "--port", str(box.port),
            "--identity", str(box.image.key), "--known-hosts", str(box.known_hosts),
            "--ssh-config", "/dev/null", "--connect-timeout", "20", str(database),
            "--song", str(song), "--activate", "--json", *extra]


def repo_tarball(path: Path) -> Path:
    """The checkout as the technician has it: tracked and new files, no .git, venv or output."""
    listed = subprocess.run(["git", "-C", str(REPO), "ls-files", "-z", "--cached", "--others",
                             "--exclude-standard"], capture_output=True, check=True).stdout
    with tarfile.open(path, "w:gz") as tar:
        for name in sorted(set(listed.decode().split("\0")) - {""}):
            if (REPO / name).is_file():
                tar.add(REPO / name, arcname=name)
    return path


def install_steps(log: str) -> list[tuple[float, str]]:
    """install.sh's steps (its ``+ command`` lines) with the seconds each took, slowest first,
    from the log stamped line by line with the guest's clock."""
    stamped = []
    for line in log.splitlines():
        stamp, _, text = line.partition(" ")
        try:
            stamped.append((float(stamp), text))
        except ValueError:
            continue
    steps = []
    for i, (t, text) in enumerate(stamped):
        if text.startswith("+ "):
            following = [u for u, other in stamped[i + 1:] if other.startswith("+ ")]
            end = following[0] if following else stamped[-1][0]
            steps.append((round(end - t, 1), text[2:]))
    return sorted(steps, reverse=True)


def read_wav(path: Path) -> tuple[np.ndarray, int]:
    with wave.open(str(path), "rb") as handle:
        rate, channels = handle.getframerate(), handle.getnchannels()
        data = np.frombuffer(handle.readframes(handle.getnframes()), dtype="<i2")
    return data.reshape(-1, channels).astype(np.float64).mean(axis=1), rate


def locate(capture: np.ndarray, song: np.ndarray) -> tuple[float, int]:
    """Where the capture sits in the (looped) song: normalised cross-correlation peak, offset."""
    looped = np.concatenate([song, song])
    n = len(looped) + len(capture)
    size = 1 << (n - 1).bit_length()
    corr = np.fft.irfft(np.fft.rfft(looped, size) * np.conj(np.fft.rfft(capture, size)), size)
    corr = corr[:len(looped) - len(capture)]
    # Normalise by the energy of each window of the song, so a loud passage does not win.
    energy = np.concatenate([[0.0], np.cumsum(looped ** 2)])
    window = len(capture)
    norms = np.sqrt((energy[window:window + len(corr)] - energy[:len(corr)]) * np.sum(capture ** 2))
    score = corr / np.maximum(norms, 1e-9)
    best = int(np.argmax(score))
    return float(score[best]), best % len(song)


def sync_lags(capture: np.ndarray, song: np.ndarray, rate: int, first_sample_at: float,
              statuses: list[dict]) -> list[float]:
    """Sound minus the daemon's song clock, in seconds, at each status made during a capture.

    Parameters
    ----------
    capture, song : np.ndarray [shape=(N,)], [shape=(M,)]
        Mono samples at `rate`; the song loops.
    first_sample_at : float
        Wall-clock time of the capture's first sample.
    statuses : list of dict
        ``published_at`` (wall clock) and ``position`` (song seconds then).

    Returns
    -------
    list of float
        One per status whose moment lies in a clean second of the capture (normalised
        correlation above 0.8 with the song): the song time heard then minus ``position``,
        wrapped to half the song. A status made in a gap of silence (an underrun) is left out.
    """
    duration = len(song) / rate
    lags = []
    for st in statuses:
        at = st["published_at"] - first_sample_at
        if st.get("position") is None or at < 0.5 or (at + 0.5) * rate > len(capture):
            continue
        start = int(round((at - 0.5) * rate))
        score, offset = locate(capture[start:start + rate], song)
        if score > 0.8:
            lag = (offset + (at * rate - start)) / rate - st["position"]
            lags.append((lag + duration / 2) % duration - duration / 2)
    return lags


def load_png(path: Path) -> np.ndarray:
    from PIL import Image as PilImage
    with PilImage.open(path) as img:
        return np.asarray(img.convert("RGB"), dtype=np.int16)


# ---------------------------------------------------------------------------------- the test
class ApplianceTest:
    def __init__(self, args: argparse.Namespace):
        self.args = args
        self.out = Path(args.out).resolve()
        if self.out.exists():
            for old in self.out.glob("*.png"):
                old.unlink()
        self.out.mkdir(parents=True, exist_ok=True)
        self.report = Report(self.out, args.arch)
        self.run_dir = Path(tempfile.mkdtemp(prefix="run-", dir=_mkdir(CACHE / "vm-runs")))
        self.box: Box | None = None
        self.songs = [DATA / s for s in SONGS]
        self.databases: list[Path] = []
        # Built (or checked) on the workstation while the box boots and installs.
        self.building = Background(lambda: [song_database(s) for s in self.songs])

    # -- a: image, boot, install
    def run(self) -> int:
        r = self.report
        try:
            image = ensure_image(self.args.arch, r)
            r.check("image", lambda: f"{image.directory} ({'cached' if r.data['image']['cached'] else 'built'}"
                    f", build {r.data['image'].get('build_seconds')} s)")
            self.box = Box(image, self.run_dir, accel=self.args.accel)
            # An emulated aarch64 boots several times slower than an emulated x86 box.
            r.check("boot", lambda: boot(self.box, r, timeout=1500 if self.args.arch == "arm64" else 600))
            r.check("no_compiler", self.no_compiler)
            r.check("install", self.install)
            r.check("deploy", self.deploy)
            r.check("ctl_status", self.ctl_status)
            if self.args.arch == "arm64":
                # What the issue asks of the emulated arm64 box comes first (report.json is
                # written after every check, so a run stopped for time still has it).
                r.check("run_30s", self.run_30s)
                r.check("guest_figures", self.figures, critical=False)
            r.check("audio", self.audio, critical=False)
            r.check("display", self.display, critical=False)
            if self.args.arch != "arm64":
                r.check("audio_under_load", self.audio_under_load, critical=False)
            later = [("remote_uhid", self.remote), ("remote_with_hid_wiimote", self.remote_with_kernel_driver),
                     ("sigstop_watchdog", self.sigstop), ("sigkill_restart", self.sigkill),
                     ("deploy_cut", self.deploy_cut), ("reboot", self.reboot),
                     ("power_cut_activation", self.power_cut), ("journal", self.journal)]
            later += [(f"power_cut_{n + 1:02d}", lambda n=n: self.random_power_cut(n))
                      for n in range(self.args.power_cuts)]
            skipping = SKIPPED.get(self.args.arch, {})
            for name, func in later:
                kind = "power_cut" if name[len("power_cut_"):].isdigit() else name
                if kind in skipping:
                    r.skip(name, skipping[kind])
                else:
                    r.check(name, func, critical=False)
            if self.args.arch != "arm64":
                r.check("guest_figures", self.figures, critical=False)
        except StopTest as stop:
            say(f"stopping: '{stop}' failed and the rest depends on it")
        except BoxError as exc:
            r.data["checks"].append({"name": "setup", "ok": False, "seconds": 0, "detail": str(exc)})
        return self.finish()

    def finish(self) -> int:
        r = self.report
        if self.box is not None:
            if self.box.running():
                # The guest's journal of every boot, for reading what a failed check met.
                try:
                    journal = self.box.ssh("sudo journalctl --no-pager -o short-monotonic", timeout=180, check=False)
                    (self.out / "journal.txt").write_bytes(journal.stdout)
                except BoxError:
                    pass
            self.box.power_cut()
            for log in sorted(self.run_dir.glob("console-*.log")):
                shutil.copy(log, self.out / log.name)
        r.write()
        if not self.args.keep:
            shutil.rmtree(self.run_dir, ignore_errors=True)
        print(summary(r.data), flush=True)
        failed = [c["name"] for c in r.data["checks"] if c["ok"] is False]
        skipped = sum(1 for c in r.data["checks"] if c.get("skipped"))
        say(f"report: {self.out / 'report.json'}; {len(r.data['checks'])} checks"
            f"{f' ({skipped} skipped)' if skipped else ''}, "
            f"{'all passed' if not failed else 'FAILED: ' + ', '.join(failed)}; "
            f"{r.data['total_seconds']} s")
        return 0 if r.data["passed"] else 1

    def no_compiler(self) -> str:
        found = self.box.out("for c in gcc cc c++ clang make; do command -v $c; done; true").split()
        assert not found, f"the flashed box has a compiler: {found}"
        kernel = self.box.out("uname -r").strip()
        return f"no gcc/cc/c++/clang/make; kernel {kernel}"

    def install(self) -> str:
        box = self.box
        tarball = repo_tarball(self.run_dir / "dancebox.tar.gz")
        box.ssh(f"mkdir -p {GUEST_REPO} && tar -xzf - -C {GUEST_REPO}", input=tarball.read_bytes())
        # The technician's preparation, as docs/installing.md says: sound card module (here the
        # loopback card stands in for HDMI audio) and hid-wiimote kept off the remote.
        box.ssh("echo snd-aloop | sudo tee /etc/modules-load.d/dancebox-test-audio.conf >/dev/null"
                " && sudo modprobe snd-aloop && " + WIIMOTE_DRIVER_OFF)
        # The sound device as docs/installing.md says to set it: the card's `hw:` name, no ALSA
        # plugin. Through `default` (plug) every underrun of the emulated box aborted the daemon
        # in alsa-lib 1.2.8 (pcm_plugin.c: snd_pcm_plugin_status: Assertion `status->appl_ptr ==
        # *pcm->appl.ptr' failed), a restart loop. install.sh keeps a config that is there.
        box.ssh(f"sudo install -D -m 0644 {GUEST_REPO}/deploy/config.toml /etc/dancebox/config.toml && "
                f"sudo sed -i 's/^device = \"\"$/device = \"{GUEST_AUDIO_DEVICE}\"/' /etc/dancebox/config.toml && "
                f"grep -q '^device = \"{GUEST_AUDIO_DEVICE}\"' /etc/dancebox/config.toml")
        if box.accel == "tcg":
            box.ssh("sudo mkdir -p /etc/systemd/system/dancebox.service.d && printf '[Service]\\n"
                    f"WatchdogSec={TCG_WATCHDOG_SEC}\\nTimeoutStartSec={TCG_START_SEC}\\nEnvironment=PYTHONFAULTHANDLER=1\\n' | sudo tee "
                    "/etc/systemd/system/dancebox.service.d/emulated-cpu.conf >/dev/null")
        start = time.monotonic()
        # Every line stamped with the guest's clock, so the log says where the minutes go.
        result = box.ssh(f"cd {GUEST_REPO} && set -o pipefail && sudo deploy/install.sh --start 2>&1 | "
                         "while IFS= read -r line; do echo \"$(date +%s.%N) $line\"; done",
                         timeout=2400, check=False)
        log = result.stdout + result.stderr
        (self.out / "install.log").write_bytes(log)
        assert result.returncode == 0, (f"install.sh exited {result.returncode}:\n"
                                        + "\n".join(log.decode(errors='replace').splitlines()[-25:]))
        seconds = time.monotonic() - start
        # install.sh added the technician to group dancebox ("log in again for it to take
        # effect"): the shared connection still has the old groups, and ctl needs the new one.
        box.close_ssh()
        steps = install_steps(log.decode(errors="replace"))
        self.report.data["install"] = {"seconds": round(seconds, 1), "slowest_steps": steps[:6]}
        compilers = box.out("for c in gcc cc c++ clang; do command -v $c; done; true").split()
        assert not compilers, f"install.sh brought a compiler onto the box: {compilers}"
        state = box.out("systemctl is-enabled dancebox; systemctl is-active dancebox; true").split()
        assert state[:1] == ["enabled"], f"dancebox.service is not enabled after install: {state}"
        wait_for("the service to be active after install.sh --start",
                 lambda: box.out("systemctl is-active dancebox; true").strip() == "active", 120)
        st = wait_for("ctl status to answer", lambda: status(box), 600, every=5)
        slowest = "; ".join(f"{t:.0f} s {step[:60]}" for t, step in steps[:3])
        return (f"install.sh in {seconds:.0f} s (slowest: {slowest}), no compiler installed, service"
                f" enabled and active (halted: {st.get('halted')})")

    # -- b: deploy
    def deploy(self) -> str:
        waited = time.monotonic()
        self.databases = self.building.result()
        waited = time.monotonic() - waited
        if waited > 1:
            say(f"waited {waited:.0f} s for the workstation's databases")
        start = time.monotonic()
        result = subprocess.run(deploy_argv(self.box, self.databases[0], self.songs[0]),
                                capture_output=True, timeout=900)
        err = result.stderr.decode(errors="replace")
        if result.returncode != 0 and "copied and verified, but" in err:
            # The files are in place; `ctl load` verifies and loads inside the control request,
            # which outlasts ctl's 10 s on an emulated CPU. The daemon must still pick it up.
            wait_for("the daemon to load the deployed database", self.playing(self.databases[0].name),
                     600, every=5)
            return (f"in place in {time.monotonic() - start:.1f} s, but ctl load timed out and the "
                    f"daemon loaded it afterwards: {err.strip().splitlines()[-1][:300]}")
        assert result.returncode == 0, f"dancebox-deploy exited {result.returncode}: {err[-1500:]}"
        self.report.data["deploy_seconds"] = round(time.monotonic() - start, 1)
        return f"{self.databases[0].name} and {self.songs[0].name} in {time.monotonic() - start:.1f} s"

    def database_of(self, st: dict) -> str:
        """The file name of the database the daemon plays (current.dbx resolved on the box)."""
        path = st.get("database") or ""
        if Path(path).name == "current.dbx":
            path = self.box.out(f"readlink -f {quote(path)}").strip()
        return Path(path).name

    def playing(self, name: str | None = None) -> Callable[[], dict | None]:
        def check() -> dict | None:
            st = status(self.box)
            ok = st.get("playing") and not st.get("halted") and (
                name is None or self.database_of(st) == name)
            return st if ok else None
        return check

    def advanced(self, st: dict, what: str, timeout: float = 120) -> dict:
        """A later status whose song position differs from `st`'s: the status is made once per
        frame, and an emulated box draws a frame every few seconds."""
        return wait_for(f"{what} to move from {st['position']} s", lambda: (
            lambda later: later if later.get("position") != st["position"] else None)(status(self.box)),
            timeout, every=2)

    def ctl_status(self) -> str:
        st = wait_for("the deployed song to play", self.playing(self.databases[0].name), 600, every=5)
        first = st["position"]
        later = self.advanced(st, "the song position")
        return (f"song {st['song']}, position {first} -> {later['position']}, audio {st['audio']},"
                f" display {st['display']}, fps {st['fps']}")

    def run_30s(self) -> str:
        """`dancebox run` under systemd for 30 s of the song: the same process all along, no
        restart, frames drawn and the song clock going on (slowed only by underruns)."""
        box = self.box
        restarts = lambda: int(box.out("systemctl show -p NRestarts --value dancebox").strip() or 0)
        pid, before = main_pid(box), restarts()
        st0 = wait_for("the song to play", self.playing(), 300, every=5)
        # Read every 2 s and add up the song's advance: a 30 s run of a 30 s song goes round its
        # end, and one difference of the first and last positions (even modulo the song's length)
        # loses that lap: 1.2 s of song "in 31.5 s" on the first arm64 run that got this far.
        song, last = 0.0, st0

        def add_up() -> dict | None:
            nonlocal song, last
            st = status(box)
            if st.get("position") is not None and st["published_at"] > last["published_at"]:
                step = st["position"] - last["position"]
                song += step if step >= 0 else (last["duration"] - last["position"]) + st["position"]
                last = st
            return last if last["published_at"] >= st0["published_at"] + 30 else None
        st1 = wait_for("a status 30 s after the first", add_up, 300, every=2)
        wall = st1["published_at"] - st0["published_at"]
        frames = st1["frames"] - st0["frames"]
        assert main_pid(box) == pid and restarts() == before, (
            f"the daemon restarted during the run: pid {pid} -> {main_pid(box)}, NRestarts {before} -> {restarts()}")
        assert st1["playing"] and not st1["halted"], f"not playing after 30 s: {st1.get('halted')}"
        assert frames > 0, f"no frame drawn in {wall:.0f} s (frames {st0['frames']} -> {st1['frames']})"
        # The song clock is the sound card's: underruns of a starved emulated CPU pause it, but
        # a clock far behind the wall says the sound hardly plays.
        assert song > 0.5 * wall, f"the song advanced {song:.1f} s in {wall:.1f} s"
        self.report.data["run_30s"] = {"wall_s": round(wall, 1), "song_s": round(song, 1), "frames": frames,
                                       "fps": round(frames / wall, 2), "rss_mb": st1.get("rss_mb"), "pid": pid}
        return (f"pid {pid} for {wall:.1f} s, no restart; song {st0['position']} -> {st1['position']} s "
                f"({song:.1f} s of song in {wall:.1f} s), {frames} frames ({frames / wall:.2f} fps), "
                f"RSS {st1.get('rss_mb')} MB")

    # -- c: audio and display
    def audio(self) -> str:
        # The unit's LimitRTPRIO= lets the sound's thread ask for real-time priority.
        said = self.box.out("sudo journalctl -u dancebox -o cat | grep 'audio thread:' | tail -1; true").strip()
        assert "real-time priority" in said and "no real-time" not in said, (
            f"the audio thread runs at normal priority: {said or 'no audio thread line in the journal'}")
        return f"{said}; " + self.capture_and_compare("audio")

    def audio_under_load(self) -> str:
        """The same while a busy loop on every CPU of the box competes with the daemon (a gallery
        box runs other things too): the sound may break up (with two loops per CPU, five of eight
        seconds did), and the dance must follow it as it goes."""
        self.box.ssh("for i in $(seq $(nproc)); do nohup timeout 120 sh -c 'while :; do :; done'"
                     " >/dev/null 2>&1 & done")
        try:
            return self.capture_and_compare("audio_under_load", whole=False)
        finally:
            self.box.ssh("pkill -u tech -f 'while :; do :; done'; true", check=False)

    def capture_and_compare(self, key: str, whole: bool = True) -> str:
        """Record the loopback's other side, find the song in it second by second, and hold the
        sound against the daemon's song clock at the same moments. `whole`: at least half the
        seconds must be clean (off under load, where only the comparison must hold)."""
        box = self.box
        song, rate = read_wav(self.songs[0])
        cards = box.out("cat /proc/asound/cards; aplay -l 2>&1 | head -20")
        seconds = 8
        with wave.open(str(self.songs[0]), "rb") as handle:
            channels = handle.getnchannels()
        # Not across the song's end: the box notices it at the next frame (seconds apart on an
        # emulated CPU) and starts again from the top, and a capture of that gap has no song in it.
        seen: list[str] = []

        def far_from_the_end() -> bool:
            st = status(box)
            seen.append(f"{st.get('song')} {st.get('position')}/{st.get('duration')} s")
            return st["duration"] - st["position"] > seconds + 8
        try:
            wait_for("the song far enough from its end for a capture", far_from_the_end, 120, every=1)
        except AssertionError as exc:
            # What the daemon said while we waited: a clock stuck at the end, or no answers at all.
            raise AssertionError(f"{exc}; the daemon's song clock meanwhile: {seen[-8:] or 'no status'}") from None
        # Recorded by the box's own Python (sounddevice), which says when the first sample was
        # taken and reads the daemon's status before and during it: the loopback's other side, hw:0,1.
        command = (f"sudo /opt/dancebox/bin/python {GUEST_REPO}/vmtest/guest/capture.py /tmp/capture.wav"
                   f" --device hw:0,1 --rate {rate} --channels {channels} --seconds {seconds}")
        result = json.loads(box.out(command, timeout=300).strip().splitlines()[-1])
        st0, t1 = result["status"], result["first_sample_at"]
        box.copy_from("/tmp/capture.wav", self.run_dir / "capture.wav")
        shutil.copy(self.run_dir / "capture.wav", self.out / f"capture-{key}.wav")
        capture, crate = read_wav(self.run_dir / "capture.wav")
        assert crate == rate, f"captured at {crate} Hz, the song is {rate} Hz"
        level = float(np.sqrt(np.mean(capture ** 2)))
        assert level > 30, f"the loopback capture is silent (RMS {level:.1f}); cards:\n{cards}"
        # Second by second: a starved CPU makes underruns (a gap of silence, after which the song
        # goes on a little later), so the whole capture is not one piece of the song; each clean
        # second is.
        duration = len(song) / rate
        windows = [(k, *locate(capture[k * rate:(k + 1) * rate], song)) for k in range(len(capture) // rate)]
        clean = [(k, offset) for k, score, offset in windows if score > 0.8]
        scores = [round(score, 2) for _, score, _ in windows]
        assert len(clean) >= (len(windows) / 2 if whole else 1), (
            f"the capture is not the song: {len(clean)} of {len(windows)} seconds match it "
            f"(normalised correlation per second {scores})")
        wrap = lambda x: (x + duration / 2) % duration - duration / 2
        # The daemon's clock extrapolated from the status read before the capture, for the record
        # only: an underrun after that read pauses the sound and, rightly, the clock with it (by a
        # whole buffer: PortAudio restarts the card on a buffer of silence), which this cannot see.
        expected = (st0["position"] + (t1 - st0["published_at"])) % duration
        since_before = [wrap(offset / rate - k - expected) for k, offset in clean]
        # What the visitor sees against what they hear: each status made during the capture
        # (its song position, and when it was made) against the sound at that moment, from a
        # clean second of the capture centred there.
        lags = sync_lags(capture, song, rate, t1, result.get("during", []))
        self.report.data[key] = {"windows_correlation": scores, "lag_s": [round(x, 3) for x in lags],
                                 "lag_vs_status_before_s": [round(x, 3) for x in since_before],
                                 "status_age_s": round(t1 - st0["published_at"], 2), "statuses": len(result.get("during", [])),
                                 "device": st0.get("audio"), "rms": round(level, 1), "fps": st0.get("fps")}
        assert lags, (f"no status made during the capture fell in a clean second of it "
                      f"({len(result.get('during', []))} statuses, correlation per second {scores})")
        worst = max(lags, key=abs)
        assert abs(worst) < 0.35, (f"sound and dance out of sync by {worst:+.2f} s at a status during the "
                                   f"capture (lags {[round(x, 3) for x in lags]})")
        return (f"{len(clean)} of {len(windows)} captured seconds are {self.songs[0].name} (correlation "
                f"{scores}); sound vs the dance's clock at {len(lags)} statuses during the capture: "
                f"{[round(x * 1000) for x in lags]} ms; vs the status before, extrapolated: "
                f"{[round(x * 1000) for x in since_before]} ms; {st0.get('audio')}, fps {st0.get('fps')}")

    def display(self) -> str:
        box = self.box
        modes = box.out("for c in /sys/class/drm/card*-*; do echo $c $(cat $c/status) "
                        "$(head -1 $c/modes 2>/dev/null); done; true").strip()
        driver = box.out("basename $(readlink /sys/class/drm/card0/device/driver) 2>/dev/null; true").strip()
        st = status(box)
        assert st.get("display") == "hdmi" and not st.get("display_error"), (
            f"the daemon has no KMS display: display {st.get('display')}, error {st.get('display_error')}")
        first = box.screendump(self.run_dir / "screen-1.png")
        a = load_png(first)
        colours = len(np.unique(a.reshape(-1, 3)[::97], axis=0))
        assert colours > 20, f"the screen is flat ({colours} colours): no rendered scene ({modes})"
        # An emulated box draws a frame every few seconds (llvmpipe on an emulated CPU): dump
        # until the picture changes, and check that what changed is a figure, not the screen.
        second = self.run_dir / "screen-2.png"
        fractions = []

        def moved() -> float:
            b = load_png(box.screendump(second))
            fractions.append(float(np.any(np.abs(a - b) > 24, axis=2).mean()))
            return fractions[-1] > 0.001
        start = time.monotonic()
        wait_for("the screen to change (a new frame)", moved, 120, every=0.5)
        b = load_png(second)
        for src in (first, second):
            shutil.copy(src, self.out / src.name)
        changed = np.any(np.abs(a - b) > 24, axis=2)
        fraction = float(changed.mean())
        assert fraction < 0.5, (f"{fraction:.2%} of the pixels changed between two dumps: the whole "
                                "screen, not a dancer moving")
        ys, xs = np.nonzero(changed)
        return (f"{driver} {a.shape[1]}x{a.shape[0]}, {colours} colours, {fraction:.2%} pixels moved "
                f"(box x {xs.min()}-{xs.max()}, y {ys.min()}-{ys.max()}) in a dump "
                f"{time.monotonic() - start:.1f} s after the first ({len(fractions)} dumps); "
                f"status fps {st.get('fps')}; connectors: {modes}")

    # -- d: the remote
    def start_remote(self, unit: str) -> None:
        self.box.ssh(f"sudo systemctl stop {unit} 2>/dev/null; sudo systemctl reset-failed {unit} 2>/dev/null;"
                     f" sudo systemd-run --quiet --unit={unit} python3 {GUEST_REPO}/vmtest/guest/uhid_wiimote.py"
                     f" {GUEST_REPO}/{TAKE} --loop --status /run/{unit}.json", timeout=60)

    def remote_state(self, unit: str) -> dict:
        return guest_json(self.box, f"sudo cat /run/{unit}.json")

    def sensor_samples(self) -> int:
        st = status(self.box)
        return sum(s.get("samples") or 0 for s in st.get("sensors", []) if s.get("state") == "connected")

    def samples_growing(self, first: int) -> Callable[[], int]:
        """True-ish when two status reads in a row show the sample count rising. A daemon the
        watchdog restarts meanwhile (a 30 s frame on a loaded emulated box) counts from 0
        again: then its own count has to rise."""
        previous = [first]

        def check() -> int:
            n = self.sensor_samples()
            rising = n > previous[0]
            previous[0] = n
            return n if rising else 0
        return check

    def remote(self) -> str:
        box, unit = self.box, "dancebox-test-wiimote"
        self.start_remote(unit)
        try:
            # The kernel makes the node (root, 0600) before udev applies the rule: wait for both.
            listing = [""]

            def node_ready() -> str:
                listing[0] = box.out("ls -l /dev/hidraw* /dev/dancebox-wiimote 2>/dev/null; true").strip()
                return listing[0] if "dancebox-wiimote ->" in listing[0] and " dancebox " in listing[0] else ""
            try:
                node = wait_for("a hidraw node for the uhid remote, given to group dancebox by the udev rule",
                                node_ready, 240)
            except AssertionError as exc:
                if listing[0]:
                    raise AssertionError(f"the udev rule did not apply: {listing[0]}") from exc
                raise
        except AssertionError as exc:
            hid = box.out("for d in /sys/bus/hid/devices/*; do echo $d driver=$(basename \"$(readlink $d/driver)\");"
                          " done; lsmod | grep -i hid; dmesg | grep -i hid | tail -5; true", check=False)
            raise AssertionError(f"{exc}\nHID devices and drivers:\n{hid.strip()}") from None
        assert "dancebox" in node and "crw-rw----" in node, f"the udev rule did not apply: {node}"
        link = box.out("readlink -f /dev/dancebox-wiimote; true").strip()
        assert link.startswith("/dev/hidraw"), f"no /dev/dancebox-wiimote symlink: {node}"
        driver = box.out("for d in /sys/bus/hid/devices/0005:057E:*; do basename $(readlink $d/driver); done").strip()
        param = box.out(f"sudo cat {HID_PARAM}; true").strip()
        first = wait_for("the daemon to read the remote", self.sensor_samples, 300, every=3)
        later = wait_for(f"the daemon's samples to grow past {first}", self.samples_growing(first), 180, every=3)
        fake = self.remote_state(unit)
        asked = set(fake["counts"])
        for need in ("out11", "out15", "out17", "out12"):
            assert need in asked, f"the daemon never sent {need} (LEDs/status/read/mode): {fake['counts']}"
        st = status(box)
        self.report.data["remote"] = {"driver": driver, "fake": fake["counts"], "sensor": st.get("sensor")}
        return (f"{link} ({node.splitlines()[0].split()[0]} group dancebox), HID driver {driver} "
                f"(hid-wiimote blacklisted, hid ignore_special_drivers={param}); daemon read "
                f"{first} -> {later} samples; the fake answered {fake['counts']}; user intensity "
                f"{st.get('user_intensity')}")

    def remote_with_kernel_driver(self) -> str:
        box, unit = self.box, "dancebox-test-wiimote"
        box.ssh(f"sudo systemctl stop {unit}; {WIIMOTE_DRIVER_ON}", timeout=60)
        try:
            self.start_remote(unit)
            # The fake's Python starts slowly on a loaded emulated CPU: wait for its HID device.
            driver = wait_for("a driver bound to the uhid remote", lambda: box.out(
                "for d in /sys/bus/hid/devices/0005:057E:*/driver; do basename $(readlink $d); done"
                " 2>/dev/null; true").strip(), 240)
            inputs = box.out("grep -h '^N: Name=' /proc/bus/input/devices | grep -i nintendo; true").strip()
            before = self.sensor_samples()
            start = time.monotonic()
            try:
                wait_for("the daemon's samples to grow", self.samples_growing(before), 180, every=3)
            except AssertionError:
                pass  # what happens with the driver bound is the observation, not a failure
            after, seconds = self.sensor_samples(), time.monotonic() - start
            fake = self.remote_state(unit)
            st = status(box)
        finally:
            box.ssh(f"sudo systemctl stop {unit}; {WIIMOTE_DRIVER_OFF}; true", timeout=60)
        self.report.data["remote_with_hid_wiimote"] = {"driver": driver, "inputs": inputs,
                                                       "samples": [before, after], "fake": fake["counts"]}
        # Not a failure either way: the observation is what the closing note and the docs report.
        return (f"HID driver {driver}; kernel input devices {inputs.splitlines() or 'none'}; daemon samples "
                f"{before} -> {after} in {seconds:.0f} s; modes asked {[k for k in fake['counts'] if k.startswith('mode')]}; "
                f"sensor {st.get('sensor')}")

    # -- e: faults
    def restarted(self, old_pid: int) -> Callable[[], int]:
        def check() -> int:
            pid = main_pid(self.box)
            active = self.box.out("systemctl is-active dancebox; true").strip()
            return pid if pid and pid != old_pid and active == "active" else 0
        return check

    def sigstop(self) -> str:
        box = self.box
        pid = main_pid(box)
        box.ssh(f"sudo kill -STOP {pid}")
        start = time.monotonic()
        limit = TCG_WATCHDOG_SEC if box.accel == "tcg" else WATCHDOG_SEC
        new = wait_for("a watchdog restart after SIGSTOP", self.restarted(pid), limit + 600, every=2)
        seconds = time.monotonic() - start
        journal = box.out("sudo journalctl -u dancebox --no-pager -n 80 | grep -i watchdog; true")
        assert "watchdog" in journal.lower(), f"no watchdog line in the journal: {journal}"
        wait_for("playing again", self.playing(), 600, every=5)
        return (f"pid {pid} stopped, pid {new} after {seconds:.1f} s (WatchdogSec={limit});"
                f" journal: {journal.strip().splitlines()[-1][:200]}")

    def sigkill(self) -> str:
        pid = main_pid(self.box)
        self.box.ssh(f"sudo kill -KILL {pid}")
        start = time.monotonic()
        new = wait_for("a restart after SIGKILL", self.restarted(pid), 600, every=2)
        seconds = time.monotonic() - start
        wait_for("playing again", self.playing(), 600, every=5)
        return f"pid {pid} killed, pid {new} up after {seconds:.1f} s"

    def upload_started(self) -> bool:
        sizes = self.box.out(f"stat -c %s {SONG_DIR}/.dancebox-upload-* 2>/dev/null; true", timeout=20).split()
        return any(int(s) > 0 for s in sizes)

    def deploy_cut(self) -> str:
        box = self.box
        proc = subprocess.Popen(deploy_argv(box, self.databases[1], self.songs[1]),
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        try:
            wait_for("the upload to begin", self.upload_started, 120, every=0.3)
            box.link(False)
            cut_at = time.monotonic()
            try:
                _, err = proc.communicate(timeout=180)
            except subprocess.TimeoutExpired:
                raise AssertionError("dancebox-deploy hangs with the link down for 180 s") from None
            failed_after = time.monotonic() - cut_at
        finally:
            box.link(True)
            if proc.poll() is None:
                proc.kill()
        assert proc.returncode != 0, "dancebox-deploy claims success with the network cut"
        message = err.decode(errors="replace").strip().splitlines()[-1:] or ["(no message)"]
        st = wait_for("the box to answer after the link came back", lambda: status(box), 300)
        assert self.database_of(st) == self.databases[0].name and st["playing"], (
            f"after a cut deploy the box plays {st.get('database')} (playing {st.get('playing')})")
        current = box.out(f"readlink {SONG_DIR}/current.dbx").strip()
        assert Path(current).name == self.databases[0].name, f"current.dbx points at {current}"
        return (f"deploy failed {failed_after:.0f} s after the link went down ({message[0][:160]});"
                f" the old song plays on, current.dbx -> {Path(current).name}")

    def reboot(self) -> str:
        box = self.box
        box.ssh("sudo systemctl reboot", check=False, timeout=30)
        box.close_ssh()
        wait_for("SSH to go away", lambda: box.ssh("true", check=False, timeout=15).returncode != 0, 120, every=1)
        start = time.monotonic()
        box.wait_ssh(600)
        report_boot = round(time.monotonic() - start, 1)
        self.report.data["boot_seconds"].append(report_boot)
        st = wait_for("the service to play after reboot", self.playing(self.databases[0].name), 900, every=5)
        enabled = box.out("systemctl is-enabled dancebox; true").strip()
        return f"back in {report_boot} s, {enabled}, playing {st['song']} at {st['position']} s"

    def power_cut(self) -> str:
        box = self.box
        new_db = self.databases[1]
        proc = subprocess.Popen(deploy_argv(box, new_db, self.songs[1]),
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        # Cut the power as soon as the new database is committed: between the rename and the
        # daemon loading it (the activation), with the page cache not yet written back.
        try:
            wait_for("the new database to be committed", lambda: box.ssh(
                f"test -e {SONG_DIR}/{new_db.name}", check=False, timeout=20).returncode == 0,
                300, every=0.2)
        finally:
            box.power_cut()
            proc.kill()
            proc.wait()
        start = box.power_on()
        box.wait_ssh(600)
        self.report.data["boot_seconds"].append(round(time.monotonic() - start, 1))
        st = wait_for("a song to play after the power cut", self.playing(), 900, every=5)
        name = self.database_of(st)
        assert name in (self.databases[0].name, new_db.name), f"plays an unknown database {name}"
        local = {d.name: hashlib.sha256(d.read_bytes()).hexdigest() for d in self.databases}
        remote = box.out(f"sha256sum $(readlink -f {SONG_DIR}/current.dbx)").split()[0]
        assert remote == local[name], f"{name} on the box is not the file deployed (sha256 {remote})"
        position = st["position"]
        moved = self.advanced(st, "the song after the power cut")["position"]
        return (f"power cut after the commit; boot plays {name} (sha256 matches the workstation's file),"
                f" position {position} -> {moved}")

    # -- f: power cuts at random moments (during a deploy and during play)
    def boot_after_cut(self) -> float:
        start = self.box.power_on()
        self.box.wait_ssh(900)
        seconds = round(time.monotonic() - start, 1)
        self.report.data["boot_seconds"].append(seconds)
        return seconds

    def whole_song(self) -> dict:
        """After a boot: a song plays and advances, the database it plays is byte for byte one the
        workstation deployed, and no final-named file in the song folder is torn."""
        st = wait_for("a song to play after the power cut", self.playing(), 900, every=5)
        name = self.database_of(st)
        local = {p.name: hashlib.sha256(p.read_bytes()).hexdigest()
                 for p in [*self.databases, *self.songs]}
        listing = self.box.out(f"cd {SONG_DIR} && for f in *; do [ -f \"$f\" ] && [ ! -L \"$f\" ] && "
                               "sha256sum \"$f\"; done; readlink current.dbx; true")
        lines = listing.strip().splitlines()
        current = Path(lines[-1]).name if lines and len(lines[-1].split()) == 1 else ""
        torn = [f for digest, f in (line.split(None, 1) for line in lines if len(line.split()) == 2)
                if f in local and local[f] != digest]
        assert not torn, f"files torn by the power cut (sha256 differs from the workstation's): {torn}"
        assert name in local and current == name, f"plays {name}, current.dbx -> {current}"
        position = st["position"]
        moved = self.advanced(st, "the song after the power cut")["position"]
        return {"database": name, "song": st.get("song"), "position": [position, moved]}

    def random_power_cut(self, n: int) -> str:
        """Cut n: odd ones during play, even ones during a deploy of the other song; the moment is
        random (seeded: the report names it, so a failure can be replayed with --seed)."""
        box = self.box
        rng = np.random.default_rng([self.args.seed, n])
        st = wait_for("a song to play before the cut", self.playing(), 900, every=5)
        playing = self.database_of(st)
        entry: dict = {"n": n + 1, "during": "play" if n % 2 else "deploy", "playing_before": playing}
        if entry["during"] == "play":
            entry["after_s"] = round(float(rng.uniform(0, 30)), 2)
            time.sleep(entry["after_s"])
            box.power_cut()
        else:
            other = 1 if playing == self.databases[0].name else 0
            # A deploy over this link takes about deploy_seconds: cut anywhere in it, or just after.
            span = self.report.data.get("deploy_seconds") or 60.0
            entry["after_s"] = round(float(rng.uniform(0, span * 1.1)), 2)
            entry["deploying"] = self.databases[other].name
            log = self.run_dir / f"deploy-cut-{n + 1}.log"
            with open(log, "wb") as handle:
                proc = subprocess.Popen(deploy_argv(box, self.databases[other], self.songs[other]),
                                        stdout=handle, stderr=subprocess.STDOUT)
                try:
                    proc.wait(timeout=entry["after_s"])
                except subprocess.TimeoutExpired:
                    pass
                box.power_cut()
                finished = proc.poll() is not None
                proc.kill()
                proc.wait()
            said = [line for line in log.read_text(errors="replace").splitlines() if line.strip()]
            entry["deploy_at_cut"] = "finished" if finished else (said[-1][:160] if said else "starting")
        entry["boot_s"] = self.boot_after_cut()
        entry.update(self.whole_song())
        self.report.data.setdefault("power_cuts", []).append(entry)
        return (f"cut {entry['after_s']} s into {entry['during']}"
                + (f" of {entry['deploying']} ({entry['deploy_at_cut']})" if entry["during"] == "deploy" else "")
                + f"; boot {entry['boot_s']} s; plays {entry['database']} whole, {entry['position'][0]}"
                f" -> {entry['position'][1]} s")

    def journal(self) -> str:
        lines = self.box.out("sudo journalctl -u dancebox --no-pager -o cat | grep -E 'ready:|song ' ; true")
        boots = self.box.out("sudo journalctl --list-boots --no-pager | wc -l").strip()
        assert "ready:" in lines, f"no 'ready:' status line in the journal:\n{lines[-800:]}"
        return f"{len(lines.splitlines())} status lines over {boots} boots; last: {lines.strip().splitlines()[-1][:200]}"

    def figures(self) -> str:
        box = self.box
        st = status(box)
        pid = main_pid(box)
        rss = box.out(f"grep VmRSS /proc/{pid}/status").split()[1]
        self.report.data["guest"] = {"fps": st.get("fps"), "rss_mb_daemon": st.get("rss_mb"),
                                     "vmrss_kb": int(rss), "frames": st.get("frames"),
                                     "over_budget": st.get("over_budget"), "accel": box.accel}
        return f"fps {st.get('fps')}, RSS {int(rss) / 1024:.0f} MB, {st.get('frames')} frames, accel {box.accel}"

def summary(data: dict) -> str:
    """The report as a table (check, result, seconds, detail) and the times, for the console."""
    lines = [f"== appliance test, {data['arch']}, accel {data.get('accel', {}).get('used', '?')}"]
    for c in data["checks"]:
        result = "skipped" if c.get("skipped") else ("ok" if c["ok"] else "FAILED")
        detail = (c["detail"].splitlines() or [""])[0]
        lines.append(f"  {c['name']:<24} {result:<7} {c['seconds']:>7.1f} s  {detail[:110]}")
    image = data.get("image", {})
    guest = data.get("guest", {})
    times = [f"image {'cached' if image.get('cached') else 'built'} (build {image.get('build_seconds')} s)",
             f"boots {data.get('boot_seconds')} s",
             f"install {data.get('install', {}).get('seconds')} s",
             f"deploy {data.get('deploy_seconds')} s"]
    if "run_30s" in data:
        times.append(f"30 s run {data['run_30s']['fps']} fps")
    if guest:
        times.append(f"fps {guest.get('fps')}, RSS {guest.get('vmrss_kb', 0) / 1024:.0f} MB")
    times.append(f"whole test {data.get('total_seconds')} s")
    lines.append("  times: " + "; ".join(times))
    return "\n".join(lines)


def _mkdir(path: Path) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    return path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--arch", choices=("amd64", "arm64"), default="amd64")
    parser.add_argument("--accel", choices=("kvm", "tcg"), default="kvm",
                        help="try KVM first (falls back to TCG when it does not boot), or TCG only")
    parser.add_argument("--out", default=str(REPO / "out" / "appliance"))
    parser.add_argument("--keep", action="store_true", help="keep the run's disk overlay and logs")
    parser.add_argument("--power-cuts", type=int, default=0, metavar="N",
                        help="then N power cuts at random moments, during deploys and during play")
    parser.add_argument("--seed", type=int, default=int(time.time()) % 100000,
                        help="the random moments of the power cuts (printed in the report)")
    args = parser.parse_args(argv)
    if os.geteuid() != 0:
        print("vmtest: run as root (debootstrap builds the image)", file=sys.stderr)
        return 2
    tools = ["qemu-img", "debootstrap", "ssh", "scp"]
    tools += ["qemu-system-x86_64"] if args.arch == "amd64" else ["qemu-system-aarch64", "cpio", "modinfo", "debugfs"]
    missing = [t for t in tools if shutil.which(t) is None]
    if missing:
        print(f"vmtest: missing {' '.join(missing)} (make appliance-test installs them)", file=sys.stderr)
        return 2
    if not (DATA / SONGS[0]).is_file():
        print(f"vmtest: no shared data at {DATA} (set DANCEBOX_DATA)", file=sys.stderr)
        return 2
    # dancebox-deploy (a console script of the shared venv) runs this checkout's code.
    os.environ["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")]))
    test = ApplianceTest(args)
    test.report.data["seed"] = args.seed
    # A CI timeout or Ctrl-C must not leave a QEMU behind: SIGTERM unwinds like Ctrl-C.
    signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt()))
    try:
        return test.run()
    except KeyboardInterrupt:
        say("interrupted: powering the box off")
        test.report.data["interrupted"] = True  # what ran is in the report, but it did not pass
        return test.finish() or 130


if __name__ == "__main__":
    sys.exit(main())
