"""OSC input for show control: ``[osc_input]`` (off by default).

A lighting desk, QLab or a TouchDesigner patch steers the box with plain OSC over UDP:

==============================  ============================================================
address (prefix ``/dancebox``)  effect
==============================  ============================================================
``/dancebox/start``             the song (or playlist entry) from the top
``/dancebox/stop``              stop; waits for a start (button, OSC or ``ctl``)
``/dancebox/next``              the next song of the playlist (the same one from the top without)
``/dancebox/intensity f``       hold the user intensity at f in [0, 1]; a negative value releases it
``/dancebox/gain f``            multiply how strongly the dance follows the visitor (alpha, beta)
                                by f: 1.25 is one press of the remote's +
==============================  ============================================================

The server listens only on ``bind``: an address (``127.0.0.1``, ``10.0.0.5``) or an interface
name (``eth0``: its IPv4 address when the part starts), never on every interface by accident;
``allow_from`` limits the senders further (addresses or networks, ``10.0.0.0/24``). Messages are
handed to the daemon's main loop through a queue (it owns all state); a malformed one is counted
and logged, never acted on.
"""

from __future__ import annotations

import fcntl
import ipaddress
import logging
import queue
import socket
import struct
import threading
from dataclasses import dataclass
from typing import Any

from .errors import DanceboxError

log = logging.getLogger(__name__)

ACTIONS = ("start", "stop", "next", "intensity", "gain")
_SIOCGIFADDR = 0x8915


@dataclass(frozen=True)
class Command:
    """One show-control request for the main loop: ``action`` and its value (None for none)."""

    action: str
    value: float | None
    sender: str


def interface_address(name: str) -> str:
    """IPv4 address of network interface `name` (``eth0``, ``wlan0``).

    Raises
    ------
    DanceboxError
        No such interface, or it has no IPv4 address (yet).
    """
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        packed = fcntl.ioctl(sock.fileno(), _SIOCGIFADDR, struct.pack("256s", name.encode()[:15]))
    except OSError as exc:
        raise DanceboxError(f"OSC input: interface {name!r} has no IPv4 address ({exc.strerror}); "
                            "give an address in [osc_input] bind, or check the network") from None
    finally:
        sock.close()
    return socket.inet_ntoa(packed[20:24])


def resolve_bind(bind: str) -> str:
    """An address stays as it is; anything else is taken as an interface name."""
    try:
        ipaddress.ip_address(bind)
        return bind
    except ValueError:
        return interface_address(bind)


def parse_message(address: str, args: list[Any], prefix: str) -> tuple[str, float | None]:
    """``(action, value)`` of one OSC message.

    Raises
    ------
    ValueError
        Unknown address, or a missing or non-numeric value, saying which.
    """
    base = prefix.rstrip("/")
    if not address.startswith(base + "/"):
        raise ValueError(f"address {address!r} is not under {base}/")
    action = address[len(base) + 1:]
    if action not in ACTIONS:
        raise ValueError(f"unknown address {address!r}: expected {', '.join(base + '/' + a for a in ACTIONS)}")
    if action in ("intensity", "gain"):
        if not args or isinstance(args[0], (str, bytes, bool)) or not isinstance(args[0], (int, float)):
            raise ValueError(f"{address} needs a number, got {args!r}")
        value = float(args[0])
        if action == "gain" and not 0.05 <= value <= 20.0:
            raise ValueError(f"{address} {value:g}: a gain factor is between 0.05 and 20")
        if action == "intensity" and value > 1.0:
            raise ValueError(f"{address} {value:g}: an intensity is at most 1 (negative releases it)")
        return action, value
    return action, None


class OscControl:
    """The OSC show-control server (a python-osc UDP server in a thread).

    Parameters
    ----------
    section : dict
        The checked ``[osc_input]`` section: ``enabled``, ``bind``, ``port``, ``prefix``, ``allow_from``.
    """

    def __init__(self, section: dict[str, Any] | None = None):
        self.commands: queue.Queue[Command] = queue.Queue(maxsize=256)
        self.received = 0
        self.rejected = 0
        self.last_error: str | None = None
        self._server = None
        self._thread: threading.Thread | None = None
        self.address: tuple[str, int] | None = None
        self.section: dict[str, Any] = {}
        if section:
            self.configure(section)

    def configure(self, section: dict[str, Any]) -> None:
        """(Re)start on the section's address; off when not enabled.

        Raises
        ------
        DanceboxError
            The interface or port cannot be used (the part stays off).
        """
        if section == self.section and (self._server is not None or not section.get("enabled")):
            return
        self.close()
        self.section = dict(section)
        if not section.get("enabled"):
            return
        try:
            from pythonosc.dispatcher import Dispatcher
            from pythonosc.osc_server import ThreadingOSCUDPServer
        except ImportError:
            raise DanceboxError("OSC input needs python-osc (the device extras: pip install "
                                "'dancebox[device]'), or set [osc_input] enabled = false") from None

        self.prefix = section.get("prefix") or "/dancebox"
        self.allow = [ipaddress.ip_network(a, strict=False) for a in section.get("allow_from", [])]
        host = resolve_bind(section.get("bind") or "127.0.0.1")
        dispatcher = Dispatcher()
        dispatcher.set_default_handler(self._handle, needs_reply_address=True)
        try:
            self._server = ThreadingOSCUDPServer((host, int(section.get("port", 9001))), dispatcher)
        except OSError as exc:
            raise DanceboxError(f"OSC input cannot listen on {host}:{section.get('port')}: {exc.strerror}") from None
        self.address = self._server.server_address[:2]
        self._thread = threading.Thread(target=self._server.serve_forever, name="osc-input", daemon=True)
        self._thread.start()
        log.info("OSC show control on %s:%d (%s/start, /stop, /next, /intensity, /gain)",
                 *self.address, self.prefix)

    def _handle(self, client: tuple[str, int], address: str, *args: Any) -> None:
        sender = client[0]
        if self.allow and not any(ipaddress.ip_address(sender) in net for net in self.allow):
            self._reject(f"{address} from {sender}: not in allow_from")
            return
        try:
            action, value = parse_message(address, list(args), self.prefix)
        except ValueError as exc:
            self._reject(f"{exc} (from {sender})")
            return
        try:
            self.commands.put_nowait(Command(action, value, sender))
            self.received += 1
        except queue.Full:
            self._reject(f"{address} from {sender}: too many commands waiting")

    def _reject(self, why: str) -> None:
        self.rejected += 1
        self.last_error = why
        if self.rejected <= 10 or self.rejected % 1000 == 0:
            log.warning("OSC input ignored: %s", why)

    def pending(self) -> list[Command]:
        """Commands received since the last call, in order (never blocks)."""
        out = []
        while True:
            try:
                out.append(self.commands.get_nowait())
            except queue.Empty:
                return out

    def status(self) -> dict[str, Any]:
        return {"listening": f"{self.address[0]}:{self.address[1]}" if self._server else None,
                "received": self.received, "rejected": self.rejected, "last_error": self.last_error}

    def close(self) -> None:
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._server = None
            self.address = None
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
