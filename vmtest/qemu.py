"""One booted box: QEMU with its disk overlay, serial console log, QMP monitor and SSH.

The host talks to the guest only as a technician's workstation would: SSH through QEMU's
user-mode port forward (127.0.0.1:PORT -> guest:22). The QMP monitor is the test's hand on the
machine itself: screen dumps, pulling the network cable, and the power switch (killing QEMU).
"""

from __future__ import annotations

import json
import os
import shlex
import signal
import socket
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path


class BoxError(RuntimeError):
    """The box did something the test cannot go on from; the message says what and where."""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Image:
    """A built image: base disk (never written), kernel, initrd, the technician's key."""
    directory: Path
    arch: str = "amd64"

    @property
    def disk(self) -> Path:
        return self.directory / "rootfs.qcow2"

    @property
    def kernel(self) -> Path:
        return self.directory / "vmlinuz"

    @property
    def initrd(self) -> Path:
        return self.directory / "initrd.img"

    @property
    def key(self) -> Path:
        return self.directory / "id_ed25519"

    def ready(self) -> bool:
        return self.disk.is_file() and self.kernel.is_file() and self.key.is_file()


def kvm_starts_kernel(image: Image, workdir: Path, timeout: float = 20) -> tuple[bool, str]:
    """Whether a KVM guest gets as far as the kernel's first line: a bare kernel, no disk, early
    console on the serial port. Here a KVM guest hangs right after the boot loader's EDD probe,
    which a full boot only shows as no SSH after minutes; this says it in seconds."""
    if not Path("/dev/kvm").exists():
        return False, "no /dev/kvm"
    log = workdir / "kvm-probe.log"
    log.unlink(missing_ok=True)
    machine = ["qemu-system-aarch64", "-M", "virt"] if image.arch == "arm64" else ["qemu-system-x86_64", "-M", "q35"]
    console = "ttyAMA0" if image.arch == "arm64" else "ttyS0"
    argv = [*machine, "-accel", "kvm", "-cpu", "host", "-m", "256", "-kernel", str(image.kernel),
            "-append", f"console={console} earlyprintk=serial,{console},115200 panic=-1",
            "-no-reboot", "-display", "none", "-vga", "none", "-monitor", "none", "-serial", f"file:{log}"]
    proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, start_new_session=True)
    deadline = time.monotonic() + timeout
    try:
        while time.monotonic() < deadline:
            text = log.read_text(errors="replace") if log.exists() else ""
            if "Linux version" in text:
                return True, "the kernel started"
            if proc.poll() is not None:
                return False, f"QEMU exited {proc.returncode}: {proc.stderr.read().decode(errors='replace')[-300:]}"
            time.sleep(0.5)
        tail = (log.read_text(errors="replace") if log.exists() else "").strip().splitlines()[-1:]
        return False, f"no kernel line on the serial console within {timeout:.0f} s (last: {tail})"
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


@dataclass
class Box:
    """A QEMU guest booted from an overlay over the image (the overlay is the box's SD card)."""

    image: Image
    workdir: Path
    accel: str = "tcg"
    memory_mb: int = 1536
    cpus: int = 2
    port: int = field(default_factory=free_port)
    proc: subprocess.Popen | None = None
    boots: int = 0

    def __post_init__(self) -> None:
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.overlay = self.workdir / "box.qcow2"
        self.qmp_path = self.workdir / "qmp.sock"
        self.known_hosts = self.workdir / "known_hosts"
        # One SSH connection shared by the test's commands (OpenSSH multiplexing): a login costs
        # 5-20 s on a loaded emulated box, a command over the open connection under one.
        self.control_path = self.workdir / "ssh-mux"
        if not self.overlay.exists():
            subprocess.run(["qemu-img", "create", "-q", "-f", "qcow2", "-F", "qcow2",
                            "-b", str(self.image.disk), str(self.overlay)], check=True)

    # ------------------------------------------------------------------ power
    def command(self) -> list[str]:
        append = "root=/dev/vda rw console=ttyS0,115200 net.ifnames=0 quiet loglevel=4"
        nic = "virtio-net-pci,netdev=net0,id=nic0"
        if self.image.arch == "arm64":
            # pauth-impdef: the pointer-authentication hash TCG computes on every signed return
            # (Debian's arm64 userland signs them) is QEMU's cheap one, not the architected QARMA.
            argv = ["qemu-system-aarch64", "-M", "virt",
                    "-cpu", "max,pauth-impdef=on" if self.accel == "tcg" else "host"]
            append = append.replace("ttyS0", "ttyAMA0")
            # No boot ROM: the kernel is booted directly, and qemu-system-arm only recommends ipxe-qemu.
            nic += ",romfile="
        else:
            argv = ["qemu-system-x86_64", "-M", "q35"]
            if self.accel == "kvm":
                argv += ["-cpu", "host"]
        argv += [
            "-accel", "tcg,thread=multi" if self.accel == "tcg" else self.accel, "-m", str(self.memory_mb), "-smp", str(self.cpus),
            "-kernel", str(self.image.kernel), "-append", append,
            "-drive", f"file={self.overlay},if=virtio,format=qcow2,cache=writeback",
            "-netdev", f"user,id=net0,hostfwd=tcp:127.0.0.1:{self.port}-:22",
            "-device", nic,
            # The only display (no default VGA): one DRM card, as on a box with one HDMI output.
            "-vga", "none", "-device", "virtio-gpu-pci,xres=640,yres=480",
            "-display", "none",
            "-qmp", f"unix:{self.qmp_path},server=on,wait=off",
            "-serial", f"file:{self.console_path}", "-monitor", "none",
            "-device", "virtio-rng-pci",
        ]
        if self.image.initrd.is_file():
            argv += ["-initrd", str(self.image.initrd)]
        return argv

    @property
    def console_path(self) -> Path:
        return self.workdir / f"console-{self.boots}.log"

    def power_on(self) -> float:
        """Start QEMU; returns the monotonic time of power-on."""
        if self.proc is not None and self.proc.poll() is None:
            raise BoxError("power_on: the box is already running")
        self.boots += 1
        self.qmp_path.unlink(missing_ok=True)
        self.proc = subprocess.Popen(self.command(), stdin=subprocess.DEVNULL,
                                     stdout=open(self.workdir / f"qemu-{self.boots}.log", "wb"),
                                     stderr=subprocess.STDOUT, start_new_session=True)
        return time.monotonic()

    def power_cut(self) -> None:
        """Pull the plug: SIGKILL QEMU, no shutdown, no flush inside the guest."""
        self.close_ssh()
        if self.proc is not None and self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(timeout=30)
        self.proc = None

    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def console(self) -> str:
        try:
            return self.console_path.read_text(errors="replace")
        except OSError:
            return ""

    # ------------------------------------------------------------------ SSH
    def mux_options(self) -> list[str]:
        return ["-o", "ControlMaster=auto", "-o", f"ControlPath={self.control_path}",
                "-o", "ControlPersist=120"]

    def close_ssh(self) -> None:
        """End the shared connection (before the box goes away, so no command waits on a dead one)."""
        if self.control_path.exists():
            subprocess.run(["ssh", "-F", "/dev/null", "-o", f"ControlPath={self.control_path}",
                            "-O", "exit", "tech@127.0.0.1"], capture_output=True, timeout=30)
            self.control_path.unlink(missing_ok=True)

    def ssh_argv(self, command: str, tty: bool = False) -> list[str]:
        return ["ssh", "-F", "/dev/null", "-p", str(self.port), "-i", str(self.image.key),
                *self.mux_options(), "-o", "IdentitiesOnly=yes", "-o", "BatchMode=yes",
                "-o", "StrictHostKeyChecking=accept-new",
                "-o", f"UserKnownHostsFile={self.known_hosts}", "-o", "ConnectTimeout=10",
                "-o", "ServerAliveInterval=5", "-o", "ServerAliveCountMax=6", "-o", "LogLevel=ERROR",
                *(["-t"] if tty else []), "tech@127.0.0.1", command]

    def ssh(self, command: str, *, timeout: float = 120, check: bool = True,
            input: bytes | None = None) -> subprocess.CompletedProcess:
        """Run a shell command on the box as the technician; BoxError (with output) on failure."""
        try:
            result = subprocess.run(self.ssh_argv(command), input=input, capture_output=True,
                                    timeout=timeout)
        except subprocess.TimeoutExpired as exc:
            raise BoxError(f"ssh {command!r}: no answer within {timeout:.0f} s") from exc
        if check and result.returncode != 0:
            raise BoxError(f"ssh {command!r} exited {result.returncode}:\n"
                           f"{_tail(result.stdout)}\n{_tail(result.stderr)}")
        return result

    def out(self, command: str, **kwargs) -> str:
        return self.ssh(command, **kwargs).stdout.decode(errors="replace")

    def wait_ssh(self, timeout: float) -> float:
        """Wait until SSH answers (retrying: sshd starts late on a slow TCG boot); seconds taken."""
        start = time.monotonic()
        last = ""
        while time.monotonic() - start < timeout:
            if not self.running():
                raise BoxError(f"QEMU exited while booting:\n{_tail(self.console().encode())}")
            try:
                result = subprocess.run(self.ssh_argv("true"), capture_output=True, timeout=30)
                if result.returncode == 0:
                    return time.monotonic() - start
                last = result.stderr.decode(errors="replace").strip()
            except subprocess.TimeoutExpired:
                last = "ssh timed out"
            self.close_ssh()  # a master made just before the box went down would hold a dead link
            time.sleep(2)
        raise BoxError(f"no SSH after {timeout:.0f} s (last: {last}); console tail:\n"
                       f"{_tail(self.console().encode(), 30)}")

    def copy_to(self, local: Path, remote: str, timeout: float = 300) -> None:
        argv = ["scp", "-q", "-F", "/dev/null", "-P", str(self.port), "-i", str(self.image.key),
                *self.mux_options(), "-o", "IdentitiesOnly=yes", "-o", "BatchMode=yes",
                "-o", "StrictHostKeyChecking=accept-new",
                "-o", f"UserKnownHostsFile={self.known_hosts}", "-o", "LogLevel=ERROR",
                str(local), f"tech@127.0.0.1:{remote}"]
        subprocess.run(argv, check=True, timeout=timeout, capture_output=True)

    def copy_from(self, remote: str, local: Path, timeout: float = 300) -> None:
        argv = ["scp", "-q", "-F", "/dev/null", "-P", str(self.port), "-i", str(self.image.key),
                *self.mux_options(), "-o", "IdentitiesOnly=yes", "-o", "BatchMode=yes",
                "-o", f"UserKnownHostsFile={self.known_hosts}", "-o", "LogLevel=ERROR",
                f"tech@127.0.0.1:{remote}", str(local)]
        subprocess.run(argv, check=True, timeout=timeout, capture_output=True)

    # ------------------------------------------------------------------ QMP
    def qmp(self, execute: str, **arguments) -> dict:
        """One QMP command on a fresh connection (QEMU allows one at a time; we never hold it)."""
        deadline = time.monotonic() + 30
        while True:
            try:
                sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
                sock.settimeout(60)
                sock.connect(str(self.qmp_path))
                break
            except OSError as exc:
                sock.close()
                if time.monotonic() > deadline:
                    raise BoxError(f"QMP monitor at {self.qmp_path} does not answer: {exc}") from exc
                time.sleep(0.5)
        with sock:
            reader = sock.makefile("rb")
            json.loads(reader.readline())  # greeting
            sock.sendall(b'{"execute":"qmp_capabilities"}\n')
            _qmp_reply(reader)
            message = {"execute": execute, **({"arguments": arguments} if arguments else {})}
            sock.sendall(json.dumps(message).encode() + b"\n")
            reply = _qmp_reply(reader)
        if "error" in reply:
            raise BoxError(f"QMP {execute}: {reply['error']}")
        return reply.get("return", {})

    def screendump(self, path: Path) -> Path:
        self.qmp("screendump", filename=str(path), format="png")
        return path

    def link(self, up: bool) -> None:
        self.qmp("set_link", name="nic0", up=up)


def _qmp_reply(reader) -> dict:
    while True:
        line = reader.readline()
        if not line:
            raise BoxError("QMP connection closed")
        message = json.loads(line)
        if "return" in message or "error" in message:
            return message


def _tail(data: bytes, lines: int = 15) -> str:
    return "\n".join(data.decode(errors="replace").strip().splitlines()[-lines:])


def quote(text: str) -> str:
    return shlex.quote(text)
