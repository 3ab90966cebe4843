"""The daemon's timing claims, measured.

1. Startup to READY=1 (subprocess, real sd_notify datagram socket, database for a 90 s song).
2. Dance-vs-music drift over a long run on a virtual clock with jittered, sometimes late frames:
   every frame's pose time against the playback clock, the engine's music segment against the
   database's segment at that time, and for contrast a frame-counting clock (what a loop that
   does not ask the player would use).
3. Memory over that run (RSS each virtual minute), with accelerometer samples flowing in.

Usage: ``python bench/bench_daemon.py [--minutes 10] [--runs 5] [--display none|offscreen]``
"""

from __future__ import annotations

import argparse
import os
import queue
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(REPO), str(REPO / "tests")]

from appliance.audio import VirtualClock  # noqa: E402
from appliance.daemon import Daemon, SensorLink, _rss_mb  # noqa: E402
from appliance.sensors import Sample  # noqa: E402
from engine_fixtures import real_database  # noqa: E402


def data_dir() -> Path:
    return Path(os.environ.get("DANCEBOX_DATA") or REPO.parent / "shared" / "data")


def build_db(folder: Path) -> Path:
    files = sorted((data_dir() / "mocap").rglob("*.bvh"))[:3]
    return real_database(folder / "song90.dbx", files, seconds=90.0)


# ---------------------------------------------------------------------------------- 1. startup
def startup_times(db: Path, runs: int, display: str) -> list[float]:
    times = []
    for i in range(runs):
        with tempfile.TemporaryDirectory() as tmp:
            path = os.path.join(tmp, "notify.sock")
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
            sock.bind(path)
            sock.settimeout(20)
            env = dict(os.environ, NOTIFY_SOCKET=path)
            began = time.monotonic()
            proc = subprocess.Popen([sys.executable, "-m", "appliance", "run", "--config", os.path.join(tmp, "x.toml"),
                                     "--db", str(db), "--audio", "null", "--display", display,
                                     "--width", "1280", "--height", "720", "--sensor", "none", "--socket", "",
                                     "--duration", "1"], cwd=REPO, env=env,
                                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            open(os.path.join(tmp, "x.toml"), "w").close()
            while b"READY=1" not in sock.recv(4096):
                pass
            times.append(time.monotonic() - began)
            proc.wait(30)
            sock.close()
    return times


# ---------------------------------------------------------------------------------- 2-3. long run
class _NoReader:
    def stop(self):
        pass


def long_run(db: Path, minutes: float, display: str, seed: int = 1) -> dict:
    rng = np.random.default_rng(seed)
    clock = VirtualClock(1000.0)
    daemon = Daemon(None, {"song.database": str(db), "audio.backend": "null", "display.backend": display,
                           "display.width": 640, "display.height": 360, "sensor.url": ["none"],
                           "control.socket": "", "logging.level": "warning"}, clock=clock)
    daemon.start()
    # A sensor fed by the bench: 100 Hz samples with bursts of motion, through the daemon's queue.
    feed: queue.Queue = queue.Queue()
    link = SensorLink("bench://synthetic", _NoReader(), feed, state="connected")
    daemon.links.append(link)
    session = daemon.session
    segments = np.asarray(session.db.segments)
    period = 1.0 / daemon.config["display.fps"]
    drift, seg_mismatch, seg_checked, restarts = [], 0, 0, 0
    counted_t, counted_err = 0.0, []
    rss = [(0.0, _rss_mb())]
    sample_t, last_position = 0.0, 0.0
    total = minutes * 60.0
    elapsed = 0.0
    steps = 0
    while elapsed < total:
        # Frames arrive every 25-45 ms, and 1 in 200 is a 150 ms stall (a slow disk, a GC pause).
        dt = 0.15 if rng.random() < 0.005 else rng.uniform(0.025, 0.045)
        clock.advance(dt)
        elapsed += dt
        energy = 0.05 + 0.6 * (np.sin(elapsed / 7.0) > 0.3)
        n = int((elapsed - sample_t) * 100)
        for k in range(n):
            sample_t += 0.01
            a = rng.normal(0, energy, 3) + (0, 1, 0)
            feed.put(Sample(sample_t, *a))
        daemon.step()
        steps += 1
        frame, player = daemon.last_frame, daemon.session.player
        position = player.position()
        if position < last_position - 1.0:
            restarts += 1
            counted_t = position
        last_position = position
        drift.append(frame.t - position)
        counted_t += period  # a loop that counts frames instead of asking the clock
        counted_err.append(counted_t - position)
        near = np.min(np.abs(segments - frame.t))
        if near > 0.6:  # away from boundaries (margin and blend live there)
            seg_checked += 1
            expected = int(np.searchsorted(segments[:, 0], frame.t, side="right") - 1)
            seg_mismatch += int(expected != frame.segment)
        if steps % 1500 == 0:
            rss.append((elapsed / 60.0, _rss_mb()))
    rss.append((elapsed / 60.0, _rss_mb()))
    stats = daemon.stats
    daemon.close()
    drift = np.abs(np.array(drift))
    return {"minutes": elapsed / 60.0, "frames": steps, "restarts": restarts,
            "drift_max_ms": 1e3 * drift.max(), "frame_ms": 1e3 * period,
            "segment_checked": seg_checked, "segment_mismatch": seg_mismatch,
            "counted_err_max_s": float(np.max(np.abs(counted_err))),
            "rss": rss, "over_budget": stats.over_budget, "worst_work_ms": 1e3 * stats.worst_s,
            "decisions_kept": len(session.engine.decisions)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--display", default="none", choices=("none", "offscreen"))
    parser.add_argument("--db", type=Path, help="time startup with this database (e.g. a full build by "
                        "dancebox-build db) instead of the small one built here")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        db = args.db or build_db(Path(tmp))
        print(f"database: {db.name}, {db.stat().st_size / 1e6:.1f} MB")
        for display in ("offscreen", "none"):
            t = startup_times(db, args.runs, display)
            print(f"startup to READY=1, display {display:9s}: median {np.median(t):.2f} s, max {max(t):.2f} s "
                  f"over {len(t)} runs (claim: < 2 s)")
        r = long_run(db, args.minutes, args.display)
    print(f"long run: {r['minutes']:.1f} virtual minutes, {r['frames']} frames, {r['restarts']} song loops")
    print(f"  dance-vs-music drift: max {r['drift_max_ms']:.3f} ms (one frame = {r['frame_ms']:.1f} ms)")
    print(f"  engine segment = music segment at that time: {r['segment_checked'] - r['segment_mismatch']}"
          f"/{r['segment_checked']} frames away from boundaries")
    print(f"  for contrast, a frame-counting clock drifts by up to {r['counted_err_max_s']:.1f} s")
    print(f"  frame work: worst {r['worst_work_ms']:.1f} ms, {r['over_budget']} frames over budget")
    first, last = r["rss"][1][1], r["rss"][-1][1]
    print(f"  RSS: {', '.join(f'{m:.0f} min {v:.0f} MB' for m, v in r['rss'])}")
    print(f"  RSS growth after the first minute: {last - first:+.1f} MB; engine decision log kept: {r['decisions_kept']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
