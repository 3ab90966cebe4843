"""Push a song database to a box over SSH, verify it there, swap it in atomically.

    dancebox-deploy --host USER@BOX [--port N] [--identity KEY] SONG.dbx [--song AUDIO]
                    [--activate] [--remote-dir /var/lib/dancebox/songs] [--remote-dancebox dancebox]
    dancebox-deploy status --host USER@BOX [--json]

Everything goes through the system's OpenSSH client (``ssh`` and ``scp`` subprocesses, in batch
mode so that nothing ever waits for a password). One deploy is, in order:

1. prepare: make the remote directory, delete uploads a cut-off deploy left behind, check that
   the box has room for the new files next to the old ones;
2. upload each file to a hidden temporary name in the same directory (``.dancebox-upload-*``);
3. verify on the box: ``sha256sum`` must equal the local file's SHA-256 (byte equality) and
   ``dancebox db verify TMP --json`` must accept the database's own checksum;
4. commit: ``mv -f TMP FINAL``, a rename on one filesystem, so the daemon (or a reboot) sees
   either the old file or the new one, never half of one; the song's audio goes first so that a
   database never points at missing audio;
5. with ``--activate``: point ``current.dbx`` at the new database (an atomic symlink swap: what
   the daemon loads at start) and tell the running daemon ``dancebox ctl load FINAL``.

A copy cut off at any point before step 4 leaves the old database in place and working.
One deploy at a time per box: step 1 removes every stale upload in the directory.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import hashlib
import json
import os
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator, Sequence

from appliance.control import LOAD_REPLY_S
from appliance.errors import DanceboxError

DEFAULT_REMOTE_DIR = "/var/lib/dancebox/songs"
CURRENT_LINK = "current.dbx"
UPLOAD_PREFIX = ".dancebox-upload-"
# Room kept free on the box beyond the new files: a full SD card breaks the journal and the daemon.
FREE_SPACE_MARGIN = 16 * 1024 * 1024
# ssh exits with 255 for its own errors (connection, authentication), else with the remote status.
SSH_FAILED = 255
COMMAND_NOT_FOUND = 127


class DeployError(DanceboxError):
    """A deploy that could not finish; the box keeps its previous database."""


class HostUnreachable(DeployError):
    """The box did not answer on the network."""


class AuthenticationFailed(DeployError):
    """The box answered but refused the key (or its host key is unknown or changed)."""


class RemoteDiskFull(DeployError):
    """The box has no room for the new files."""


class ChecksumMismatch(DeployError):
    """The file on the box is not the file sent, or the database fails its own checksum."""


class CopyInterrupted(DeployError):
    """The connection broke while copying."""


class DaemonNotAnswering(DeployError):
    """The files are on the box, but the daemon's control socket did not answer."""


@dataclass(frozen=True)
class SshTarget:
    """How to reach a box with the system's OpenSSH client.

    Parameters
    ----------
    host : str
        ``USER@BOX`` or ``BOX`` (a name from ``~/.ssh/config`` works too).
    port : int or None
        SSH port; None leaves it to ssh (22 or the ssh config).
    identity : str or None
        Private key file (``ssh -i``).
    strict_host_key_checking : str
        ``yes`` (the box must be in known_hosts), ``accept-new`` (first contact is trusted and
        remembered, a changed key is refused) or ``no``.
    known_hosts : str or None
        A known_hosts file instead of ``~/.ssh/known_hosts``.
    options : tuple of str
        More ``-o KEY=VALUE`` options passed through (e.g. ``ProxyJump=gateway``).
    connect_timeout : int
        Seconds to wait for the box to answer.
    config_file : str or None
        An ssh config file instead of ``~/.ssh/config`` (``ssh -F``).
    """

    host: str
    port: int | None = None
    identity: str | None = None
    strict_host_key_checking: str = "accept-new"
    known_hosts: str | None = None
    options: tuple[str, ...] = ()
    connect_timeout: int = 10
    config_file: str | None = None

    def common_options(self) -> list[str]:
        """Options shared by ssh and scp: batch mode, host keys, keepalives."""
        opts = [
            "BatchMode=yes",
            f"StrictHostKeyChecking={self.strict_host_key_checking}",
            f"ConnectTimeout={self.connect_timeout}",
            # A gallery's Wi-Fi drops: notice a dead link in ~15 s instead of hanging forever.
            "ServerAliveInterval=5",
            "ServerAliveCountMax=3",
        ]
        if self.known_hosts:
            opts.append(f"UserKnownHostsFile={self.known_hosts}")
        if self.identity:
            opts.append("IdentitiesOnly=yes")
        opts.extend(self.options)
        argv: list[str] = ["-F", self.config_file] if self.config_file else []
        for opt in opts:
            argv += ["-o", opt]
        if self.identity:
            argv += ["-i", self.identity]
        return argv

    def ssh_argv(self, remote_command: str) -> list[str]:
        """The ssh command line running ``remote_command`` (a shell string) on the box."""
        port = ["-p", str(self.port)] if self.port else []
        return ["ssh", *self.common_options(), *port, "-T", self.host, "--", remote_command]

    def scp_argv(self, local: Path, remote_path: str) -> list[str]:
        """The scp command line copying ``local`` to ``remote_path`` on the box."""
        port = ["-P", str(self.port)] if self.port else []
        return ["scp", "-q", *self.common_options(), *port, "--", str(local),
                f"{self.scp_host()}:{remote_path}"]

    def scp_host(self) -> str:
        """The host part for scp: an IPv6 literal needs brackets there, unlike for ssh."""
        user, sep, name = self.host.rpartition("@")
        if ":" in name and not name.startswith("["):
            name = f"[{name}]"
        return f"{user}{sep}{name}"


@dataclass
class Upload:
    """One file on its way to the box."""

    local: Path
    remote_tmp: str
    remote_final: str
    sha256: str
    size: int


@dataclass
class DeployResult:
    """What a deploy did, for the log and for tests."""

    host: str
    database: str
    sha256: str
    size: int
    song: str | None = None
    activated: bool = False
    removed_stale: list[str] = field(default_factory=list)
    db_verify: dict | None = None
    warnings: list[str] = field(default_factory=list)
    seconds: float = 0.0


Say = Callable[[str], None]


def _say_stderr(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def sha256_of(path: Path) -> str:
    """SHA-256 of a file, hex."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def classify_ssh_failure(stderr: str, target: SshTarget, what: str) -> DeployError:
    """Turn OpenSSH's own error output into an error that names the likely cause.

    Parameters
    ----------
    stderr : str
        What ssh or scp wrote to stderr.
    target : SshTarget
        The box, for the message.
    what : str
        The step that failed ("copying SONG.dbx", "checking the box's free space", ...).
    """
    text = stderr.strip()
    last = text.splitlines()[-1] if text else "no error output"
    where = f"{target.host}" + (f" port {target.port}" if target.port else "")
    lowered = text.lower()
    if "no space left on device" in lowered or "disk quota exceeded" in lowered:
        return RemoteDiskFull(
            f"{what}: the box's disk is full ({last}); remove old databases on {where} or "
            f"use a larger SD card. The previous database is untouched.")
    if "host key verification failed" in lowered or "remote host identification has changed" in lowered:
        return AuthenticationFailed(
            f"{what}: the host key of {where} is unknown or has changed ({last}). If the box was "
            f"reinstalled, remove its old key with `ssh-keygen -R <box>`; otherwise someone else "
            f"may be answering at that address.")
    if ("permission denied (" in lowered or "too many authentication failures" in lowered
            or "no more authentication methods" in lowered):
        return AuthenticationFailed(
            f"{what}: {where} refused the login ({last}). Likely cause: the key is not in the "
            f"box's ~/.ssh/authorized_keys, or the wrong user or --identity was given.")
    if ("identity file" in lowered and "not accessible" in lowered) or "load key" in lowered:
        return AuthenticationFailed(f"{what}: cannot use the identity key ({last}).")
    unreachable = ("connection refused", "connection timed out", "no route to host",
                   "could not resolve hostname", "network is unreachable", "name or service not known",
                   "temporary failure in name resolution", "operation timed out")
    if any(token in lowered for token in unreachable):
        return HostUnreachable(
            f"{what}: cannot reach {where} ({last}). Likely cause: the box is off, not on this "
            f"network, sshd is not running on it, or the name/port is wrong.")
    broken = ("connection closed", "connection reset", "broken pipe", "lost connection",
              "timeout, server", "connection to", "kex_exchange_identification",
              "message authentication code incorrect", "packet corrupt", "corrupted mac")
    if any(token in lowered for token in broken):
        return CopyInterrupted(
            f"{what}: the connection to {where} broke ({last}). Likely cause: an unstable network "
            f"(Wi-Fi) or the box rebooting. The previous database is untouched; run the deploy again.")
    return DeployError(f"{what}: ssh to {where} failed ({last}).")


def run_remote(target: SshTarget, command: str, *, what: str,
               timeout: float | None = 600) -> subprocess.CompletedProcess:
    """Run a shell command on the box; ssh's own failures raise, the remote status is returned."""
    try:
        proc = subprocess.run(target.ssh_argv(command), capture_output=True, text=True,
                              stdin=subprocess.DEVNULL, timeout=timeout)
    except FileNotFoundError as exc:
        raise DeployError(f"{what}: the OpenSSH client is not installed here ({exc}); "
                          f"apt-get install openssh-client") from None
    except subprocess.TimeoutExpired:
        raise HostUnreachable(f"{what}: {target.host} did not finish within {timeout:.0f} s") from None
    if proc.returncode == SSH_FAILED:
        raise classify_ssh_failure(proc.stderr, target, what)
    return proc


@contextlib.contextmanager
def connection(target: SshTarget) -> Iterator[SshTarget]:
    """One authenticated SSH connection shared by every step of a deploy (OpenSSH multiplexing).

    A handshake costs a few hundred milliseconds here and seconds over a gallery's Wi-Fi; a deploy
    runs about ten commands. Yields a target whose ssh and scp calls go through the connection;
    if it dies (a cut link) they fall back to connecting on their own.

    Raises
    ------
    HostUnreachable, AuthenticationFailed, DeployError
        When the first connection cannot be made, with ssh's reason.
    """
    control_dir = tempfile.mkdtemp(prefix="dbx-ssh-")
    control = os.path.join(control_dir, "%C")
    shared = dataclasses.replace(target, options=target.options + (
        f"ControlPath={control}", "ControlMaster=no"))
    master = dataclasses.replace(target, options=target.options + (
        f"ControlPath={control}", "ControlMaster=yes",
        # A safety net only: the master is closed at the end; if this process dies, it goes too.
        "ControlPersist=120"))
    port = ["-p", str(target.port)] if target.port else []
    base = ["ssh", *master.common_options(), *port]
    stop = ["ssh", *shared.common_options(), *port, "-O", "exit", target.host]
    try:
        # -f returns once logged in and leaves the master in the background; its stderr goes to
        # a file, since a pipe would stay open as long as the master lives.
        with tempfile.TemporaryFile(mode="w+") as log:
            try:
                proc = subprocess.run([*base, "-f", "-N", target.host], stdin=subprocess.DEVNULL,
                                      stdout=subprocess.DEVNULL, stderr=log,
                                      timeout=target.connect_timeout + 30)
            except FileNotFoundError as exc:
                raise DeployError(f"the OpenSSH client is not installed here ({exc}); "
                                  f"apt-get install openssh-client") from None
            except subprocess.TimeoutExpired:
                raise HostUnreachable(f"connecting to {target.host}: no answer within "
                                      f"{target.connect_timeout + 30} s") from None
            if proc.returncode != 0:
                log.seek(0)
                raise classify_ssh_failure(log.read(), target, f"connecting to {target.host}")
        yield shared
    finally:
        # (With ControlMaster=yes, -O would not reach the master: it uses the shared options.)
        subprocess.run(stop, stdin=subprocess.DEVNULL, capture_output=True, timeout=30)
        shutil.rmtree(control_dir, ignore_errors=True)


def _remote_words(command: str) -> str:
    """A command prefix given by the user (``dancebox``, ``sudo -u dancebox dancebox``), quoted."""
    return " ".join(shlex.quote(word) for word in shlex.split(command))


def _join(directory: str, name: str) -> str:
    return directory.rstrip("/") + "/" + name


def prepare_remote(target: SshTarget, remote_dir: str, need_bytes: int, say: Say) -> list[str]:
    """Create the remote directory, delete stale uploads, check the free space.

    Returns
    -------
    list of str
        Names of the stale uploads removed (left by a deploy that was cut off).
    """
    q = shlex.quote(remote_dir)
    script = (
        f"mkdir -p -- {q} && cd -- {q} && "
        f"for f in {UPLOAD_PREFIX}*; do if [ -e \"$f\" ]; then rm -f -- \"$f\" && echo \"stale:$f\"; fi; done && "
        f"echo \"avail:$(df -Pk . | awk 'NR==2 {{print $4}}')\" && "
        f"if [ -w . ]; then echo writable:yes; else echo writable:no; fi"
    )
    what = f"preparing {remote_dir} on {target.host}"
    proc = run_remote(target, script, what=what, timeout=target.connect_timeout + 60)
    if proc.returncode != 0:
        raise DeployError(f"{what}: {proc.stderr.strip() or 'failed'} (does the SSH user have "
                          f"write access there? install.sh adds the installing user to group dancebox)")
    lines = proc.stdout.splitlines()
    stale = [line[len("stale:"):] for line in lines if line.startswith("stale:")]
    for name in stale:
        say(f"removed a stale upload left by an interrupted deploy: {_join(remote_dir, name)}")
    if "writable:no" in lines:
        raise DeployError(f"{what}: {remote_dir} is not writable for {target.host}; add the user to "
                          f"group dancebox (`sudo usermod -aG dancebox USER`, then log in again)")
    avail = next((line[len("avail:"):] for line in lines if line.startswith("avail:")), "")
    if avail.isdigit():
        free = int(avail) * 1024
        if free < need_bytes + FREE_SPACE_MARGIN:
            raise RemoteDiskFull(
                f"{what}: the box's disk is full: {remote_dir} has {free / 1e6:.1f} MB free, the "
                f"upload needs {need_bytes / 1e6:.1f} MB plus {FREE_SPACE_MARGIN / 1e6:.0f} MB kept "
                f"free. Remove old databases there or use a larger SD card. Nothing was changed.")
    return stale


def upload(target: SshTarget, local: Path, remote_dir: str, say: Say) -> Upload:
    """Copy one file to a temporary name next to its final place on the box."""
    final = _join(remote_dir, local.name)
    tmp = _join(remote_dir, f"{UPLOAD_PREFIX}{os.getpid()}-{int(time.time())}-{local.name}")
    up = Upload(local=local, remote_tmp=tmp, remote_final=final, sha256=sha256_of(local),
                size=local.stat().st_size)
    say(f"copying {local} ({up.size / 1e6:.1f} MB) to {target.host}:{tmp}")
    try:
        proc = subprocess.run(target.scp_argv(local, tmp), capture_output=True, text=True,
                              stdin=subprocess.DEVNULL)
    except FileNotFoundError as exc:
        raise DeployError(f"the OpenSSH client (scp) is not installed here ({exc})") from None
    if proc.returncode != 0:
        error = classify_ssh_failure(proc.stderr, target, f"copying {local.name}")
        if type(error) is DeployError:
            # SFTP reports a full disk as a bare "Failure": ask the box itself.
            error = _diagnose_failed_copy(target, remote_dir, up.size) or error
        _remove_quietly(target, [tmp])
        raise error
    return up


def _diagnose_failed_copy(target: SshTarget, remote_dir: str, size: int) -> DeployError | None:
    """A RemoteDiskFull when the box lacks the room for ``size`` bytes, else None."""
    command = f"df -Pk {shlex.quote(remote_dir)} | awk 'NR==2 {{print $4}}'"
    try:
        proc = run_remote(target, command, what="checking the box's free space")
    except DeployError:
        return None
    free_kb = proc.stdout.strip()
    if proc.returncode == 0 and free_kb.isdigit() and int(free_kb) * 1024 < size + FREE_SPACE_MARGIN:
        return RemoteDiskFull(
            f"copying to {remote_dir} on {target.host}: the box's disk is full ({int(free_kb) / 1e3:.1f} "
            f"MB free, the file needs {size / 1e6:.1f} MB). Remove old databases there or use a "
            f"larger SD card. The previous database is untouched.")
    return None


def _remove_quietly(target: SshTarget, paths: Sequence[str]) -> None:
    """Best effort: a failed cleanup is redone by the next deploy's prepare step."""
    command = "rm -f -- " + " ".join(shlex.quote(p) for p in paths)
    try:
        subprocess.run(target.ssh_argv(command), capture_output=True, stdin=subprocess.DEVNULL,
                       timeout=target.connect_timeout + 10)
    except (OSError, subprocess.TimeoutExpired):
        pass


def verify_bytes(target: SshTarget, up: Upload) -> None:
    """The file on the box must have the local file's SHA-256 (``sha256sum`` on the box)."""
    what = f"checking {up.local.name} on {target.host}"
    proc = run_remote(target, f"sha256sum -- {shlex.quote(up.remote_tmp)}", what=what)
    words = proc.stdout.split()
    if proc.returncode != 0 or not words:
        raise DeployError(f"{what}: sha256sum failed on the box: {proc.stderr.strip()}")
    if words[0].lower() != up.sha256:
        raise ChecksumMismatch(
            f"{what}: checksum mismatch: the copy on the box has SHA-256 {words[0]}, the local "
            f"file {up.sha256}. Likely cause: the file changed here during the copy, or a faulty "
            f"SD card on the box. The upload was discarded; the previous database is untouched.")


def verify_database(target: SshTarget, up: Upload, remote_dancebox: str) -> tuple[dict | None, str | None]:
    """The database's own checksum, checked by the box's ``dancebox db verify FILE --json``.

    Returns
    -------
    (report, warning)
        The parsed JSON report (None if the box cannot check) and a warning when the box's
        dancebox is missing or too old to verify (the byte check then stands alone).
    """
    what = f"verifying {up.local.name} on {target.host}"
    command = f"{_remote_words(remote_dancebox)} db verify {shlex.quote(up.remote_tmp)} --json"
    proc = run_remote(target, command, what=what)
    if proc.returncode == COMMAND_NOT_FOUND:
        return None, (f"{remote_dancebox!r} is not installed on {target.host} (or not in the SSH "
                      f"user's PATH): the database's own checksum was not checked there, only the "
                      f"byte equality (sha256sum)")
    if proc.returncode == 2 and "invalid choice" in proc.stderr:
        return None, (f"the dancebox on {target.host} is too old for `db verify`: only the byte "
                      f"equality (sha256sum) was checked; update the box (deploy/install.sh)")
    report = _parse_json(proc.stdout)
    ok = proc.returncode == 0 and (report is None or report.get("ok", True) is not False)
    if not ok:
        reason = (report or {}).get("error") or proc.stderr.strip() or proc.stdout.strip() or "refused"
        raise ChecksumMismatch(
            f"{what}: the box refused the database: {reason}. Likely cause: a truncated or "
            f"corrupt .dbx (rebuild it with dancebox-build db). The previous database is untouched.")
    return report, None


def _parse_json(text: str) -> dict | None:
    try:
        value = json.loads(text)
    except ValueError:
        return None
    return value if isinstance(value, dict) else None


def commit(target: SshTarget, uploads: Sequence[Upload]) -> None:
    """Rename every upload to its final name: atomic per file, same filesystem.

    The data is forced to disk before the rename and the folder after it (``sync FILE`` is an
    fsync), so a power cut right after a deploy keeps the new file, or the old one: never a name
    pointing at blocks that were never written.
    """
    folders = sorted({up.remote_final.rsplit("/", 1)[0] or "/" for up in uploads if "/" in up.remote_final})
    command = " && ".join(
        [f"sync -- {' '.join(shlex.quote(up.remote_tmp) for up in uploads)}"]
        + [f"mv -f -- {shlex.quote(up.remote_tmp)} {shlex.quote(up.remote_final)}" for up in uploads]
        + ([f"sync -- {' '.join(shlex.quote(f) for f in folders)}"] if folders else []))
    what = f"renaming the uploads into place on {target.host}"
    proc = run_remote(target, command, what=what)
    if proc.returncode != 0:
        raise DeployError(f"{what}: {proc.stderr.strip()}")


def point_current(target: SshTarget, remote_dir: str, final: str) -> None:
    """Make ``current.dbx`` point at ``final`` (what the daemon loads at start), atomically."""
    name = final.rsplit("/", 1)[-1]
    if name == CURRENT_LINK:
        return
    q = shlex.quote(remote_dir)
    link_tmp = shlex.quote(f"{UPLOAD_PREFIX}link")
    command = (f"cd -- {q} && ln -sfn -- {shlex.quote(name)} {link_tmp} && "
               f"mv -Tf -- {link_tmp} {CURRENT_LINK} && sync -- .")
    what = f"pointing {CURRENT_LINK} at {name} on {target.host}"
    proc = run_remote(target, command, what=what)
    if proc.returncode != 0:
        raise DeployError(f"{what}: {proc.stderr.strip()}")


def current_exists(target: SshTarget, remote_dir: str) -> bool:
    """Whether the box already has a current database (a link or file named current.dbx)."""
    path = shlex.quote(_join(remote_dir, CURRENT_LINK))
    proc = run_remote(target, f"test -e {path} -o -L {path}", what="looking for current.dbx")
    return proc.returncode == 0


def _ctl_command(remote_dancebox: str, socket: str | None, *args: str) -> str:
    sock = f" --socket {shlex.quote(socket)}" if socket else ""
    return f"{_remote_words(remote_dancebox)} ctl{sock} --json " + " ".join(shlex.quote(a) for a in args)


def _ctl(target: SshTarget, remote_dancebox: str, socket: str | None, what: str,
         *args: str) -> dict:
    """Run ``dancebox ctl --json ARGS`` on the box and return the daemon's reply.

    Raises
    ------
    DaemonNotAnswering
        No daemon behind the control socket (or no usable dancebox on the box).
    DeployError
        The daemon answered with a refusal (its reason is in the message).
    """
    # `ctl load` may wait up to LOAD_REPLY_S for the daemon to open the database.
    slow = LOAD_REPLY_S + 10 if args[:1] == ("load",) else 0
    proc = run_remote(target, _ctl_command(remote_dancebox, socket, *args), what=what,
                      timeout=target.connect_timeout + 60 + slow)
    reply = _parse_json(proc.stdout.strip().splitlines()[-1] if proc.stdout.strip() else "")
    if proc.returncode == 0 and reply is not None and reply.get("ok", True):
        return reply
    if reply is not None and reply.get("ok") is False and reply.get("kind") is None:
        # The daemon itself answered: it refused (bad path, corrupt file, bad value ...).
        raise DeployError(f"{what}: the daemon refused ({reply.get('error', 'no reason given')})")
    detail = (reply or {}).get("error") or proc.stderr.strip() or proc.stdout.strip() \
        or f"exit status {proc.returncode}"
    if proc.returncode == COMMAND_NOT_FOUND:
        detail = f"{remote_dancebox!r} is not installed on the box or not in the SSH user's PATH ({detail})"
    elif "invalid choice" in proc.stderr:
        detail = f"the box's dancebox has no `ctl` command yet: update it with deploy/install.sh ({detail})"
    raise DaemonNotAnswering(f"the daemon did not answer ({detail})")


def tell_daemon_load(target: SshTarget, final: str, remote_dancebox: str,
                     socket: str | None = None) -> dict:
    """``dancebox ctl load FINAL`` on the box; returns the daemon's reply."""
    what = f"telling the daemon on {target.host} to load {final}"
    try:
        return _ctl(target, remote_dancebox, socket, what, "load", final)
    except DaemonNotAnswering as exc:
        raise DaemonNotAnswering(
            f"copied and verified, but {exc}. The new database is in place as {final} and "
            f"{CURRENT_LINK}; the daemon loads it when it starts. Check the service: "
            f"ssh {target.host} systemctl status dancebox") from None
    except DeployError as exc:
        raise DeployError(f"copied and verified, but {exc}") from None


def box_status(target: SshTarget, remote_dancebox: str = "dancebox",
               socket: str | None = None) -> dict:
    """The box's ``dancebox ctl status``, parsed (the daemon's JSON reply)."""
    what = f"asking the daemon on {target.host} for its status"
    try:
        return _ctl(target, remote_dancebox, socket, what, "status")
    except DaemonNotAnswering as exc:
        raise DaemonNotAnswering(f"{what}: {exc}. Check the service: "
                                 f"ssh {target.host} systemctl status dancebox") from None


def deploy(target: SshTarget, database: Path, *, song: Path | None = None,
           remote_dir: str = DEFAULT_REMOTE_DIR, remote_dancebox: str = "dancebox",
           activate: bool = False, socket: str | None = None, say: Say = _say_stderr) -> DeployResult:
    """Copy a song database (and its audio) to a box, verify it there, rename it into place.

    Parameters
    ----------
    target : SshTarget
        The box.
    database : Path
        The ``.dbx`` built by ``dancebox-build db``.
    song : Path, optional
        The song's audio file, copied next to the database under its own name.
    remote_dir : str
        Directory on the box (the daemon's state directory by default).
    remote_dancebox : str
        How to call dancebox on the box (a command, may include words: ``sudo -u dancebox dancebox``).
    activate : bool
        Point ``current.dbx`` at the new database and tell the running daemon to load it.
    socket : str, optional
        The daemon's control socket, if not its default.
    say : callable
        Progress messages.

    Raises
    ------
    DeployError
        With the step, the cause and what happened to the box (always: nothing changed before
        the rename). Subclasses: HostUnreachable, AuthenticationFailed, RemoteDiskFull,
        ChecksumMismatch, CopyInterrupted, DaemonNotAnswering.
    """
    started = time.monotonic()
    local_files = [p for p in (song, database) if p is not None]
    for path in local_files:
        if not path.is_file():
            raise DeployError(f"{path}: no such file to deploy")
    result = DeployResult(host=target.host, database=_join(remote_dir, database.name),
                          sha256="", size=database.stat().st_size,
                          song=_join(remote_dir, song.name) if song else None)
    with connection(target) as shared:
        _deploy_steps(shared, local_files, result, remote_dir=remote_dir,
                      remote_dancebox=remote_dancebox, activate=activate, socket=socket, say=say)
    result.seconds = time.monotonic() - started
    return result


def _deploy_steps(target: SshTarget, local_files: list[Path], result: DeployResult, *,
                  remote_dir: str, remote_dancebox: str, activate: bool, socket: str | None,
                  say: Say) -> None:
    need = sum(p.stat().st_size for p in local_files)
    database = local_files[-1]
    result.removed_stale = prepare_remote(target, remote_dir, need, say)
    uploads: list[Upload] = []
    try:
        for path in local_files:
            uploads.append(upload(target, path, remote_dir, say))
            verify_bytes(target, uploads[-1])
        db_up = uploads[-1]
        result.sha256 = db_up.sha256
        result.db_verify, warning = verify_database(target, db_up, remote_dancebox)
        if warning:
            result.warnings.append(warning)
            say(f"warning: {warning}")
        commit(target, uploads)
    except DeployError:
        _remove_quietly(target, [up.remote_tmp for up in uploads])
        raise
    say(f"in place: {target.host}:{db_up.remote_final} (sha256 {db_up.sha256[:16]}...)")
    if activate or not current_exists(target, remote_dir):
        point_current(target, remote_dir, db_up.remote_final)
        say(f"{_join(remote_dir, CURRENT_LINK)} -> {database.name}")
    if activate:
        tell_daemon_load(target, db_up.remote_final, remote_dancebox, socket)
        result.activated = True
        say("the daemon loaded it")


def _add_ssh_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--host", required=True, help="USER@BOX (or a Host from ~/.ssh/config)")
    parser.add_argument("--port", type=int, help="SSH port of the box")
    parser.add_argument("--identity", help="private key file (ssh -i)")
    parser.add_argument("--strict-host-key-checking", default="accept-new",
                        choices=["yes", "accept-new", "no"],
                        help="ssh's StrictHostKeyChecking (default: accept-new, trust on first use)")
    parser.add_argument("--known-hosts", help="known_hosts file instead of ~/.ssh/known_hosts")
    parser.add_argument("--ssh-option", action="append", default=[], metavar="KEY=VALUE",
                        help="more ssh -o options, e.g. ProxyJump=gateway (repeatable)")
    parser.add_argument("--connect-timeout", type=int, default=10, help="seconds (default 10)")
    parser.add_argument("--ssh-config", help="ssh config file instead of ~/.ssh/config (ssh -F)")
    parser.add_argument("--remote-dancebox", default="dancebox",
                        help="how to run dancebox on the box (default: dancebox on the PATH)")
    parser.add_argument("--remote-socket", help="the daemon's control socket, if not its default")


def _target(args: argparse.Namespace) -> SshTarget:
    return SshTarget(host=args.host, port=args.port, identity=args.identity,
                     strict_host_key_checking=args.strict_host_key_checking,
                     known_hosts=args.known_hosts, options=tuple(args.ssh_option),
                     connect_timeout=args.connect_timeout, config_file=args.ssh_config)


def _deploy_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="dancebox-deploy",
        description="Copy a song database to a box over SSH, verify it there and swap it in "
                    "atomically. `dancebox-deploy status --host USER@BOX` shows the box's status.")
    _add_ssh_arguments(parser)
    parser.add_argument("database", type=Path, metavar="SONG.dbx")
    parser.add_argument("--song", type=Path, metavar="AUDIO", help="the song's audio file, copied too")
    parser.add_argument("--activate", action="store_true",
                        help="make it current.dbx and tell the running daemon to load it")
    parser.add_argument("--remote-dir", default=DEFAULT_REMOTE_DIR,
                        help=f"directory on the box (default {DEFAULT_REMOTE_DIR})")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    return parser


def _status_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dancebox-deploy status",
                                     description="Show the box's `dancebox ctl status`.")
    _add_ssh_arguments(parser)
    parser.add_argument("--json", action="store_true", help="print the raw JSON")
    return parser


def _print_status(status: dict) -> None:
    for key, value in status.items():
        if key == "ok":
            continue
        print(f"{key}: {value if not isinstance(value, (dict, list)) else json.dumps(value)}")


def main(argv: Sequence[str] | None = None) -> int:
    """Console script ``dancebox-deploy``; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        if argv[:1] == ["status"]:
            args = _status_parser().parse_args(argv[1:])
            with connection(_target(args)) as target:
                status = box_status(target, args.remote_dancebox, args.remote_socket)
            if args.json:
                print(json.dumps(status, indent=2))
            else:
                _print_status(status)
            return 0
        args = _deploy_parser().parse_args(argv)
        result = deploy(_target(args), args.database, song=args.song, remote_dir=args.remote_dir,
                        remote_dancebox=args.remote_dancebox, activate=args.activate,
                        socket=args.remote_socket)
    except DanceboxError as exc:
        print(f"dancebox-deploy: error: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(result.__dict__, indent=2))
    else:
        print(f"deployed {args.database.name} to {result.host}:{result.database} "
              f"in {result.seconds:.1f} s" + (" and activated" if result.activated else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
