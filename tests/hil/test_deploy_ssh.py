"""dancebox-deploy against a real OpenSSH server on loopback.

The fixture starts Debian's /usr/sbin/sshd as the current user on a free 127.0.0.1 port with a
throwaway host key, client key and config in a temporary directory; the "box" is a directory there.
Connections are cut for real by a ProxyCommand that forwards N bytes and then hangs up.
"""

from __future__ import annotations

import json
import os
import selectors
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from appliance.database import write_database
from offline_tools import deploy as dep

pytestmark = pytest.mark.hil

SSHD = Path("/usr/sbin/sshd")
SFTP_SERVER = Path("/usr/lib/openssh/sftp-server")
BOX_DANCEBOX = Path(sys.executable).parent / "dancebox"

if not SSHD.exists() or shutil.which("ssh") is None or shutil.which("ssh-keygen") is None:
    pytest.skip("OpenSSH server/client not installed (make setup installs openssh-server)",
                allow_module_level=True)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _keygen(path: Path) -> str:
    subprocess.run(["ssh-keygen", "-q", "-t", "ed25519", "-N", "", "-C", "dancebox-test",
                    "-f", str(path)], check=True)
    return path.with_suffix(".pub").read_text()


def _wait_for_listening(proc: subprocess.Popen, deadline_s: float = 10.0) -> None:
    """Read sshd's log (-e) until it says it listens: an event, not a sleep loop."""
    sel = selectors.DefaultSelector()
    sel.register(proc.stderr, selectors.EVENT_READ)
    end = time.monotonic() + deadline_s
    log = b""
    while time.monotonic() < end:
        if not sel.select(timeout=end - time.monotonic()):
            break
        chunk = os.read(proc.stderr.fileno(), 4096)
        if not chunk:
            break
        log += chunk
        if b"Server listening" in log:
            return
    proc.kill()
    raise RuntimeError(f"sshd did not start: {log.decode(errors='replace')}")


class Box:
    """A running sshd and a directory playing the box."""

    def __init__(self, root: Path):
        self.root = root
        self.port = _free_port()
        self.client_key = root / "client_ed25519"
        _keygen(root / "host_ed25519")
        (root / "authorized_keys").write_text(_keygen(self.client_key))
        host_pub = (root / "host_ed25519.pub").read_text().split()
        self.known_hosts = root / "known_hosts"
        self.known_hosts.write_text(f"[127.0.0.1]:{self.port} {host_pub[0]} {host_pub[1]}\n")
        config = root / "sshd_config"
        config.write_text("\n".join([
            f"Port {self.port}", "ListenAddress 127.0.0.1",
            f"HostKey {root / 'host_ed25519'}", f"PidFile {root / 'sshd.pid'}",
            f"AuthorizedKeysFile {root / 'authorized_keys'}",
            "StrictModes no", "UsePAM no", "PasswordAuthentication no",
            "KbdInteractiveAuthentication no", "PubkeyAuthentication yes",
            "PermitRootLogin prohibit-password", f"Subsystem sftp {SFTP_SERVER}",
            "LogLevel INFO", "",
        ]))
        if os.geteuid() == 0:
            # Privilege separation needs its empty directory (Debian's sshd unit creates it).
            Path("/run/sshd").mkdir(mode=0o755, exist_ok=True)
        # Its own process group: stopping the box also ends the connections it still serves.
        self.proc = subprocess.Popen([str(SSHD), "-D", "-e", "-f", str(config)],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                     start_new_session=True)
        _wait_for_listening(self.proc)
        # Keep reading sshd's log so that a full pipe never blocks it; kept for failure reports.
        self.log: list[bytes] = []
        threading.Thread(target=lambda: self.log.extend(iter(self.proc.stderr.readline, b"")),
                         daemon=True).start()
        self.songs = root / "box" / "songs"
        self.songs.mkdir(parents=True)

    def target(self, **overrides) -> dep.SshTarget:
        fields = dict(host=f"{os.environ.get('USER') or _whoami()}@127.0.0.1", port=self.port,
                      identity=str(self.client_key), strict_host_key_checking="yes",
                      known_hosts=str(self.known_hosts), config_file="/dev/null",
                      connect_timeout=5)
        fields.update(overrides)
        return dep.SshTarget(**fields)

    def stop(self) -> None:
        os.killpg(self.proc.pid, signal.SIGTERM)
        self.proc.wait(timeout=10)


def _whoami() -> str:
    import pwd
    return pwd.getpwuid(os.geteuid()).pw_name


@pytest.fixture(scope="module")
def box(tmp_path_factory):
    b = Box(tmp_path_factory.mktemp("sshbox"))
    yield b
    b.stop()


@pytest.fixture
def songs(box):
    """An empty songs directory on the box for each test, with an old database in use."""
    for entry in box.songs.iterdir():
        entry.unlink()
    old = box.songs / "old.dbx"
    _write_database(old, seed=1, size=300_000)
    (box.songs / dep.CURRENT_LINK).symlink_to("old.dbx")
    return box.songs


def _box_can(*words: str) -> bool:
    """Whether the real dancebox here already has a subcommand (the daemon lands in parallel)."""
    if not BOX_DANCEBOX.exists():
        return False
    proc = subprocess.run([str(BOX_DANCEBOX), *words, "--help"], capture_output=True)
    return proc.returncode == 0


HAS_DB_VERIFY = _box_can("db", "verify")
HAS_DAEMON = _box_can("run")


@pytest.fixture
def remote_dancebox(tmp_path) -> str:
    # The box's dancebox is the real one when it can verify; else a path that does not exist,
    # and the deploy must fall back to byte equality with a warning.
    return str(BOX_DANCEBOX) if HAS_DB_VERIFY else str(tmp_path / "not-installed" / "dancebox")


def _database_bytes(seed: int, size: int) -> bytes:
    """Random bytes (an audio file, a damaged database)."""
    rng = np.random.default_rng(seed)
    return rng.integers(0, 256, size, dtype=np.uint8).tobytes()


def _write_database(path: Path, seed: int, size: int) -> Path:
    """A valid song database of about ``size`` bytes (one segment, one candidate)."""
    joints = 20
    pool = max(2, size // (joints * 4 * 4))
    rng = np.random.default_rng(seed)
    rotations = rng.normal(size=(pool, joints, 4)).astype(np.float32)
    rotations /= np.linalg.norm(rotations, axis=-1, keepdims=True)
    arrays = dict(
        parents=np.arange(-1, joints - 1), offsets=rng.normal(size=(joints, 3)),
        end_site_parents=np.array([joints - 1]), end_site_offsets=np.ones((1, 3)),
        pool_rotations=rotations, pool_root=rng.normal(size=(pool, 3)),
        pool_weight_effort=rng.random(pool), pool_keyframes=np.array([0, pool - 1]),
        beats=np.array([0.5, 1.0]), beat_in_bar=np.array([1, 2]), segments=np.array([[0.0, 1.0]]),
        segment_energy=np.array([0.5]), segment_cand_offsets=np.array([0, 1]),
        cand_clip=np.array([0]), cand_start=np.array([0]), cand_frames=np.array([pool]),
        cand_scale=np.array([1.0]), cand_score=np.array([0.9]), cand_intensity=np.array([1.0]),
        trans_offsets=np.array([0, 0]), trans_target=np.zeros(0), trans_cost=np.zeros(0),
        trans_fallback=np.zeros(0),
    )
    header = dict(song={"name": path.stem, "sha256": "0" * 64, "duration": 1.0},
                  skeleton={"family": "test", "joint_names": [f"j{i}" for i in range(joints)]},
                  fps=30.0, clips=[{"name": "clip", "sha256": "0" * 64, "fps": 30.0}])
    write_database(path, header, arrays)
    return path


def _local_db(tmp_path: Path, name: str = "new.dbx", seed: int = 2, size: int = 2_000_000) -> Path:
    return _write_database(tmp_path / name, seed, size)


def _uploads_left(songs: Path) -> list[str]:
    return sorted(p.name for p in songs.iterdir() if p.name.startswith(dep.UPLOAD_PREFIX))


def test_deploy_copies_verifies_and_renames(box, songs, tmp_path, remote_dancebox):
    db = _local_db(tmp_path)
    audio = tmp_path / "new.wav"
    audio.write_bytes(_database_bytes(seed=3, size=100_000))
    old_bytes = (songs / "old.dbx").read_bytes()
    messages: list[str] = []

    result = dep.deploy(box.target(), db, song=audio, remote_dir=str(songs),
                        remote_dancebox=remote_dancebox, say=messages.append)

    assert (songs / "new.dbx").read_bytes() == db.read_bytes()
    assert (songs / "new.wav").read_bytes() == audio.read_bytes()
    assert result.sha256 == dep.sha256_of(db)
    assert _uploads_left(songs) == []
    # Not activated: the box keeps playing the old database, untouched.
    assert os.readlink(songs / dep.CURRENT_LINK) == "old.dbx"
    assert (songs / "old.dbx").read_bytes() == old_bytes
    if not HAS_DB_VERIFY:
        assert any("not installed" in w for w in result.warnings)


def test_first_deploy_makes_the_current_link(box, songs, tmp_path, remote_dancebox):
    (songs / dep.CURRENT_LINK).unlink()
    db = _local_db(tmp_path, size=50_000)
    dep.deploy(box.target(), db, remote_dir=str(songs), remote_dancebox=remote_dancebox,
               say=lambda m: None)
    assert os.readlink(songs / dep.CURRENT_LINK) == "new.dbx"


@pytest.fixture
def daemon(songs, tmp_path):
    """The real daemon on the box (null audio, no display, no sensor), ready on its socket."""
    if not HAS_DAEMON:
        yield None
        return
    run_dir = Path(tempfile.mkdtemp(prefix="dbx-run-"))  # short: a socket path has 108 bytes
    socket_path = run_dir / "control.sock"
    config = tmp_path / "config.toml"
    config.write_text("\n".join([
        "[song]", f'database = "{songs / dep.CURRENT_LINK}"', "verify = false",
        "[audio]", 'backend = "null"', "[display]", 'backend = "none"',
        "[sensor]", 'url = "none"', "[control]", f'socket = "{socket_path}"', "",
    ]))
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(str(run_dir / "notify.sock"))
    notify.settimeout(20)
    # The songs folder stands in for /var/lib/dancebox: the only place `ctl load` may name.
    env = dict(os.environ, NOTIFY_SOCKET=str(run_dir / "notify.sock"), STATE_DIRECTORY=str(songs))
    log = tmp_path / "daemon.log"  # a file, not a pipe: a chatty daemon never blocks on it
    proc = subprocess.Popen([str(BOX_DANCEBOX), "run", "--config", str(config)], env=env,
                            stdout=subprocess.DEVNULL, stderr=open(log, "wb"))
    try:
        try:
            while b"READY=1" not in notify.recv(4096):  # waits on the daemon's own notification
                pass
        except TimeoutError:
            proc.kill()
            proc.wait()
            pytest.fail("the daemon sent no READY=1 within 20 s: " + log.read_text()[-2000:])
        yield str(socket_path)
    finally:
        if proc.poll() is None:
            proc.terminate()
            proc.wait(timeout=10)
        notify.close()
        shutil.rmtree(run_dir, ignore_errors=True)


def test_activate_points_current_and_tells_the_daemon(box, songs, tmp_path, remote_dancebox, daemon):
    db = _local_db(tmp_path, size=50_000)
    if daemon is None:
        # No daemon on this box yet (`dancebox run` not installed): the files still go in.
        with pytest.raises(dep.DaemonNotAnswering) as err:
            dep.deploy(box.target(), db, remote_dir=str(songs), remote_dancebox=remote_dancebox,
                       activate=True, say=lambda m: None)
        assert "copied and verified, but the daemon did not answer" in str(err.value)
    else:
        result = dep.deploy(box.target(), db, remote_dir=str(songs), remote_dancebox=remote_dancebox,
                            activate=True, socket=daemon, say=lambda m: None)
        assert result.activated
        status = dep.box_status(box.target(), remote_dancebox, daemon)
        # The running daemon switched: it plays the new database, not the old one.
        assert status["database"] == str(songs / "new.dbx") and status["halted"] is None
    # The daemon (now or when it starts) plays current.dbx: the new database, complete.
    assert (songs / "new.dbx").read_bytes() == db.read_bytes()
    assert os.readlink(songs / dep.CURRENT_LINK) == "new.dbx"


def test_status_shows_the_daemon_or_says_it_is_not_there(box, remote_dancebox, daemon):
    if daemon is None:
        with pytest.raises(dep.DaemonNotAnswering) as err:
            dep.box_status(box.target(), remote_dancebox, str(box.root / "no-daemon.sock"))
        assert "did not answer" in str(err.value) and "systemctl status dancebox" in str(err.value)
    else:
        status = dep.box_status(box.target(), remote_dancebox, daemon)
        assert status["ok"] is True and os.path.basename(status["database"]) == "current.dbx"


PROXY = r"""
import os, socket, sys, threading
host, port, limit, marker = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
if os.path.exists(marker):
    sys.exit(1)  # the link stays down after the cut
conn = socket.create_connection((host, port))
def downstream():
    while data := conn.recv(65536):
        os.write(1, data)
    os._exit(0)
threading.Thread(target=downstream, daemon=True).start()
sent = 0
while data := os.read(0, 65536):
    if sent + len(data) > limit:
        conn.sendall(data[: limit - sent])
        open(marker, "w").close()
        os._exit(0)  # hang up halfway, like a dropped Wi-Fi link
    conn.sendall(data)
    sent += len(data)
os._exit(0)
"""


def _cutting_target(box: Box, tmp_path: Path, limit: int) -> dep.SshTarget:
    script = tmp_path / "cutting_proxy.py"
    script.write_text(PROXY)
    marker = tmp_path / "cut-happened"
    proxy = f"ProxyCommand={sys.executable} {script} %h %p {limit} {marker}"
    return box.target(options=(proxy,))


def test_a_copy_cut_halfway_changes_nothing(box, songs, tmp_path, remote_dancebox):
    old_bytes = (songs / "old.dbx").read_bytes()
    db = _local_db(tmp_path, name="old.dbx", seed=4, size=3_000_000)  # replaces old.dbx itself

    with pytest.raises(dep.CopyInterrupted) as err:
        dep.deploy(_cutting_target(box, tmp_path, limit=400_000), db, remote_dir=str(songs),
                   remote_dancebox=remote_dancebox, say=lambda m: None)
    assert "previous database is untouched" in str(err.value)

    assert (songs / "old.dbx").read_bytes() == old_bytes
    assert os.readlink(songs / dep.CURRENT_LINK) == "old.dbx"
    left = _uploads_left(songs)
    assert len(left) == 1, "the cleanup could not reach the box, so the partial upload stays"
    assert (songs / left[0]).stat().st_size < db.stat().st_size

    # The next deploy over a working link removes it and succeeds.
    result = dep.deploy(box.target(), db, remote_dir=str(songs), remote_dancebox=remote_dancebox,
                        say=lambda m: None)
    assert result.removed_stale == left
    assert _uploads_left(songs) == []
    assert (songs / "old.dbx").read_bytes() == db.read_bytes()


def test_a_corrupted_upload_is_refused(box, songs, tmp_path):
    old_bytes = (songs / "old.dbx").read_bytes()
    target = box.target()
    up = dep.upload(target, _local_db(tmp_path, size=200_000), str(songs), say=lambda m: None)
    tmp_on_box = Path(up.remote_tmp)
    data = bytearray(tmp_on_box.read_bytes())
    data[len(data) // 2] ^= 0x01  # one flipped bit, as a failing SD card would
    tmp_on_box.write_bytes(bytes(data))

    with pytest.raises(dep.ChecksumMismatch) as err:
        dep.verify_bytes(target, up)
    assert "checksum mismatch" in str(err.value)
    assert (songs / "old.dbx").read_bytes() == old_bytes


@pytest.mark.skipif(not HAS_DB_VERIFY, reason="`dancebox db verify` not in appliance yet")
def test_a_corrupt_database_is_refused_by_the_box(box, songs, tmp_path):
    bad = _local_db(tmp_path, name="bad.dbx", size=100_000)
    data = bytearray(bad.read_bytes())
    data[len(data) // 2] ^= 0x01  # damaged before the upload: sha256sum agrees, the trailer not
    bad.write_bytes(bytes(data))
    with pytest.raises(dep.ChecksumMismatch, match="checksum mismatch"):
        dep.deploy(box.target(), bad, remote_dir=str(songs), remote_dancebox=str(BOX_DANCEBOX),
                   say=lambda m: None)
    assert not (songs / "bad.dbx").exists()
    assert _uploads_left(songs) == []
    assert os.readlink(songs / dep.CURRENT_LINK) == "old.dbx"


def test_unreachable_host_is_named(box, tmp_path):
    target = box.target(port=_free_port())  # nothing listens there
    with pytest.raises(dep.HostUnreachable) as err:
        dep.deploy(target, _local_db(tmp_path, size=1000), remote_dir=str(tmp_path / "x"),
                   say=lambda m: None)
    assert "cannot reach" in str(err.value) and "sshd is not running" in str(err.value)


def test_wrong_key_is_an_auth_failure(box, tmp_path):
    stranger = tmp_path / "stranger_ed25519"
    _keygen(stranger)
    with pytest.raises(dep.AuthenticationFailed) as err:
        dep.deploy(box.target(identity=str(stranger)), _local_db(tmp_path, size=1000),
                   remote_dir=str(tmp_path / "x"), say=lambda m: None)
    assert "refused the login" in str(err.value) and "authorized_keys" in str(err.value)


def test_changed_host_key_is_refused(box, tmp_path):
    other = tmp_path / "other_host"
    pub = _keygen(other).split()
    known = tmp_path / "known_hosts"
    known.write_text(f"[127.0.0.1]:{box.port} {pub[0]} {pub[1]}\n")
    with pytest.raises(dep.AuthenticationFailed) as err:
        dep.deploy(box.target(known_hosts=str(known)), _local_db(tmp_path, size=1000),
                   remote_dir=str(tmp_path / "x"), say=lambda m: None)
    assert "host key" in str(err.value)


def test_a_file_larger_than_the_free_space_is_refused_before_copying(box, songs, tmp_path):
    huge = tmp_path / "huge.dbx"
    with open(huge, "wb") as f:
        # Sparse: larger than the box's free space by its size, nothing on disk.
        f.truncate(shutil.disk_usage(songs).free + 2 * dep.FREE_SPACE_MARGIN)
    with pytest.raises(dep.RemoteDiskFull) as err:
        dep.deploy(box.target(), huge, remote_dir=str(songs), say=lambda m: None)
    assert "disk is full" in str(err.value) and "Nothing was changed" in str(err.value)
    assert _uploads_left(songs) == []


@pytest.fixture
def full_disk(songs):
    """A 1 MiB tmpfs as the box's songs directory (needs root to mount; skipped otherwise)."""
    mount_point = songs.parent / "tiny"
    mount_point.mkdir(exist_ok=True)
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mount_point)],
                          capture_output=True)
    if proc.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {proc.stderr.decode().strip()}")
    yield mount_point
    subprocess.run(["umount", str(mount_point)], check=True)


def test_scp_running_out_of_space_is_a_disk_full_error(box, full_disk, tmp_path):
    # The free-space check is skipped on purpose: space can also run out during the copy.
    with pytest.raises(dep.RemoteDiskFull) as err:
        dep.upload(box.target(), _local_db(tmp_path, size=3_000_000), str(full_disk),
                   say=lambda m: None)
    assert "disk is full" in str(err.value)
    assert _uploads_left(full_disk) == []


def test_command_line_deploys_and_reports_errors(box, songs, tmp_path, remote_dancebox, capsys):
    db = _local_db(tmp_path, size=10_000)
    common = ["--host", box.target().host, "--port", str(box.port), "--identity",
              str(box.client_key), "--known-hosts", str(box.known_hosts),
              "--strict-host-key-checking", "yes", "--ssh-config", "/dev/null",
              "--remote-dancebox", remote_dancebox]
    assert dep.main([*common, str(db), "--remote-dir", str(songs), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["sha256"] == dep.sha256_of(db)
    assert (songs / "new.dbx").read_bytes() == db.read_bytes()

    no_daemon = ["--remote-socket", str(box.root / "no-daemon.sock")]
    assert dep.main(["status", *common, *no_daemon]) == 1
    assert "dancebox-deploy: error:" in capsys.readouterr().err
