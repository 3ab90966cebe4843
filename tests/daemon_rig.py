"""A real ``dancebox run`` process for fault injection, shared by tests/hil/test_fault_table.py and
bench/bench_faults.py: its config file, state directory, control socket and sd_notify socket.

The daemon runs as systemd runs it (Type=notify, a watchdog, $STATE_DIRECTORY), with the null
audio clock and no display; faults are made the way an operator or a device makes them: by
editing the config and sending SIGHUP, by ``ctl`` requests, by replacing files, by takes.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable

from appliance.control import ControlError, send_command

REPO = Path(__file__).resolve().parents[1]


class NotifyListener:
    """A NOTIFY_SOCKET: collects (arrival time, message) and wakes waiters on each datagram."""

    def __init__(self, path: Path):
        self.path = str(path)
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        self.sock.settimeout(0.2)
        self.messages: list[tuple[float, str]] = []
        self.changed = threading.Condition()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(65536)
            except (TimeoutError, OSError):
                continue
            with self.changed:
                for line in data.decode(errors="replace").splitlines():
                    self.messages.append((time.monotonic(), line))
                self.changed.notify_all()

    def wait_for(self, predicate: Callable[[str], bool], timeout: float) -> tuple[float, str]:
        """The first message satisfying `predicate`, waiting for it (AssertionError on timeout)."""
        deadline = time.monotonic() + timeout
        with self.changed:
            while True:
                for when, line in self.messages:
                    if predicate(line):
                        return when, line
                left = deadline - time.monotonic()
                assert left > 0, f"no such sd_notify message within {timeout} s; got {self.lines()}"
                self.changed.wait(left)

    def lines(self) -> list[str]:
        return [line for _, line in self.messages]

    def times(self, message: str) -> list[float]:
        """Arrival times of every ``message`` (``READY=1``, ``WATCHDOG=1``)."""
        with self.changed:
            return [when for when, line in self.messages if line == message]

    def wait_ready(self, timeout: float = 20.0) -> float:
        """Arrival time of the first READY=1, waiting for it."""
        return self.wait_for(lambda line: line == "READY=1", timeout)[0]

    def longest_watchdog_gap(self) -> float:
        """Longest silence of the watchdog from the first READY=1 to now (0 before READY)."""
        ready = self.times("READY=1")
        if not ready:
            return 0.0
        times = [ready[0]] + [t for t in self.times("WATCHDOG=1") if t >= ready[0]] + [time.monotonic()]
        return max(b - a for a, b in zip(times, times[1:]))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.sock.close()


class DaemonProcess:
    """``dancebox run --config FOLDER/config.toml`` with FOLDER as its state directory."""

    def __init__(self, folder: Path, config_text: str, *, fps: float = 20.0):
        self.folder = Path(folder)
        self.config = self.folder / "config.toml"
        self.socket = str(self.folder / "ctl.sock")
        self.config.write_text(config_text)
        self.notify = NotifyListener(self.folder / "notify.sock")
        env = dict(os.environ, NOTIFY_SOCKET=self.notify.path, WATCHDOG_USEC="2000000", PYTHONUNBUFFERED="1",
                   STATE_DIRECTORY=str(self.folder))
        env.pop("JOURNAL_STREAM", None)
        self.log_path = self.folder / "daemon.log"
        self._log = open(self.log_path, "wb")
        self.started = time.monotonic()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "appliance", "run", "--config", str(self.config), "--audio", "null",
             "--display", "none", "--socket", self.socket, "--fps", str(fps)],
            cwd=REPO, env=env, stdin=subprocess.DEVNULL, stdout=self._log, stderr=subprocess.STDOUT)

    # ------------------------------------------------------------------ talking to it
    def ctl(self, cmd: str, timeout: float = 20.0, **fields: Any) -> dict:
        return send_command(self.socket, {"cmd": cmd, **fields}, timeout=timeout)

    def status(self) -> dict:
        return self.ctl("status")

    def wait_status(self, predicate: Callable[[dict], bool], timeout: float = 20.0) -> tuple[float, dict]:
        """(seconds until `predicate(status)` held, that status); AssertionError on timeout."""
        began = time.monotonic()
        last: dict = {}
        while time.monotonic() - began < timeout:
            assert self.alive(), f"the daemon exited ({self.proc.returncode}):\n{self.log_tail()}"
            try:
                last = self.status()
                if predicate(last):
                    return time.monotonic() - began, last
            except ControlError:
                pass  # not listening yet
            time.sleep(0.05)
        raise AssertionError(f"status never matched within {timeout} s; last: {last}\n{self.log_tail()}")

    def rewrite_config(self, text: str, *, hup: bool = True) -> None:
        tmp = self.config.with_suffix(".tmp")
        tmp.write_text(text)
        os.replace(tmp, self.config)
        if hup:
            self.proc.send_signal(signal.SIGHUP)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def rss_mb(self) -> float:
        with open(f"/proc/{self.proc.pid}/status") as handle:
            for line in handle:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
        return 0.0

    def log_tail(self, n: int = 25) -> str:
        self._log.flush()
        lines = self.log_path.read_text(errors="replace").splitlines()
        return "\n".join(lines[-n:])

    def stop(self) -> int:
        """SIGTERM; the exit code (0 is a clean stop)."""
        if self.alive():
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self._log.close()
        self.notify.close()
        return self.proc.returncode


def replace_file(path: Path, data: bytes) -> None:
    """Deploy `data` as `path` atomically (as deploy does: write beside, then rename)."""
    tmp = path.with_name(path.name + ".new")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def line_take(path: Path, lines: list[bytes], *, rate: float = 100.0) -> Path:
    """A serial take of a text-line IMU printing `lines` (cycled) for as long as it lasts."""
    import json

    header = {"format": "dancebox-sensor-take", "version": 1, "transport": "serial", "protocol": "line",
              "baud": 115200}
    rows = [json.dumps(header)]
    rows += [json.dumps({"t": round(k / rate, 4), "dir": "in", "hex": line.hex()}) for k, line in enumerate(lines)]
    path.write_text("\n".join(rows) + "\n")
    return path
