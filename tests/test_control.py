"""The control socket: protocol, permissions, stale sockets, and `dancebox ctl` against a live daemon."""

from __future__ import annotations

import json
import os
import socket
import stat
import threading

import pytest

from appliance import cli
from appliance.control import ControlError, ControlServer, send_command


@pytest.fixture
def sock_path(tmp_path):
    return str(tmp_path / "run" / "control.sock")


def serve_main_loop(server: ControlServer, stop: threading.Event, handler) -> threading.Thread:
    """Stands in for the daemon's loop: drains requests and answers them."""
    def loop():
        while not stop.wait(0.005):
            for request in server.pending():
                request.answer(handler(request.message))
    thread = threading.Thread(target=loop, daemon=True)
    thread.start()
    return thread


def test_protocol_and_permissions(sock_path):
    server = ControlServer(sock_path, lambda: {"song": "s", "position": 1.5}, group="").start()
    stop = threading.Event()
    serve_main_loop(server, stop, lambda m: {"ok": True, "echo": m})
    try:
        mode = stat.S_IMODE(os.stat(sock_path).st_mode)
        assert mode == 0o660 and stat.S_ISSOCK(os.stat(sock_path).st_mode)
        assert send_command(sock_path, {"cmd": "status"}) == {"song": "s", "position": 1.5, "ok": True}
        reply = send_command(sock_path, {"cmd": "set", "key": "engine.alpha", "value": 0.5})
        assert reply == {"ok": True, "echo": {"cmd": "set", "key": "engine.alpha", "value": 0.5}}
        assert "unknown command 'dance'" in send_command(sock_path, {"cmd": "dance"})["error"]
        # Several requests on one connection, and a line that is not JSON.
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.connect(sock_path)
            s.sendall(b'{"cmd": "status"}\nnot json\n{"cmd": "reload"}\n')
            reader = s.makefile("rb")
            first, *rest = [json.loads(reader.readline()) for _ in range(3)]
        assert first["ok"] and first["song"] == "s"
        assert rest[0]["ok"] is False and "not a JSON object" in rest[0]["error"]
        assert rest[1] == {"ok": True, "echo": {"cmd": "reload"}}
    finally:
        stop.set()
        server.close()
    assert not os.path.exists(sock_path)


def test_socket_goes_to_an_existing_group(sock_path):
    import grp

    group = grp.getgrgid(os.getgid()).gr_name  # a group we are in
    server = ControlServer(sock_path, dict, group=group)
    try:
        assert os.stat(sock_path).st_gid == os.getgid()
    finally:
        server.close()


def test_a_busy_main_loop_gives_a_clear_timeout(sock_path):
    server = ControlServer(sock_path, dict, reply_timeout=0.2).start()
    try:
        reply = send_command(sock_path, {"cmd": "calibrate"})
        assert reply["ok"] is False and "did not answer within 0.2 s" in reply["error"]
    finally:
        server.close()


def test_stale_socket_is_replaced_and_a_live_one_refused(sock_path):
    os.makedirs(os.path.dirname(sock_path))
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(sock_path)
    stale.close()  # the file stays, nobody listens: what a killed daemon leaves
    server = ControlServer(sock_path, lambda: {"fresh": True}).start()
    try:
        assert send_command(sock_path, {"cmd": "status"})["fresh"]
        with pytest.raises(ControlError, match="already listening"):
            ControlServer(sock_path, dict)
    finally:
        server.close()
    with open(sock_path, "w") as handle:
        handle.write("not a socket")
    with pytest.raises(ControlError, match="not a socket"):
        ControlServer(sock_path, dict)


def test_client_errors_are_clear(tmp_path):
    with pytest.raises(ControlError, match="is the dancebox service running"):
        send_command(str(tmp_path / "none.sock"), {"cmd": "status"})


# ---------------------------------------------------------------------------------- a live daemon
@pytest.fixture
def live_daemon(tmp_path):
    """A daemon in a thread: null audio on the wall clock, no display, no sensor."""
    from appliance.daemon import Daemon

    from engine_fixtures import synthetic_database

    db = synthetic_database(tmp_path / "song.dbx")
    path = str(tmp_path / "ctl.sock")
    daemon = Daemon(None, {"song.database": str(db), "audio.backend": "null", "display.backend": "none",
                           "sensor.url": ["none"], "control.socket": path}, state_dir=str(tmp_path))
    started = threading.Event()

    def run():
        daemon.start()
        started.set()
        while not daemon._stop.wait(0.01):
            daemon.step()
        daemon.close()

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    assert started.wait(10)
    yield daemon, path, db
    daemon.stop()
    thread.join(5)


def ctl(capsys, *args) -> tuple[int, str]:
    code = cli.main(["ctl", *args])
    return code, capsys.readouterr().out


def test_ctl_against_a_running_daemon(live_daemon, capsys, tmp_path):
    daemon, path, db = live_daemon
    code, out = ctl(capsys, "--socket", path, "--json", "status")
    status = json.loads(out)
    assert code == 0 and status["ok"] and status["song"] == "synthetic" and status["halted"] is None
    for key in ("position", "fps", "sensor", "user_intensity", "motion_intensity", "halted"):
        assert key in status

    code, out = ctl(capsys, "--socket", path, "--json", "set", "engine.alpha", "0.25")
    assert code == 0 and json.loads(out) == {"ok": True, "key": "engine.alpha", "value": 0.25}
    assert daemon.session.engine.settings.alpha == 0.25  # reached the engine

    code, out = ctl(capsys, "--socket", path, "--json", "set", "engine.alpha", "50")
    reply = json.loads(out)
    assert code == 1 and not reply["ok"] and "outside [0.0, 10.0]" in reply["error"]
    code, out = ctl(capsys, "--socket", path, "--json", "set", "engine.alhpa", "1")
    assert code == 1 and "did you mean 'engine.alpha'" in json.loads(out)["error"]
    assert daemon.config["engine.alpha"] == 0.25

    broken = tmp_path / "broken.dbx"
    broken.write_bytes(db.read_bytes()[:-100])
    code, out = ctl(capsys, "--socket", path, "--json", "load", str(broken))
    reply = json.loads(out)
    assert code == 1 and "synthetic plays on" in reply["error"] and "truncated" in reply["error"]
    assert daemon.session is not None and daemon.halted is None

    code, out = ctl(capsys, "--socket", path, "--json", "load", str(db))
    assert code == 0 and json.loads(out)["song"] == "synthetic"
    code, out = ctl(capsys, "--socket", path, "--json", "calibrate")
    assert code == 0 and json.loads(out) == {"ok": True}

    code, out = ctl(capsys, "--socket", path, "status")  # the human form
    assert code == 0 and "song" in out and "synthetic" in out
    code, out = ctl(capsys, "status", "--json", "--socket", path)  # options after the subcommand
    assert code == 0 and json.loads(out)["song"] == "synthetic"


def test_paths_over_the_socket_stay_in_the_state_directory(live_daemon, capsys, tmp_path):
    daemon, path, db = live_daemon
    for args, why in ((("load", "/etc/passwd"), "is outside"),
                      (("set", "outputs.bvh_record", "/tmp/anywhere"), "is outside"),
                      (("set", "display.snapshot_dir", str(tmp_path / ".." / "up")), "is outside"),
                      (("set", "sensor.url", "replay:///etc/passwd"), "is outside"),
                      (("set", "control.socket", str(tmp_path / "other.sock")), "cannot be changed over")):
        code, out = ctl(capsys, "--json", "--socket", path, *args)
        reply = json.loads(out)
        assert code == 1 and not reply["ok"] and why in reply["error"], (args, reply)
        assert "root:" not in reply["error"]  # no byte of a file is echoed
    assert not (tmp_path / "up").exists() and not os.path.exists("/tmp/anywhere")
    assert daemon.session is not None and daemon.config["outputs.bvh_record"] == ""

    take = tmp_path / "bad_take.jsonl"
    take.write_text('{"format": "dancebox-sensor-take", "version": 1, "transport": "hid", "vendor_id": "zz"}\n')
    code, out = ctl(capsys, "--json", "--socket", path, "set", "sensor.url", f"replay://{take}")
    reply = json.loads(out)
    assert code == 1 and not reply["ok"] and "vendor_id" in reply["error"]  # a setting that failed says so
    status = json.loads(ctl(capsys, "--json", "--socket", path, "status")[1])
    assert "vendor_id" in status["sensor_error"] and status["halted"] is None


def test_ctl_loads_neither_numpy_nor_the_engine(tmp_path):
    # Scripts and the booted-box test poll `dancebox ctl status`: importing the engine for a socket
    # round trip took 10-20 s on an emulated box. A fresh interpreter shows what ctl imports.
    import subprocess
    import sys
    probe = ("import sys; from appliance import cli; code = cli.main(['ctl', '--socket', sys.argv[1], "
             "'--json', 'status']); print(sorted(m for m in sys.modules if m == 'numpy' or "
             "m.startswith('appliance.engine')))")
    result = subprocess.run([sys.executable, "-c", probe, str(tmp_path / "none.sock")],
                            capture_output=True, text=True, timeout=60)
    assert "is the dancebox service running" in result.stdout + result.stderr
    assert result.stdout.strip().splitlines()[-1] == "[]"
