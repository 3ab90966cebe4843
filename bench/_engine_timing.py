"""Engine cost on one database: start, per decision and per frame, wall and CPU time.

Shared by ``bench_engine.py`` (its rows) and run on its own by ``bench_engine.py --baseline`` as a
subprocess, with ``PYTHONPATH`` pointing at the code to measure: it imports ``appliance`` from
there, so another checkout of the project is timed on the same machine in the same run. It does
not touch ``sys.path`` for that reason.

Run: ``PYTHONPATH=CODE python bench/_engine_timing.py DB TAKE SECONDS [RUNS]`` (prints one JSON
object; with RUNS > 1 also ``least_*`` figures: per frame and per decision the least of RUNS
identical runs, see :func:`least_of`), or ``... _engine_timing.py --count DB TAKE SECONDS`` under
callgrind (see :func:`count_decisions`).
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

    def timed(*args, **kwargs):
        cpu, wall = time.thread_time(), time.perf_counter()
        decide(*args, **kwargs)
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


def least_of(runs: list[dict]) -> dict:
    """Per frame and per decision, the least time over identical runs (same database, take and
    seed, so the same frames and decisions in the same order): what the code costs with the other
    processes' interruptions and cache evictions on a shared machine mostly filtered out."""
    out = {}
    for key in ("decision_cpu", "decision_wall", "frame_cpu", "frame_wall"):
        lengths = {len(r[key]) for r in runs}
        if len(lengths) != 1:
            raise RuntimeError(f"runs differ in their number of {key} samples: {sorted(lengths)}")
        out[key] = np.min(np.array([r[key] for r in runs]), axis=0).tolist() if lengths != {0} else []
    return out


def count_decisions(db_path: str, take: str, seconds: float) -> int:
    """Play the song with every decision made inside a call of the C builtin ``filter``, which
    nothing else on the engine's path calls: run under ``valgrind --tool=callgrind
    --toggle-collect=filter_next``, callgrind counts the instructions of the decisions alone
    (the same count on every run, whatever else the machine is doing). Returns the decisions made."""
    from appliance.engine.render import load_sensor

    db, engine, _ = start(db_path)
    decide = engine._decide

    def inside_filter(*args, **kwargs):
        next(filter(lambda _: decide(*args, **kwargs), (None,)), None)

    engine._decide = inside_filter   # drive() times it from outside the filter: not counted
    fps = 60.0
    drive(engine, load_sensor(take), int(min(seconds, float(db.segments[-1, 1])) * fps), fps)
    return len(engine.decisions)


def main() -> int:
    from appliance.engine.render import load_sensor

    if sys.argv[1] == "--count":
        print(json.dumps({"decisions": count_decisions(sys.argv[2], sys.argv[3], float(sys.argv[4]))}))
        return 0
    db_path, take, seconds = sys.argv[1], sys.argv[2], float(sys.argv[3])
    repeats = int(sys.argv[4]) if len(sys.argv) > 4 else 1
    fps = 60.0
    samples = load_sensor(take)
    runs, row = [], {}
    for _ in range(max(repeats, 1)):
        db, engine, started = start(db_path)
        row = row or started
        count = int(min(seconds, float(db.segments[-1, 1])) * fps)
        runs.append(drive(engine, samples, count, fps))
    row.update(summary(runs[0]))
    if len(runs) > 1:
        row.update({f"least_{key}": value for key, value in summary(least_of(runs)).items()})
    row["joints"] = len(db.parents)
    print(json.dumps(row))
    return 0


if __name__ == "__main__":
    sys.exit(main())
