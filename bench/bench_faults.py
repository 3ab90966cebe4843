"""Fault injection against the real ``dancebox run``: every scenario of the fault table, one line each.

Each scenario runs the daemon as systemd does (sd_notify with a watchdog, $STATE_DIRECTORY, null
audio, no display), makes the fault as an operator or a device would, checks the process stays
up with READY/WATCHDOG going on and ``ctl status`` naming the cause, then fixes the cause and
times the recovery. Then 1000 concurrent ``ctl status`` calls, with the daemon's memory before,
at the peak and after.

    python bench/bench_faults.py            # all scenarios (about 2 minutes on an idle machine)
    python bench/bench_faults.py --only take
"""

from __future__ import annotations

import argparse
import os
import pty
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from _data import REPO

sys.path.insert(0, str(REPO / "tests"))

from daemon_rig import DaemonProcess, line_take, replace_file  # noqa: E402
from engine_fixtures import synthetic_database  # noqa: E402
from fault_fixtures import (flipped_dtype_database, song_database, wrong_contents_database,  # noqa: E402
                            write_wav)

SCENARIOS = []


def scenario(name: str):
    def register(fn):
        SCENARIOS.append((name, fn))
        return fn
    return register


def config(db, *, song_file: str = "", sensor: str = "none", extra: str = "") -> str:
    return (f'[song]\ndatabase = "{db}"\nsong_file = "{song_file}"\n[sensor]\nurl = "{sensor}"\n'
            f'[control]\ngroup = ""\n{extra}')


def halted_with(text: str):
    return lambda s: text in (s.get("halted") or "")


def dancing(s: dict) -> bool:
    return s.get("halted") is None and bool(s.get("playing"))


class Result:
    def __init__(self, cause: str, recover_s: float | None, note: str = ""):
        self.cause, self.recover_s, self.note = cause, recover_s, note


# ---------------------------------------------------------------------------------- at start
@scenario("song_file missing at start")
def missing_song_file(folder: Path, good: Path) -> tuple[DaemonProcess, Result]:
    paired = song_database(good, folder / "paired.dbx", write_wav(folder / "made.wav"))
    daemon = DaemonProcess(folder, config(paired, song_file=str(folder / "song.wav")))
    _, status = daemon.wait_status(halted_with("does not exist"))
    os.replace(folder / "made.wav", folder / "song.wav")
    took, _ = daemon.wait_status(dancing)
    return daemon, Result(status["halted"], took, "the file appears")


@scenario("flipped bit in the database header")
def flipped_header(folder: Path, good: Path) -> tuple[DaemonProcess, Result]:
    current = flipped_dtype_database(good, folder / "current.dbx")
    verify = subprocess.run([sys.executable, "-m", "appliance", "db", "verify", str(current)],
                            capture_output=True, text=True, cwd=REPO)
    assert verify.returncode == 2 and "Traceback" not in verify.stderr, verify.stderr
    daemon = DaemonProcess(folder, config(current))
    _, status = daemon.wait_status(halted_with("checksum mismatch"))
    replace_file(current, good.read_bytes())
    took, _ = daemon.wait_status(dancing)
    return daemon, Result(status["halted"], took, "db verify exits 2; a new database is deployed")


@scenario("valid checksum, wrong contents")
def wrong_contents(folder: Path, good: Path) -> tuple[DaemonProcess, Result]:
    current = wrong_contents_database(good, folder / "current.dbx")
    daemon = DaemonProcess(folder, config(current))
    _, status = daemon.wait_status(halted_with("inconsistent contents"))
    replace_file(current, good.read_bytes())
    took, _ = daemon.wait_status(dancing)
    return daemon, Result(status["halted"], took, "a new database is deployed")


@scenario("engine setting = inf at start")
def inf_at_start(folder: Path, good: Path) -> tuple[DaemonProcess, Result]:
    daemon = DaemonProcess(folder, config(good, extra="[engine]\nrecent_count = inf\n"))
    _, status = daemon.wait_status(halted_with("got inf"))
    daemon.rewrite_config(config(good), hup=False)
    took, _ = daemon.wait_status(dancing)
    return daemon, Result(status["halted"], took, "the file is fixed (no SIGHUP needed)")


@scenario("NUL byte in a path at start")
def nul_at_start(folder: Path, good: Path) -> tuple[DaemonProcess, Result]:
    daemon = DaemonProcess(folder, config(str(good).replace("good.dbx", "go\\u0000od.dbx")))
    _, status = daemon.wait_status(halted_with("NUL"))
    daemon.rewrite_config(config(good))
    took, _ = daemon.wait_status(dancing)
    return daemon, Result(status["halted"], took, "the file is fixed and SIGHUP'd")


@scenario("bad take header (vendor_id, baud, counts_per_g, axes)")
def bad_take_header(folder: Path, good: Path) -> tuple[DaemonProcess, Result]:
    take = folder / "remote.jsonl"
    base = '{"format": "dancebox-sensor-take", "version": 1, "transport": "serial", "protocol": "line"'
    take.write_text(base + ', "vendor_id": "zz"}\n')
    daemon = DaemonProcess(folder, config(good, sensor=f"replay://{take}"))
    _, status = daemon.wait_status(lambda s: "vendor_id" in (s.get("sensor_error") or "") and dancing(s))
    causes = [status["sensor_error"]]
    for field in ('"baud": "fast"', '"counts_per_g": "x"', '"axes": 5'):
        take.write_text(base + f", {field}}}\n")
        reply = daemon.ctl("set", key="sensor.url", value=f"replay://{take}?speed=1")
        assert not reply["ok"], reply
        causes.append(reply["error"].split("header ")[-1].split(",")[0])
    line_take(take, [b"0.0,0.0,1.0\n"] * 6000)
    fixed = time.monotonic()
    daemon.wait_status(lambda s: s.get("sensor_present"), timeout=10)
    return daemon, Result("; ".join(causes), time.monotonic() - fixed, "the take is fixed")


# ---------------------------------------------------------------------------------- while dancing
def healthy(folder: Path, good: Path, **options) -> DaemonProcess:
    daemon = DaemonProcess(folder, config(good, **options))
    daemon.wait_status(dancing)
    return daemon


def kept(daemon: DaemonProcess, before: dict) -> None:
    status = daemon.status()
    assert dancing(status) and status["song_opens"] == before["song_opens"], status


@scenario("SIGHUP with inf / 400 digits / deep nesting / NUL")
def bad_reloads(folder: Path, good: Path) -> tuple[DaemonProcess, Result]:
    daemon = healthy(folder, good)
    before, good_text, causes = daemon.status(), daemon.config.read_text(), []
    for bad in ("[engine]\nshortlist = inf\n", "[audio]\nlatency = " + "9" * 400 + "\n",
                "[display]\nfps = " + "[" * 3000 + "]" * 3000 + "\n", '[outputs]\nbvh_record = "/a\\u0000b"\n'):
        daemon.rewrite_config(good_text + bad)
        reply = daemon.ctl("reload")
        assert not reply["ok"] and "keeping the running config" in reply["error"], reply
        causes.append(reply["error"].rsplit(": ", 1)[-1][:40])
        kept(daemon, before)
    daemon.rewrite_config(good_text)
    return daemon, Result("refused, kept: " + " | ".join(causes), 0.0, "never stopped dancing")


@scenario("ctl load with a NUL, then the 30 s retry")
def nul_load(folder: Path, good: Path) -> tuple[DaemonProcess, Result]:
    daemon = healthy(folder, good)
    before = daemon.status()
    reply = daemon.ctl("load", path=str(folder / "a\0b.dbx"))
    assert not reply["ok"]
    time.sleep(31.0)
    kept(daemon, before)
    return daemon, Result(reply["error"], 0.0, "alive 31 s later")


@scenario("untrusted take lines (nesting, 5000 digits, NaN t, empty hex)")
def bad_take_lines(folder: Path, good: Path) -> tuple[DaemonProcess, Result]:
    daemon = healthy(folder, good)
    before, causes = daemon.status(), []
    header = '{"format": "dancebox-sensor-take", "version": 1, "transport": "hid"}\n'
    for line in ("[" * 100000 + "]" * 100000, '{"t": ' + "9" * 5000 + ', "hex": "00"}',
                 '{"t": NaN, "hex": "00"}', '{"t": 1e308, "hex": "00"}', '{"dir": "out", "hex": "", "t": 1}'):
        take = folder / "lines.jsonl"
        take.write_text(header + line + "\n" + '{"t": 5.0, "hex": "00"}\n')
        reply = daemon.ctl("set", key="sensor.url", value=f"replay://{take}")
        assert not reply["ok"], reply
        causes.append(reply["error"].split(":2: ")[-1][:32])
    kept(daemon, before)
    return daemon, Result(" | ".join(causes), 0.0, "each refused with file:line")


@scenario("line IMU printing 1e308 (was: song back to 0:00)")
def huge_samples(folder: Path, good: Path) -> tuple[DaemonProcess, Result]:
    daemon = healthy(folder, good)
    before = daemon.status()
    take = line_take(folder / "huge.jsonl", [b"1e308,1e308,1e308\n", b"0.1,0.0,1.0\n"] * 3000)
    assert daemon.ctl("set", key="sensor.url", value=f"replay://{take}")["ok"]
    positions = []
    for _ in range(30):
        status = daemon.status()
        positions.append(status["position"])
        time.sleep(0.1)
    back = [b - a for a, b in zip(positions, positions[1:]) if b < a]
    assert all(-d > status["duration"] - 2.0 for d in back), positions  # back only where the song loops
    kept(daemon, before)
    return daemon, Result(f"{status['samples_dropped']} samples dropped, engine_error {status['engine_error']}",
                          0.0, "position never jumped back")


@scenario("sensor gone, comes back (pty IMU)")
def sensor_returns(folder: Path, good: Path) -> tuple[DaemonProcess, Result]:
    link = folder / "imu"
    daemon = healthy(folder, good, sensor=f"serial://{link}?protocol=line")
    time.sleep(8.0)  # long enough for an uncapped back-off to reach 8 s
    master, slave = pty.openpty()
    stop = threading.Event()

    def imu():
        while not stop.is_set():
            try:
                os.write(master, b"0.0,0.1,1.0\n")
            except OSError:
                return
            time.sleep(0.01)

    threading.Thread(target=imu, daemon=True).start()
    os.symlink(os.ttyname(slave), link)
    back = time.monotonic()
    try:
        daemon.wait_status(lambda s: s.get("sensor_present"), timeout=10)
        took = time.monotonic() - back
    finally:
        stop.set()
    status = daemon.status()
    daemon.ctl("set", key="sensor.url", value="none")
    os.close(master)
    os.close(slave)
    return daemon, Result(f"waiting: {status['sensors'][0]['detail'] or 'connected'}", took, "device plugged in")


@scenario("paths over the socket / no bytes echoed / ok:false")
def remote_paths(folder: Path, good: Path) -> tuple[DaemonProcess, Result]:
    daemon = healthy(folder, good)
    before, causes = daemon.status(), []
    for cmd, fields in (("load", {"path": "/etc/passwd"}), ("set", {"key": "outputs.bvh_record", "value": "/tmp/x"}),
                        ("set", {"key": "control.socket", "value": "/tmp/x.sock"}),
                        ("set", {"key": "sensor.url", "value": "replay:///etc/passwd"})):
        reply = daemon.ctl(cmd, **fields)
        assert not reply["ok"] and "root:" not in reply["error"], reply
        causes.append(reply["error"].split(": ", 1)[0])
    kept(daemon, before)
    return daemon, Result("refused: " + ", ".join(causes), 0.0, "nothing created outside the state dir")


@scenario("128 MiB request without a newline")
def long_line(folder: Path, good: Path) -> tuple[DaemonProcess, Result]:
    daemon = healthy(folder, good)
    rss = daemon.rss_mb()
    sent = 0
    with socket.socket(socket.AF_UNIX) as client:
        client.connect(daemon.socket)
        client.settimeout(10)
        chunk = b"x" * (1 << 16)
        try:
            while sent < 128 << 20:
                client.sendall(chunk)
                sent += len(chunk)
        except (BrokenPipeError, ConnectionResetError):
            pass
        reply = client.makefile("rb").readline().decode().strip()
    peak = daemon.rss_mb()
    assert "longer than" in reply and daemon.status()["ok"]
    return daemon, Result(f"{reply[:60]} after {sent >> 10} KiB taken", 0.0,
                          f"RSS {rss:.0f} -> {peak:.0f} MB")


def concurrency(folder: Path, good: Path, clients: int = 1000) -> None:
    """1000 concurrent ``ctl status`` (the client's own code), memory before, peak and after."""
    daemon = healthy(folder, good)
    try:
        time.sleep(1.0)
        rss0 = daemon.rss_mb()
        ok, failed, peak = [], [], [rss0]
        barrier = threading.Barrier(clients)

        def one():
            barrier.wait()
            try:
                ok.append(daemon.ctl("status", timeout=60)["ok"])
            except Exception as exc:
                failed.append(exc)

        threads = [threading.Thread(target=one) for _ in range(clients)]
        began = time.monotonic()
        for t in threads:
            t.start()
        while any(t.is_alive() for t in threads):
            peak.append(daemon.rss_mb())
            time.sleep(0.05)
        took = time.monotonic() - began
        time.sleep(3.0)
        rss1 = daemon.rss_mb()
        print(f"{clients} concurrent ctl status: {sum(ok)} answered, {len(failed)} failed, {took:.2f} s; "
              f"daemon RSS {rss0:.1f} MB before, {max(peak):.1f} MB peak, {rss1:.1f} MB 3 s after; "
              f"alive {daemon.alive()}")
        if failed:
            print(f"  first failure: {failed[0]}")
    finally:
        daemon.stop()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", help="run the scenarios whose name contains this")
    parser.add_argument("--clients", type=int, default=1000)
    args = parser.parse_args()
    root = Path(tempfile.mkdtemp(prefix="bench_faults-"))
    good = synthetic_database(root / "good.dbx", segments=8)
    print(f"{'scenario':58s} {'survived':8s} {'recover':>8s}  cause named / note")
    survived_all = True
    for name, run in SCENARIOS:
        if args.only and args.only not in name:
            continue
        folder = Path(tempfile.mkdtemp(prefix="s-", dir=root))
        daemon, result, error = None, None, None
        try:
            daemon, result = run(folder, good)
        except Exception as exc:  # a failed check: the line says so
            error = exc
        alive = daemon is not None and daemon.alive()
        gap = daemon.notify.longest_watchdog_gap() if daemon else 0.0
        code = daemon.stop() if daemon else None
        survived = error is None and alive and code == 0 and gap < 2.0
        survived_all &= survived
        if result is not None:
            recover = f"{result.recover_s:6.2f} s" if result.recover_s else "    kept"
            cause = result.cause.replace(str(folder), "$STATE").replace(str(root), "$TMP").splitlines()[0]
            print(f"{name:58s} {'yes' if survived else 'NO':8s} {recover:>8s}  {cause[:110]}"
                  f" ({result.note}; watchdog gap {gap:.1f} s, exit {code})")
        else:
            print(f"{name:58s} {'NO':8s} {'-':>8s}  {type(error).__name__}: {str(error)[:200]}")
    if not args.only or "concurrent" in args.only:
        concurrency(Path(tempfile.mkdtemp(prefix="c-", dir=root)), good, args.clients)
    print("every scenario survived" if survived_all else "SOME SCENARIOS FAILED")
    return 0 if survived_all else 1


if __name__ == "__main__":
    sys.exit(main())
