"""Engine cost on one database: start, per decision and per frame, wall and CPU time.

Shared by ``bench_engine.py`` (its rows) and run on its own by ``bench_engine.py --baseline`` as a
subprocess, with ``PYTHONPATH`` pointing at the code to measure: it imports ``appliance`` from
there, so another checkout of the project is timed on the same machine in the same run. It does
not touch ``sys.path`` for that reason.

Run: ``PYTHONPATH=CODE python bench/_engine_timing.py DB TAKE SECONDS`` (prints one JSON object).
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np


def drive(engine, samples: np.ndarray, count: int, fps: float, keep: bool = False) -> dict:
    """Play ``count`` frames at ``fps`` feeding ``samples (N, 4)``; per decision and per frame
    (frames without a decision) wall and thread CPU milliseconds, and the poses if ``keep``."""
    out = {"decision_cpu": [], "decision_wall": [], "frame_cpu": [], "frame_wall": []}
    decide = engine._decide

    def timed(*args):
        cpu, wall = time.thread_time(), time.perf_counter()
        decide(*args)
        out["decision_cpu"].append((time.thread_time() - cpu) * 1e3)
        out["decision_wall"].append((time.perf_counter() - wall) * 1e3)

    engine._decide = timed  # the decisions apart from the frames they happen in
    joints = len(engine.db.parents)
    rotations = np.empty((count if keep else 0, joints, 4))
    roots = np.empty((count if keep else 0, 3))
    fed = 0
    for k in range(count):
        t = k / fps
        upto = int(np.searchsorted(samples[:, 0], t, side="right"))
        engine.push_samples(samples[fed:upto])
        fed = upto
        before = len(out["decision_cpu"])
        cpu, wall = time.thread_time(), time.perf_counter()
        frame = engine.frame(t)
        cpu, wall = (time.thread_time() - cpu) * 1e3, (time.perf_counter() - wall) * 1e3
        if len(out["decision_cpu"]) == before:
            out["frame_cpu"].append(cpu)
            out["frame_wall"].append(wall)
        if keep:
            rotations[k], roots[k] = frame.rotations, frame.root
    engine._decide = decide
    out["rotations"], out["roots"] = rotations, roots
    return out


def start(db_path: str):
    """Load the database (checksum verified, as the box does) and start an engine on it:
    ``(db, engine, {load_s, start_wall_s, start_cpu_s})``."""
    from appliance.database import SongDatabase
    from appliance.engine import DanceEngine

    wall = time.perf_counter()
    db = SongDatabase.load(db_path)
    load_s = time.perf_counter() - wall
    cpu, wall = time.thread_time(), time.perf_counter()
    engine = DanceEngine(db, seed=0)
    return db, engine, {"load_s": load_s, "start_wall_s": time.perf_counter() - wall,
                        "start_cpu_s": time.thread_time() - cpu}


def summary(times: dict) -> dict:
    """p50 and p99 (ms) of each timing list of :func:`drive`."""
    row = {}
    for key in ("decision_cpu", "decision_wall", "frame_cpu", "frame_wall"):
        values = times[key]
        for q in (50, 99):
            row[f"{key}_ms_p{q}"] = round(float(np.percentile(values, q)), 4) if values else float("nan")
    row["decisions"], row["frames"] = len(times["decision_cpu"]), len(times["frame_cpu"])
    return row


def main() -> int:
    from appliance.engine.render import load_sensor

    db_path, take, seconds = sys.argv[1], sys.argv[2], float(sys.argv[3])
    fps = 60.0
    db, engine, row = start(db_path)
    samples = load_sensor(take)
    count = int(min(seconds, float(db.segments[-1, 1])) * fps)
    row.update(summary(drive(engine, samples, count, fps)))
    row["joints"] = len(db.parents)
    print(json.dumps(row))
    return 0


if __name__ == "__main__":
    sys.exit(main())
