"""The control socket: remote configuration of a running box (over SSH), JSON lines on a UNIX socket.

Protocol: the client sends one JSON object per line and reads one JSON object per line back.

==========================================  ==============================================
request                                     reply
==========================================  ==============================================
``{"cmd": "status"}``                       ``{"ok": true, "song": ..., "position": ...}``
``{"cmd": "set", "key": K, "value": V}``    ``{"ok": true, "key": K, "value": checked V}``
``{"cmd": "load", "path": P}``              ``{"ok": true, "song": ...}``
``{"cmd": "reload"}``                       ``{"ok": true}`` or ``{"ok": false, "error": why}``
``{"cmd": "calibrate"}``                    ``{"ok": true}``
==========================================  ==============================================

The socket is made ``0660`` and handed to the service's group when that group exists, so only
its members (the admin user) may steer the box. Every request except ``status`` is carried out
by the daemon's main loop (which owns all state); the server thread only hands it over and waits.
"""

from __future__ import annotations

import argparse
import errno
import grp
import json
import logging
import os
import queue
import socket
import stat
import sys
import threading
import time
from typing import Any, Callable

from .errors import DanceboxError

log = logging.getLogger(__name__)

DEFAULT_SOCKET = "/run/dancebox/control.sock"
COMMANDS = ("status", "set", "load", "reload", "calibrate")
MAX_LINE = 64 * 1024    # longest request; a client never makes the daemon buffer more
BACKLOG = 128           # connections the kernel queues while the clients before them are served
MAX_CLIENTS = 32        # client threads at once; the rest wait in the backlog, not in memory
# `load` opens a whole database on the main loop: seconds on a Pi, a minute on an emulated or
# busy CPU. Its reply may take this long (the daemon and `ctl` both), the others reply_timeout.
LOAD_REPLY_S = 120.0


class ControlError(DanceboxError):
    """The control socket cannot be opened, or a request to it failed."""


class Request:
    """A request waiting for the main loop: `message` in, `answer(reply)` out."""

    def __init__(self, message: dict):
        self.message = message
        self.reply: dict | None = None
        self._done = threading.Event()

    def answer(self, reply: dict) -> None:
        self.reply = reply
        self._done.set()

    def wait(self, timeout: float) -> dict:
        if not self._done.wait(timeout):
            return {"ok": False, "error": f"the daemon did not answer within {timeout:g} s (busy or halted?)"}
        return self.reply or {"ok": False, "error": "no reply"}


class ControlServer:
    """Serves the control socket in a thread.

    Parameters
    ----------
    path : str
        Socket path; a stale socket left by a crash is replaced, a live one is an error.
    status : callable () -> dict
        Returns the latest published status (answered directly, without the main loop).
    group : str
        Group that may use the socket; ignored (with a log line) when it does not exist.
    reply_timeout : float
        How long a request waits for the main loop.

    Attributes
    ----------
    requests : queue.Queue of Request
        Requests for the main loop; drain with :meth:`pending`.
    """

    def __init__(self, path: str, status: Callable[[], dict], *, group: str = "",
                 reply_timeout: float = 10.0):
        self.path = path
        self.status = status
        self.reply_timeout = reply_timeout
        self.requests: queue.Queue[Request] = queue.Queue()
        self._stop = threading.Event()
        self._slots = threading.BoundedSemaphore(MAX_CLIENTS)
        self._socket = self._bind(path, group)
        self._thread = threading.Thread(target=self._serve, name="control", daemon=True)

    def _bind(self, path: str, group: str) -> socket.socket:
        _remove_stale(path)
        folder = os.path.dirname(path)
        if folder and not os.path.isdir(folder):
            try:
                os.makedirs(folder, mode=0o750, exist_ok=True)
            except OSError as exc:
                raise ControlError(f"cannot create {folder} for the control socket: {exc.strerror}") from None
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
        # umask so the socket never exists with wider permissions, even for a moment.
        old = os.umask(0o117)
        try:
            sock.bind(path)
        except OSError as exc:
            sock.close()
            raise ControlError(f"cannot bind the control socket {path}: {exc.strerror}") from None
        finally:
            os.umask(old)
        os.chmod(path, 0o660)
        _give_to_group(path, group)
        sock.listen(BACKLOG)
        sock.settimeout(0.25)
        return sock

    def start(self) -> "ControlServer":
        self._thread.start()
        return self

    def pending(self) -> list[Request]:
        """Requests waiting for the main loop (never blocks)."""
        out = []
        while True:
            try:
                out.append(self.requests.get_nowait())
            except queue.Empty:
                return out

    def close(self) -> None:
        self._stop.set()
        try:
            self._socket.shutdown(socket.SHUT_RDWR)  # wakes accept() at once on Linux
        except OSError:
            pass
        if self._thread.is_alive():
            self._thread.join(2.0)
        self._socket.close()
        try:
            if stat.S_ISSOCK(os.lstat(self.path).st_mode):
                os.unlink(self.path)
        except OSError:
            pass

    # ------------------------------------------------------------------ serving
    def _serve(self) -> None:
        while not self._stop.is_set():
            if not self._slots.acquire(timeout=0.25):
                continue  # every slot busy: new clients wait in the kernel's backlog
            try:
                conn, _ = self._socket.accept()
            except (TimeoutError, OSError):
                self._slots.release()
                if self._stop.is_set():
                    return
                continue
            # One thread per client so a slow client never blocks another (bounded by the slots).
            threading.Thread(target=self._client, args=(conn,), name="control-client", daemon=True).start()

    def _client(self, conn: socket.socket) -> None:
        try:
            with conn:
                conn.settimeout(30.0)
                buffer = bytearray()
                while True:
                    line = _next_line(conn, buffer)
                    if line is None:
                        return  # the client went away
                    if len(line) > MAX_LINE:
                        self._send(conn, {"ok": False, "error": f"request longer than {MAX_LINE} bytes"})
                        return
                    self._send(conn, self.handle_line(line))
        except (OSError, ValueError):
            return  # the client went away mid-reply
        except Exception:  # a reply that cannot be made must not end the server
            log.exception("control client failed")
        finally:
            self._slots.release()

    @staticmethod
    def _send(conn: socket.socket, reply: dict) -> None:
        conn.sendall(json.dumps(reply, default=_jsonable).encode() + b"\n")

    def handle_line(self, line: bytes) -> dict:
        """Answer one request line (the protocol, without the socket)."""
        try:
            message = json.loads(line)
        except ValueError as exc:
            return {"ok": False, "error": f"not a JSON object: {exc}"}
        if not isinstance(message, dict) or message.get("cmd") not in COMMANDS:
            cmd = message.get("cmd") if isinstance(message, dict) else None
            return {"ok": False, "error": f"unknown command {cmd!r}: expected one of {', '.join(COMMANDS)}"}
        if message["cmd"] == "status":
            return dict(self.status(), ok=True)
        request = Request(message)
        self.requests.put(request)
        wait = max(self.reply_timeout, LOAD_REPLY_S) if message["cmd"] == "load" else self.reply_timeout
        return request.wait(wait)


def _next_line(conn: socket.socket, buffer: bytearray) -> bytes | None:
    """The next request line, buffering at most MAX_LINE + 1 bytes (a longer one is returned cut,
    so the caller refuses it); None at end of stream."""
    while True:
        end = buffer.find(b"\n")
        if end >= 0:
            line = bytes(buffer[:end + 1])
            del buffer[:end + 1]
            return line
        if len(buffer) > MAX_LINE:
            return bytes(buffer)
        chunk = conn.recv(MAX_LINE + 1 - len(buffer))
        if not chunk:
            return bytes(buffer) if buffer.strip() else None
        buffer.extend(chunk)


# ---------------------------------------------------------------------------------- what a remote may name
def remote_setting_problem(key: str, value: Any, state_dir: str) -> str | None:
    """Why `key` = `value`, asked over the socket, is refused (None: it may go to the schema).

    A client of the socket may steer the box but not use the service's rights elsewhere: every
    path it names must lie in the service's state directory (devices under /dev for sensors),
    and the socket's own settings are changed only in the config file.
    """
    from .config import SCHEMA, List, Path

    section, _, name = str(key).partition(".")
    if section == "control":
        return (f"{key} cannot be changed over the control socket (it is the socket itself): "
                "edit the config file and reload")
    option = SCHEMA.get(section, {}).get(name)
    if option is None:
        return None  # the schema says what is wrong with the key
    values = value if isinstance(value, list) else [value]
    texts = [v for v in values if isinstance(v, str) and v]
    if key == "sensor.url":
        return next(filter(None, (_sensor_url_problem(key, url, state_dir) for url in texts)), None)
    kind = option.value.item if isinstance(option.value, List) else option.value
    if isinstance(kind, Path):
        return next(filter(None, (_outside(key, path, state_dir) for path in texts)), None)
    return None


def _sensor_url_problem(key: str, url: str, state_dir: str) -> str | None:
    from urllib.parse import urlsplit

    from .sensors.sources import replay_path

    url = url.strip()
    if url.startswith("replay:"):
        try:
            path, _ = replay_path(url)
        except DanceboxError as exc:
            return str(exc)
        return _outside(key, path, state_dir)
    if url.startswith(("serial:", "hidraw:")):
        return _outside(key, urlsplit(url).path, "/dev", what="device")
    return None


def _outside(key: str, path: str, folder: str, *, what: str = "path") -> str | None:
    if "\0" in path:
        return f"{key}: a {what} cannot contain a NUL character"
    real, root = os.path.realpath(os.path.expanduser(path)), os.path.realpath(folder)
    if real == root or real.startswith(root.rstrip("/") + "/"):
        return None
    return (f"{key}: {path} is outside {folder}, the only place a {what} given over the control "
            f"socket may be (put the file there, or set it in the config file and reload)")


def _jsonable(value: Any) -> Any:
    if hasattr(value, "tolist"):
        return value.tolist()
    return str(value)


def _remove_stale(path: str) -> None:
    try:
        mode = os.lstat(path).st_mode
    except FileNotFoundError:
        return
    if not stat.S_ISSOCK(mode):
        raise ControlError(f"{path} exists and is not a socket: refusing to replace it")
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        probe.connect(path)
    except OSError:
        os.unlink(path)  # left over by a daemon that died
        return
    finally:
        probe.close()
    raise ControlError(f"{path}: another dancebox daemon is already listening there")


def _give_to_group(path: str, group: str) -> None:
    if not group:
        return
    try:
        gid = grp.getgrnam(group).gr_gid
    except KeyError:
        log.info("group %r does not exist: the control socket %s stays with the daemon's group", group, path)
        return
    try:
        os.chown(path, -1, gid)
    except PermissionError:
        log.warning("cannot give the control socket %s to group %r (not a member?)", path, group)


# ---------------------------------------------------------------------------------- the client
def send_command(path: str, message: dict, timeout: float = 15.0) -> dict:
    """Send one request and return the reply.

    Raises
    ------
    ControlError
        No daemon at `path`, permission denied, or no reply in time.
    """
    deadline = time.monotonic() + timeout
    try:
        sock = _connect(path, deadline)
    except FileNotFoundError:
        raise ControlError(f"no control socket at {path}: is the dancebox service running?") from None
    except PermissionError:
        raise ControlError(f"permission denied on {path}: are you in the dancebox group?") from None
    except TimeoutError:
        raise ControlError(f"{path}: the daemon took no connection within {timeout:g} s (busy?)") from None
    except OSError as exc:
        raise ControlError(f"cannot connect to {path}: {exc.strerror or exc}") from None
    sock.settimeout(max(deadline - time.monotonic(), 0.1))
    with sock:
        try:
            sock.sendall(json.dumps(message).encode() + b"\n")
            line = sock.makefile("rb").readline()
        except TimeoutError:
            raise ControlError(f"{path}: no reply within {timeout:g} s") from None
        except OSError as exc:
            raise ControlError(f"{path}: {exc.strerror or exc}") from None
    if not line:
        raise ControlError(f"{path}: the daemon closed the connection without a reply")
    try:
        return json.loads(line)
    except ValueError:
        raise ControlError(f"{path}: the reply is not JSON: {line[:80]!r}") from None


def _connect(path: str, deadline: float) -> socket.socket:
    """A connected socket; a full backlog (EAGAIN) means a busy daemon, so wait and try again."""
    pause = 0.005
    while True:
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
        sock.settimeout(max(deadline - time.monotonic(), 0.05))
        try:
            sock.connect(path)
            return sock
        except OSError as exc:
            sock.close()
            if exc.errno not in (errno.EAGAIN, errno.EWOULDBLOCK) and not isinstance(exc, TimeoutError):
                raise
            if time.monotonic() + pause > deadline:
                raise TimeoutError from None
        time.sleep(pause)
        pause = min(pause * 2, 0.2)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``dancebox ctl`` to the command line."""
    parser = subparsers.add_parser("ctl", help="steer a running dancebox daemon (status, set, load ...)")
    parser.add_argument("--socket", default=os.environ.get("DANCEBOX_SOCKET", DEFAULT_SOCKET),
                        help=f"control socket (default {DEFAULT_SOCKET} or $DANCEBOX_SOCKET)")
    parser.add_argument("--json", action="store_true", help="print the reply as one JSON object")
    parser.add_argument("--timeout", type=float, default=None,
                        help=f"seconds to wait for the reply (15, or {LOAD_REPLY_S + 10:g} for load)")
    actions = parser.add_subparsers(dest="ctl_command", required=True)
    actions.add_parser("status", help="song, position, fps, sensor, intensities, halted message")
    setting = actions.add_parser("set", help="change a setting (checked like the config file)")
    setting.add_argument("key", help="section.key, e.g. engine.alpha")
    setting.add_argument("value", help="TOML value (0.5, true, \"text\") or plain text")
    load = actions.add_parser("load", help="switch to another song database")
    load.add_argument("path", help="the .dbx file (a path on the box)")
    actions.add_parser("reload", help="re-read the config file (a bad one is refused)")
    actions.add_parser("calibrate", help="take the sensor's current reading as rest")
    parser.set_defaults(handler=_ctl_command)


def _ctl_command(args: argparse.Namespace) -> int:
    message: dict[str, Any] = {"cmd": args.ctl_command}
    if args.ctl_command == "set":
        from .config import parse_setting
        message.update(key=args.key, value=parse_setting(args.key, args.value))
    elif args.ctl_command == "load":
        message["path"] = os.path.abspath(args.path)
    timeout = args.timeout if args.timeout is not None else (
        LOAD_REPLY_S + 10 if args.ctl_command == "load" else 15.0)
    reply = send_command(args.socket, message, timeout)
    if args.json:
        print(json.dumps(reply))
    elif not reply.get("ok"):
        print(f"dancebox ctl: {reply.get('error', 'failed')}", file=sys.stderr)
    elif args.ctl_command == "status":
        for key, value in reply.items():
            if key != "ok":
                print(f"{key:18s} {value}")
    else:
        extra = {k: v for k, v in reply.items() if k != "ok"}
        print("ok" + (" " + json.dumps(extra) if extra else ""))
    return 0 if reply.get("ok") else 1
