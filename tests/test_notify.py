"""sd_notify on a real AF_UNIX datagram socket, through libsystemd and through the plain fallback."""

from __future__ import annotations

import logging
import os
import socket
import time

import pytest

from appliance import notify
from appliance.notify import Notifier


@pytest.fixture
def notify_socket(tmp_path):
    path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.settimeout(2.0)
    yield path, sock
    sock.close()


def received(sock: socket.socket) -> list[str]:
    return sock.recv(4096).decode().splitlines()


def test_plain_datagram_fallback(notify_socket):
    path, sock = notify_socket
    n = Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "4000000"})
    assert n.enabled and n.watchdog_interval == 2.0
    assert n.ready("song x | sensor connected")
    assert received(sock) == ["READY=1", "STATUS=song x | sensor connected"]
    assert n.watchdog(now=100.0)
    assert received(sock) == ["WATCHDOG=1"]
    assert not n.watchdog(now=101.0)  # rate-limited to half of WATCHDOG_USEC
    assert n.watchdog(now=102.5)
    assert received(sock) == ["WATCHDOG=1"]
    assert n.status("halted: bad\nconfig")
    assert received(sock) == ["STATUS=halted: bad config"]  # one line, as systemctl shows it
    assert not n.status("halted: bad\nconfig")  # repeated text is not resent
    assert n.stopping()
    assert received(sock) == ["STOPPING=1"]
    assert n.sent == 5
    n.close()


def test_through_libsystemd(notify_socket, monkeypatch):
    pytest.importorskip("systemd.daemon")
    path, sock = notify_socket
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    monkeypatch.delenv("WATCHDOG_USEC", raising=False)
    n = Notifier(use_libsystemd=True)
    assert n._sd_notify is not None
    assert n.ready()
    assert received(sock) == ["READY=1"]
    assert n.watchdog(now=10.0) and received(sock) == ["WATCHDOG=1"]


def test_a_receiver_that_stopped_reading_never_blocks_the_loop(notify_socket):
    path, sock = notify_socket  # nobody reads it: its queue fills after a few datagrams
    n = Notifier({"NOTIFY_SOCKET": path})
    began = time.monotonic()
    results = [n.notify(f"STATUS=frame {k}") for k in range(200)]
    assert time.monotonic() - began < 1.0
    assert results[0] and not all(results)  # the first ones went, the rest were dropped
    n.close()


def test_abstract_socket_address():
    name = f"dancebox-test-{os.getpid()}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind("\0" + name)
    sock.settimeout(2.0)
    try:
        n = Notifier({"NOTIFY_SOCKET": "@" + name})
        assert n.notify("READY=1")
        assert received(sock) == ["READY=1"]
    finally:
        sock.close()


def test_no_systemd_means_no_op():
    n = Notifier({})
    assert not n.enabled and n.watchdog_interval is None
    assert not n.ready("x") and not n.watchdog() and not n.status("y")
    assert n.sent == 0


def test_a_vanished_socket_never_raises(tmp_path):
    n = Notifier({"NOTIFY_SOCKET": str(tmp_path / "gone.sock")})
    assert n.notify("READY=1") is False


def test_watchdog_meant_for_another_process_is_ignored():
    n = Notifier({"NOTIFY_SOCKET": "/x", "WATCHDOG_USEC": "1000000", "WATCHDOG_PID": str(os.getpid() + 1)})
    assert n.watchdog_interval is None
    n = Notifier({"NOTIFY_SOCKET": "/x", "WATCHDOG_USEC": "1000000", "WATCHDOG_PID": str(os.getpid())})
    assert n.watchdog_interval == 0.5


def test_logging_goes_to_the_journal_under_systemd_and_to_stderr_otherwise():
    pytest.importorskip("systemd.journal")
    from systemd.journal import JournalHandler

    root = logging.getLogger()
    level = root.level
    try:
        handler = notify.setup_logging("info", {"INVOCATION_ID": "abc"})
        assert isinstance(handler, JournalHandler)
        handler = notify.setup_logging("debug", {})
        assert isinstance(handler, logging.StreamHandler) and not isinstance(handler, JournalHandler)
        assert root.level == logging.DEBUG
        assert sum(getattr(h, "_dancebox", False) for h in root.handlers) == 1  # replaced, not stacked
    finally:
        root.removeHandler(handler)
        root.setLevel(level)


def test_grace_widens_the_watchdog_for_one_slow_step_and_restores_it(notify_socket):
    path, sock = notify_socket
    n = Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "10000000"})
    with n.grace(300):
        assert received(sock) == ["WATCHDOG=1", "WATCHDOG_USEC=300000000"]
    assert received(sock) == ["WATCHDOG=1", "WATCHDOG_USEC=10000000"]
    with pytest.raises(RuntimeError):  # a step that fails still gives the watchdog back
        with n.grace(300):
            received(sock)
            raise RuntimeError("slow step failed")
    assert received(sock) == ["WATCHDOG=1", "WATCHDOG_USEC=10000000"]
    with n.grace(3):  # fits in the watchdog as it is: nothing to widen
        pass
    with Notifier({"NOTIFY_SOCKET": path}).grace(300):  # no watchdog set: nothing at all
        pass
    sock.settimeout(0.2)
    with pytest.raises(TimeoutError):
        sock.recv(4096)
