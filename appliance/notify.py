"""systemd integration: readiness, watchdog and status notifications, and where logs go.

Under ``Type=notify`` systemd sets ``$NOTIFY_SOCKET``; the daemon says ``READY=1`` once it runs,
``WATCHDOG=1`` from its main loop (so a hung loop, not only a dead process, gets restarted) and
``STATUS=...`` with what an operator wants to see in ``systemctl status``. Without systemd every
call is a no-op. A datagram is sent to the socket directly (the protocol is one datagram of
``KEY=VALUE`` lines) from a non-blocking socket: when the receiver's queue is full (a stalled
manager, a test that stopped reading) the message is dropped, and the main loop never waits on it
(libsystemd's ``sd_notify`` blocks in that case, so it is used only when asked for).
"""

from __future__ import annotations

import logging
import os
import socket
import sys
import time
from contextlib import contextmanager
from typing import Iterator, Mapping

log = logging.getLogger(__name__)


class Notifier:
    """Sends sd_notify messages to ``$NOTIFY_SOCKET``, or nothing when it is unset.

    Parameters
    ----------
    environ : mapping, optional
        Where ``NOTIFY_SOCKET`` and ``WATCHDOG_USEC`` are read; ``os.environ`` by default.
    use_libsystemd : bool
        Use systemd-python's blocking ``sd_notify`` (True) instead of the non-blocking datagram.

    Attributes
    ----------
    enabled : bool
        A notify socket was given.
    watchdog_interval : float or None
        Seconds between watchdog pings (half of ``WATCHDOG_USEC``), None when no watchdog is set.
    sent : int
        Messages sent so far.
    """

    def __init__(self, environ: Mapping[str, str] | None = None, *, use_libsystemd: bool = False):
        env = os.environ if environ is None else environ
        self.address = env.get("NOTIFY_SOCKET") or None
        self.enabled = self.address is not None
        self.watchdog_interval = _watchdog_interval(env)
        self.sent = 0
        self._last_status: str | None = None
        self._last_watchdog = 0.0
        self._socket: socket.socket | None = None
        self._sd_notify = None
        # libsystemd reads $NOTIFY_SOCKET itself, so it is only used when we read the real environ.
        if self.enabled and use_libsystemd and environ is None:
            try:
                from systemd import daemon as sd_daemon
                self._sd_notify = sd_daemon.notify
            except ImportError:
                pass

    def notify(self, message: str) -> bool:
        """Send one message (``"READY=1"``, ``"STATUS=..."``); False if not sent (never raises)."""
        if not self.enabled:
            return False
        try:
            if self._sd_notify is not None:
                ok = bool(self._sd_notify(message))
            else:
                ok = self._send(message.encode("utf-8", errors="replace"))
        except OSError as exc:
            # systemd went away or the socket is full: losing a status line must not stop the dance.
            log.debug("sd_notify %r failed: %s", message[:40], exc)
            return False
        self.sent += ok
        return ok

    def _send(self, payload: bytes) -> bool:
        address = self.address
        if address.startswith("@"):
            address = "\0" + address[1:]  # abstract namespace
        if self._socket is None:
            self._socket = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC | socket.SOCK_NONBLOCK)
        self._socket.sendto(payload, address)  # BlockingIOError (an OSError) when the queue is full
        return True

    def ready(self, status: str | None = None) -> bool:
        """Tell systemd that startup is done (and, optionally, the first status)."""
        message = "READY=1"
        if status is not None:
            message += "\nSTATUS=" + _one_line(status)
            self._last_status = status
        return self.notify(message)

    def status(self, text: str) -> bool:
        """Set the status line shown by ``systemctl status``; repeated texts are not resent."""
        if text == self._last_status:
            return False
        self._last_status = text
        return self.notify("STATUS=" + _one_line(text))

    def watchdog(self, now: float | None = None) -> bool:
        """Ping the watchdog, at most every `watchdog_interval` (every 1 s when none is set)."""
        now = time.monotonic() if now is None else now
        interval = self.watchdog_interval or 1.0
        if now - self._last_watchdog < interval:
            return False
        self._last_watchdog = now
        return self.notify("WATCHDOG=1")

    @contextmanager
    def grace(self, seconds: float) -> Iterator[None]:
        """Widen the watchdog to `seconds` for one known-slow step, then restore it.

        The first frame compiles the shaders (seconds on a software renderer such as llvmpipe)
        and a ``ctl load`` opens a whole database, both on the main loop: with ``WatchdogSec=10``
        systemd would kill the daemon in the middle and again after every restart. systemd (236+)
        takes ``WATCHDOG_USEC=`` at run time; a step that really hangs is still killed, only later.
        Nothing is sent when no watchdog is set, or when the step fits in the watchdog anyway.
        """
        usec = int(round(self.watchdog_interval * 2e6)) if self.watchdog_interval else 0
        widen = usec > 0 and seconds * 1e6 > usec
        if widen:
            self.notify(f"WATCHDOG=1\nWATCHDOG_USEC={int(seconds * 1e6)}")
        try:
            yield
        finally:
            if widen:
                self.notify(f"WATCHDOG=1\nWATCHDOG_USEC={usec}")
                self._last_watchdog = time.monotonic()

    def reloading(self) -> bool:
        return self.notify("RELOADING=1")

    def stopping(self) -> bool:
        return self.notify("STOPPING=1")

    def close(self) -> None:
        if self._socket is not None:
            self._socket.close()
            self._socket = None


def _one_line(text: str) -> str:
    return " ".join(str(text).split())[:400]


def _watchdog_interval(env: Mapping[str, str]) -> float | None:
    try:
        usec = int(env.get("WATCHDOG_USEC", ""))
    except ValueError:
        return None
    pid = env.get("WATCHDOG_PID")
    if pid and pid.isdigit() and int(pid) != os.getpid():
        return None  # the watchdog is meant for another process
    return usec / 2e6 if usec > 0 else None


def under_systemd(environ: Mapping[str, str] | None = None) -> bool:
    """True when started by systemd (its journal stream or invocation id is in the environment)."""
    env = os.environ if environ is None else environ
    return bool(env.get("JOURNAL_STREAM") or env.get("INVOCATION_ID"))


def setup_logging(level: str | int = "info", environ: Mapping[str, str] | None = None) -> logging.Handler:
    """Send the root logger to the journal under systemd, to stderr otherwise.

    Returns
    -------
    logging.Handler
        The handler installed (replacing one installed by an earlier call).
    """
    root = logging.getLogger()
    for handler in list(root.handlers):
        if getattr(handler, "_dancebox", False):
            root.removeHandler(handler)
    handler: logging.Handler | None = None
    if under_systemd(environ):
        try:
            from systemd.journal import JournalHandler
            handler = JournalHandler(SYSLOG_IDENTIFIER="dancebox")
            handler.setFormatter(logging.Formatter("%(name)s: %(message)s"))
        except ImportError:
            handler = None  # stderr reaches the journal too, through JOURNAL_STREAM
    if handler is None:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    handler._dancebox = True  # type: ignore[attr-defined]
    root.addHandler(handler)
    root.setLevel(level.upper() if isinstance(level, str) else level)
    return handler
