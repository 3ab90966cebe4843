"""Wii Remotes over BlueZ: ``dancebox pair``, the BlueZ settings, reconnection after sleep.

What breaks Wii Remotes on Linux, and what this module does about it:

* BlueZ 5.56+ rejects input devices that are not bonded (``ClassicBondedOnly=true``: "Rejected
  connection from !bonded device"); a remote paired with 1+2 has no bond. :func:`bluez_settings`
  turns that off in ``/etc/bluetooth/input.conf`` and makes the adapter reconnect fast
  (``main.conf``); install.sh applies them (``python -m appliance.bluetooth configure-bluez``).
* A pairing is only stored when ``pair``, ``trust`` and ``connect`` follow at once, within the
  20 s the remote stays discoverable: ``dancebox pair`` drives one ``bluetoothctl`` session through
  power, agent, scan, pair, trust and connect, then stores the binding (``remotes.json`` in the
  state folder, written atomically).
* A remote that went to sleep comes back when a button is pressed (it pages the host it is
  paired with); :class:`RemoteKeeper` also asks BlueZ to connect each stored remote every
  ``reconnect_every_s`` while no sensor is connected, for remotes that wait to be paged.

bluetoothctl's replies are read line by line (colour codes removed); the patterns are BlueZ
5.55-5.72's wording.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import queue
import re
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable

from .errors import DanceboxError

log = logging.getLogger(__name__)

STATE_FILE = "/var/lib/dancebox/remotes.json"
REMOTE_NAMES = re.compile(r"Nintendo RVL-(CNT|WBC)-01")   # the original, the Plus (-TR), the balance board
_ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]|\x01|\x02|\r")
_DEVICE = re.compile(r"(?:\[NEW\]|\[CHG\])?\s*Device ((?:[0-9A-F]{2}:){5}[0-9A-F]{2}) (?:Name: |Alias: )?(.+)$")


class PairError(DanceboxError):
    """Pairing did not complete; the message says at which step and what BlueZ answered."""


# ---------------------------------------------------------------------------------- bluetoothctl
class BluetoothCtl:
    """One interactive ``bluetoothctl`` session over pipes.

    Parameters
    ----------
    command : list of str
        ``["bluetoothctl"]``, or another program that speaks its protocol.
    """

    def __init__(self, command: list[str] | None = None):
        command = command or ["bluetoothctl"]
        try:
            self._proc = subprocess.Popen(command, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                          stderr=subprocess.STDOUT, text=True, bufsize=1)
        except FileNotFoundError:
            raise PairError(f"{command[0]} not found: install BlueZ (sudo apt-get install bluez)") from None
        self._lines: queue.Queue[str | None] = queue.Queue()
        self.transcript: list[str] = []
        threading.Thread(target=self._read, name="bluetoothctl", daemon=True).start()

    def _read(self) -> None:
        for raw in self._proc.stdout:
            for line in _ANSI.sub("", raw).splitlines():
                line = re.sub(r"^\[[^\]]*\]# ?", "", line).strip()  # the prompt bluetoothctl echoes
                if line:
                    self.transcript.append(line)
                    self._lines.put(line)
        self._lines.put(None)

    def send(self, command: str) -> None:
        log.debug("bluetoothctl> %s", command)
        try:
            self._proc.stdin.write(command + "\n")
            self._proc.stdin.flush()
        except (BrokenPipeError, ValueError):
            raise PairError(f"bluetoothctl exited before '{command}'") from None

    def expect(self, patterns: dict[str, str], timeout: float) -> tuple[str, re.Match]:
        """Wait for a line matching one of `patterns` (name -> regex); returns (name, match).

        Raises
        ------
        PairError
            Nothing matched in `timeout` seconds, or bluetoothctl exited.
        """
        compiled = {name: re.compile(p) for name, p in patterns.items()}
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError
            try:
                line = self._lines.get(timeout=left)
            except queue.Empty:
                raise TimeoutError from None
            if line is None:
                raise PairError("bluetoothctl exited: " + (self.transcript[-1] if self.transcript else "no output"))
            for name, regex in compiled.items():
                match = regex.search(line)
                if match:
                    return name, match

    def close(self) -> None:
        try:
            self.send("quit")
        except PairError:
            pass
        try:
            self._proc.wait(3)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait(3)


@dataclass
class Binding:
    """A remote the box is paired with."""

    address: str
    name: str
    paired_at: float


def pair_remote(*, scan_timeout: float = 60.0, step_timeout: float = 20.0, command: list[str] | None = None,
                say: Callable[[str], None] = print) -> Binding:
    """Find a Wii Remote in discoverable mode and pair, trust and connect it in one go.

    Raises
    ------
    PairError
        No adapter, no remote found in `scan_timeout`, or a step BlueZ refused (the message
        quotes BlueZ and says what to try).
    """
    ctl = BluetoothCtl(command)
    try:
        _step(ctl, "power on", {"ok": r"power on succeeded|Powered: yes", "no": r"No default controller|Failed"},
              step_timeout, "no Bluetooth adapter answers (rfkill unblock bluetooth; is bluetoothd running?)")
        _step(ctl, "agent NoInputNoOutput", {"ok": r"Agent registered|Agent is already registered"}, step_timeout)
        _step(ctl, "default-agent", {"ok": r"Default agent request successful"}, step_timeout)
        say("Press the red SYNC button under the battery cover (or hold 1 + 2): the LEDs blink.")
        address, name = _scan(ctl, scan_timeout)
        say(f"found {name} at {address}: pairing")
        ctl.send("scan off")
        # Pairing a 1+2 remote may fail (it has no PIN to give); trust + connect still binds it.
        result = _step(ctl, f"pair {address}", {"ok": r"Pairing successful|AlreadyExists",
                                                 "no": r"Failed to pair: (.*)"}, step_timeout, allow_failure=True)
        if result != "ok":
            say(f"pairing refused ({result}); trusting and connecting without it")
        _step(ctl, f"trust {address}", {"ok": r"trust succeeded", "no": r"Failed|not available"}, step_timeout)
        _step(ctl, f"connect {address}", {"ok": r"Connection successful", "no": r"Failed to connect: (.*)"},
              step_timeout, "the remote went back to sleep: press SYNC again and run dancebox pair again")
        return Binding(address, name, time.time())
    finally:
        ctl.close()


def _scan(ctl: BluetoothCtl, timeout: float) -> tuple[str, str]:
    ctl.send("scan on")
    deadline = time.monotonic() + timeout
    while True:
        try:
            _, match = ctl.expect({"device": _DEVICE.pattern}, max(deadline - time.monotonic(), 0.01))
        except TimeoutError:
            raise PairError(f"no Wii Remote seen in {timeout:.0f} s: press SYNC (the LEDs must blink) and keep "
                            "it within a few metres; a USB dongle far from the Pi's Wi-Fi helps") from None
        address, name = match.group(1), match.group(2).strip()
        if REMOTE_NAMES.search(name):
            return address, name


def _step(ctl: BluetoothCtl, command: str, patterns: dict[str, str], timeout: float, hint: str = "",
          *, allow_failure: bool = False) -> str:
    ctl.send(command)
    try:
        name, match = ctl.expect(patterns, timeout)
    except TimeoutError:
        if allow_failure:
            return "no answer"
        raise PairError(f"'{command}': no answer from BlueZ in {timeout:.0f} s" + (f"; {hint}" if hint else "")) from None
    if name == "ok":
        return "ok"
    answer = match.group(1) if match.groups() else match.group(0)
    if allow_failure:
        return answer
    raise PairError(f"'{command}': BlueZ says {answer!r}" + (f"; {hint}" if hint else ""))


# ---------------------------------------------------------------------------------- bindings
def load_bindings(path: str = STATE_FILE) -> list[Binding]:
    """The stored remotes; a missing file is none, a corrupt one is none with a warning."""
    try:
        with open(path) as handle:
            entries = json.load(handle)
        return [Binding(str(e["address"]), str(e.get("name", "")), float(e.get("paired_at", 0))) for e in entries]
    except FileNotFoundError:
        return []
    except (OSError, ValueError, KeyError, TypeError) as exc:
        log.warning("%s is unreadable (%s): no stored remotes; pair again with dancebox pair", path, exc)
        return []


def store_binding(binding: Binding, path: str = STATE_FILE) -> list[Binding]:
    """Add (or refresh) `binding`; written atomically so a power cut keeps the old list or the new."""
    from .atomic import write_atomic

    kept = [b for b in load_bindings(path) if b.address != binding.address] + [binding]
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    write_atomic(path, json.dumps([b.__dict__ for b in kept], indent=1) + "\n")
    return kept


# ---------------------------------------------------------------------------------- reconnection
class RemoteKeeper:
    """While no sensor is connected, asks BlueZ to connect each stored remote now and then.

    Parameters
    ----------
    section : dict
        ``[bluetooth]``: ``reconnect`` (bool), ``reconnect_every_s``, ``state_file``.
    command : list of str
        How to call bluetoothctl non-interactively (``bluetoothctl connect ADDR`` is appended).
    """

    def __init__(self, section: dict[str, Any] | None = None, *, command: list[str] | None = None):
        self.command = command or ["bluetoothctl", "--timeout", "8"]
        self.attempts = 0
        self.last_result: str | None = None
        self._next = 0.0
        self._busy = threading.Lock()
        self.configure(section or {})

    def configure(self, section: dict[str, Any]) -> None:
        self.enabled = bool(section.get("reconnect", True))
        self.every_s = float(section.get("reconnect_every_s", 15.0))
        self.state_file = str(section.get("state_file", STATE_FILE))

    def tick(self, now: float, sensor_present: bool) -> None:
        """Start one round of connects in a thread when due (never blocks the loop)."""
        if not self.enabled or sensor_present or now < self._next:
            return
        self._next = now + self.every_s
        bindings = load_bindings(self.state_file)
        if bindings and self._busy.acquire(blocking=False):
            threading.Thread(target=self._connect_all, args=(bindings,), name="bt-reconnect", daemon=True).start()

    def _connect_all(self, bindings: list[Binding]) -> None:
        try:
            for b in bindings:
                self.attempts += 1
                try:
                    out = subprocess.run([*self.command, "connect", b.address], capture_output=True, text=True,
                                         timeout=15)
                    text = _ANSI.sub("", out.stdout + out.stderr)
                    self.last_result = f"{b.address}: " + ("connected" if "Connection successful" in text
                                                            else (text.strip().splitlines() or ["no answer"])[-1])
                except (OSError, subprocess.SubprocessError) as exc:
                    self.last_result = f"{b.address}: {exc}"
                log.debug("reconnect %s", self.last_result)
        finally:
            self._busy.release()

    def status(self) -> dict[str, Any]:
        return {"remotes": [b.address for b in load_bindings(self.state_file)], "reconnect": self.enabled,
                "attempts": self.attempts, "last_result": self.last_result}

    def close(self) -> None:
        pass


# ---------------------------------------------------------------------------------- BlueZ settings
BLUEZ_SETTINGS = {
    "input.conf": {("General", "ClassicBondedOnly"): "false"},
    "main.conf": {("General", "FastConnectable"): "true", ("General", "JustWorksRepairing"): "always",
                  ("Policy", "AutoEnable"): "true", ("Policy", "ReconnectAttempts"): "7",
                  ("Policy", "ReconnectIntervals"): "1,2,4,8,16,32,64"},
}


def set_ini(text: str, section: str, key: str, value: str) -> str:
    """`text` (an ini file) with ``key = value`` in ``[section]``, comments and order kept.

    A commented-out ``#key = ...`` in the section is replaced in place; otherwise the key is
    added at the end of the section (the section is added when missing).
    """
    lines = text.splitlines()
    start = next((i for i, l in enumerate(lines) if l.strip() == f"[{section}]"), None)
    if start is None:
        return text.rstrip("\n") + ("\n\n" if text.strip() else "") + f"[{section}]\n{key} = {value}\n"
    end = next((i for i in range(start + 1, len(lines)) if lines[i].lstrip().startswith("[")), len(lines))
    pattern = re.compile(rf"^\s*#?\s*{re.escape(key)}\s*=")
    hits = [i for i in range(start + 1, end) if pattern.match(lines[i])]
    live = [i for i in hits if not lines[i].lstrip().startswith("#")]
    target = (live or hits or [None])[0]
    if target is None:
        insert = end
        while insert > start + 1 and not lines[insert - 1].strip():
            insert -= 1
        lines.insert(insert, f"{key} = {value}")
    else:
        lines[target] = f"{key} = {value}"
        lines = [l for i, l in enumerate(lines) if i == target or i not in live]
    return "\n".join(lines) + "\n"


def bluez_settings(folder: str = "/etc/bluetooth", *, dry_run: bool = False) -> list[str]:
    """Apply :data:`BLUEZ_SETTINGS` to the files in `folder`; returns what changed."""
    from .atomic import write_atomic

    changed = []
    for name, settings in BLUEZ_SETTINGS.items():
        path = os.path.join(folder, name)
        try:
            with open(path) as handle:
                text = handle.read()
        except FileNotFoundError:
            text = ""
        new = text
        for (section, key), value in settings.items():
            new = set_ini(new, section, key, value)
        if new != text:
            changed.append(f"{path}: " + ", ".join(f"[{s}] {k}={v}" for (s, k), v in settings.items()))
            if not dry_run:
                write_atomic(path, new)
    return changed


# ---------------------------------------------------------------------------------- commands
def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``dancebox pair`` to the command line."""
    p = subparsers.add_parser("pair", help="pair a Wii Remote: scan, pair, trust, connect, remember it")
    p.add_argument("--timeout", type=float, default=60.0, help="seconds to look for a remote in SYNC mode")
    p.add_argument("--state-file", default=STATE_FILE, help=f"where the binding is stored (default {STATE_FILE})")
    p.add_argument("--bluetoothctl", default="bluetoothctl", help="the bluetoothctl program")
    p.set_defaults(handler=_pair_command)


def _pair_command(args: argparse.Namespace) -> int:
    binding = pair_remote(scan_timeout=args.timeout, command=args.bluetoothctl.split())
    try:
        store_binding(binding, args.state_file)
    except OSError as exc:
        raise PairError(f"paired {binding.address}, but cannot store it in {args.state_file}: {exc.strerror} "
                        "(run as root or as the dancebox user)") from None
    print(f"paired, trusted and connected {binding.name} {binding.address}; stored in {args.state_file}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m appliance.bluetooth")
    sub = parser.add_subparsers(dest="what", required=True)
    conf = sub.add_parser("configure-bluez", help="write the BlueZ settings Wii Remotes need")
    conf.add_argument("--folder", default="/etc/bluetooth")
    conf.add_argument("--dry-run", action="store_true")
    args = parser.parse_args(argv)
    for line in bluez_settings(args.folder, dry_run=args.dry_run) or ["BlueZ settings already in place"]:
        print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
