"""Accelerated soak: the daemon's loop over 24 virtual hours, memory each virtual hour.

Everything an installation does in a day runs on a virtual clock: a two-song playlist looping,
accelerometer samples flowing in (a visitor for ten minutes, then a still remote for twenty, so
the attract loop comes and goes), opening hours (10:00 to 02:00) that close the show for 8 hours, OSC
output to a real UDP socket, OSC show-control messages, a status request every virtual second,
the health part sampling. Each step advances the virtual clock by ``--dt`` seconds (0.5 s: 172 800
frames for 24 h); RSS is read every virtual hour. Flat memory is the claim: the printed growth
from hour 1 to the last hour.

    python bench/soak_memory.py [--hours 24] [--dt 0.5]
"""

from __future__ import annotations

import argparse
import datetime as dt
import gc
import queue
import socket
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(REPO), str(REPO / "tests")]

from appliance.audio import VirtualClock  # noqa: E402
from appliance.daemon import Daemon, SensorLink  # noqa: E402
from appliance.health import rss_mb  # noqa: E402
from appliance.sensors import Sample  # noqa: E402
from engine_fixtures import synthetic_database  # noqa: E402


class _NoReader:
    def stop(self):
        pass


def samples(t0: float, seconds: float, moving: bool, rng: np.random.Generator) -> list[Sample]:
    n = int(seconds * 100)
    t = t0 + np.arange(n) / 100.0
    a = np.zeros((n, 3))
    a[:, 1] = 1.0
    a += rng.normal(0.0, 0.01, a.shape)
    if moving:
        a += 0.8 * np.sin(2 * np.pi * 2.0 * t)[:, None] * rng.uniform(0.5, 1.0, 3)
    return [Sample(float(ti), float(x), float(y), float(z)) for ti, (x, y, z) in zip(t, a)]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--hours", type=float, default=24.0)
    parser.add_argument("--dt", type=float, default=0.5, help="virtual seconds per step")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))  # a receiver that never reads: the kernel drops what overflows
    with tempfile.TemporaryDirectory() as tmp:
        dbs = [str(synthetic_database(Path(tmp) / f"{name}.dbx", segments=segments))
               for name, segments in (("a", 16), ("b", 12))]
        clock = VirtualClock()
        start = dt.datetime(2026, 12, 18, 9, 30)
        overrides = {"audio.backend": "null", "display.backend": "none", "sensor.url": ["none"],
                     "control.socket": "", "song.playlist": dbs, "outputs.osc_host": "127.0.0.1",
                     "outputs.osc_port": sink.getsockname()[1], "outputs.osc_format": "vmc",
                     "schedule.on": "10:00", "schedule.off": "02:00", "schedule.attract_after_s": 300.0,
                     "health.check_every_s": 1.0}
        daemon = Daemon(None, overrides, clock=clock)
        daemon.installation.wall = lambda: start + dt.timedelta(seconds=clock())
        daemon.installation.monotonic = clock
        daemon.start()
        link = SensorLink("soak://", _NoReader(), queue.Queue())
        daemon.links.append(link)
        from appliance.sensors import SensorState
        link.queue.put(SensorState(0.0, "connected", "soak"))
        steps = int(args.hours * 3600 / args.dt)
        per_hour = int(3600 / args.dt)
        table = []
        began = time.monotonic()
        try:
            for i in range(steps):
                clock.advance(args.dt)
                t = clock()
                minute = int(t // 60) % 30
                for s in samples(t, args.dt, moving=minute < 10, rng=rng):
                    link.queue.put(s)
                if i % int(600 / args.dt) == 0:
                    daemon.installation._command("gain", 1.25 if (i // int(600 / args.dt)) % 2 else 0.8, "soak")
                daemon.step()
                daemon.status()
                if (i + 1) % per_hour == 0:
                    gc.collect()
                    s = daemon.status()
                    table.append((len(table) + 1, rss_mb(), s["frames"], s["schedule"]["closed"], s["song"],
                                  daemon.osc.sent if daemon.osc else 0))
                    print(f"hour {table[-1][0]:4.0f}  rss {table[-1][1]:7.1f} MB  frames {table[-1][2]:7d}  "
                          f"closed {str(table[-1][3]):5s}  song {table[-1][4]}  osc sent {table[-1][5]}", flush=True)
        finally:
            daemon.close()
            sink.close()
    wall = time.monotonic() - began
    first, last = table[0][1], table[-1][1]
    peak = max(r[1] for r in table)
    print(f"\n{args.hours:g} virtual hours in {wall:.0f} s wall ({steps} steps of {args.dt:g} s)")
    print(f"RSS hour 1 {first:.1f} MB, last hour {last:.1f} MB, growth {last - first:+.1f} MB, peak {peak:.1f} MB")
    # The first hours warm up (allocator arenas, numpy's and the engine's caches); a leak shows
    # as a slope after them: least squares over the rest, and their range.
    rest = np.array([r[1] for r in table[2:]])
    if len(rest) >= 2:
        slope = np.polyfit(np.arange(len(rest)), rest, 1)[0]
        print(f"after the first 2 hours: {rest.min():.1f} to {rest.max():.1f} MB, slope {slope:+.3f} MB/h "
              f"({slope * 24 * 30:+.0f} MB over 30 days at that rate)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
