"""The dance engine against its targets (issue 4), on shared songs and the shared mocap library.

For each (song, library): build the song database with the real builder, simulate a calm /
energetic / calm accelerometer take from motion capture (an accelerometer in the right hand of
calm and of energetic dancers, written as a Wii Remote take and decoded by the box's own driver),
render the song with it on a virtual clock, and score the render with ``dancebox-build eval``'s
functions. Printed, with PASS/FAIL:

* per decision (selection + preparing the next segment): p99 under 1 ms;
* per displayed frame, pose synthesis: p99 under 1 ms (43 joints) / 2 ms (100 joints);
* beat alignment (Bailando, sigma 0.05 s) at least 2x that of random real dance (the library's
  clips laid on the song at random offsets, see ``evaluate.random_baseline``);
* no joint jump above the library's 99.9th percentile of per-frame joint displacement;
* intensity-change correlation (user vs dance, per decision) at least 0.7.

Times are thread CPU time (what the engine costs; robust when other processes share the cores)
with wall-clock time next to them.

Run: ``.venv/bin/python bench/bench_engine.py [--work DIR] [--quick] [--json]``
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from bench._data import CALM, ENERGETIC, data_dir, passage_specs  # noqa: E402

SONGS = {
    "blues": "music/gtzan/blues.00017.wav",
    "disco": "music/gtzan/disco.00004.wav",
    "armygeddon": "music/fretsonfire/muldjord__armygeddon.ogg",
}
# The song ends in near silence: no library rhythm matches its last segment above the default.
BUILD_ARGS = {"armygeddon": ["--threshold", "0"]}
LIBRARIES = {"salsa43": "mocap/cmu_60_61_salsa", "modern100": "mocap/cmu_005_modern_dance"}
RUNS = [("blues", "salsa43"), ("disco", "salsa43"), ("armygeddon", "salsa43"), ("blues", "modern100")]
# Clips (file, start, end) an accelerometer in the right hand reads as calm or as energetic.
TARGETS = {"decision_ms": 1.0, "frame_ms": {43: 1.0, 100: 2.0}, "alignment_ratio": 2.0, "jump_ratio": 1.0,
           "correlation": 0.7}


def build(song: Path, library: Path, out: Path, extra: list[str]) -> None:
    if out.exists():
        return
    command = [str(REPO / ".venv/bin/dancebox-build"), "db", "--music", str(song), "--library", str(library),
               "--out", str(out), "--json", *extra]
    subprocess.run(command, check=True, stdout=subprocess.DEVNULL)


def make_take(data: Path, seconds: float, out: Path) -> str:
    """A calm / energetic / calm take of ``seconds`` (thirds), as a Wii Remote recording."""
    from appliance.sensors import recording
    from offline_tools.sensor_take import make_take as take_records, simulate_force

    rate = 100.0
    third = seconds / 3.0

    specs = (passage_specs(data, CALM, third) + passage_specs(data, ENERGETIC, third)
             + passage_specs(data, CALM[::-1], seconds - 2 * third + 1.0))
    g = simulate_force(specs, "right_hand", rate)
    header, records = take_records(g, "wiimote", rate, note="bench: calm / energetic / calm")
    recording.write_take(out, header, records)
    return f"replay://{out}"


def run_one(db_path: Path, take_url: str, seconds: float, fps: float = 60.0) -> dict:
    from appliance.database import SongDatabase
    from appliance.engine import DanceEngine
    from appliance.engine.render import load_sensor
    from offline_tools.evaluate import evaluate

    db = SongDatabase.load(db_path)
    samples = load_sensor(take_url)
    started = time.perf_counter()
    engine = DanceEngine(db, seed=0)
    load_s = time.perf_counter() - started
    decision_cpu, decision_wall = [], []
    decide = engine._decide

    def timed(*args):
        cpu, wall = time.thread_time(), time.perf_counter()
        decide(*args)
        decision_cpu.append((time.thread_time() - cpu) * 1e3)
        decision_wall.append((time.perf_counter() - wall) * 1e3)

    engine._decide = timed  # measure the decisions apart from the frames they happen in
    count = int(min(seconds, float(db.segments[-1, 1])) * fps)
    rotations = np.empty((count, len(db.parents), 4))
    roots = np.empty((count, 3))
    frame_cpu, frame_wall = [], []
    fed = 0
    for k in range(count):
        t = k / fps
        upto = int(np.searchsorted(samples[:, 0], t, side="right"))
        engine.push_samples(samples[fed:upto])
        fed = upto
        before = len(decision_cpu)
        cpu, wall = time.thread_time(), time.perf_counter()
        frame = engine.frame(t)
        cpu, wall = (time.thread_time() - cpu) * 1e3, (time.perf_counter() - wall) * 1e3
        if len(decision_cpu) == before:
            frame_cpu.append(cpu)
            frame_wall.append(wall)
        rotations[k], roots[k] = frame.rotations, frame.root
    dance = replace(db.skeleton(rotations, roots), frame_time=1.0 / fps)
    report = evaluate(db, dance, samples=samples, log=list(engine.decisions))
    response = report["response"]
    return {
        "db": db_path.name, "joints": len(db.parents), "seconds": count / fps, "engine_load_s": round(load_s, 2),
        "candidates_per_segment": round(db.num_candidates / db.num_segments, 1),
        "decisions": len(decision_cpu),
        "decision_cpu_ms_p50": _p(decision_cpu, 50), "decision_cpu_ms_p99": _p(decision_cpu, 99),
        "decision_wall_ms_p99": _p(decision_wall, 99),
        "frame_cpu_ms_p50": _p(frame_cpu, 50), "frame_cpu_ms_p99": _p(frame_cpu, 99),
        "frame_wall_ms_p99": _p(frame_wall, 99),
        "beat_alignment": round(report["beat_alignment"], 3),
        "baseline_random": round(report["baseline_random"]["beat_alignment"], 3),
        "alignment_ratio": round(report["alignment_vs_baseline"], 2),
        "joint_jump_ratio": round(report["joint_jump_ratio"], 2),
        "frames_over_library_p999": report["frames_over_library_p999"],
        "foot_skating_ratio": round(report.get("foot_skating_ratio") or 0.0, 2),
        "correlation_lag1": _r(response["pearson_lag1"]), "correlation_engine": _r(response.get("pearson_engine")),
        "windows": response["windows"],
    }


def _p(values, q) -> float:
    return round(float(np.percentile(values, q)), 4) if len(values) else float("nan")


def _r(value) -> float | None:
    return None if value is None else round(value, 2)


def verdicts(row: dict) -> dict:
    frame_target = TARGETS["frame_ms"][43 if row["joints"] <= 43 else 100]
    return {
        "decision": row["decision_cpu_ms_p99"] < TARGETS["decision_ms"],
        "frame": row["frame_cpu_ms_p99"] < frame_target,
        "alignment": row["alignment_ratio"] >= TARGETS["alignment_ratio"],
        "jump": row["joint_jump_ratio"] <= TARGETS["jump_ratio"],
        "correlation": (row["correlation_lag1"] or 0.0) >= TARGETS["correlation"],
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", default="/tmp/dancebox-bench-engine", help="databases and takes go here")
    parser.add_argument("--seconds", type=float, default=90.0, help="longest render per song")
    parser.add_argument("--quick", action="store_true", help="only the first run")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    data, work = data_dir(), Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    rows = []
    for song, library in RUNS[:1] if args.quick else RUNS:
        db_path = work / f"{song}_{library}.dbx"
        build(data / SONGS[song], data / LIBRARIES[library], db_path, BUILD_ARGS.get(song, []))
        from appliance.database import SongDatabase

        seconds = min(args.seconds, float(SongDatabase.load(db_path, verify=False).segments[-1, 1]))
        take = make_take(data, seconds, work / f"take_{int(seconds)}s.jsonl")
        row = run_one(db_path, take, seconds)
        row["pass"] = verdicts(row)
        rows.append(row)
        if not args.json:
            print(_line(row), flush=True)
    if args.json:
        print(json.dumps(rows))
    return 0


def _line(row: dict) -> str:
    ok = {k: "PASS" if v else "FAIL" for k, v in row["pass"].items()}
    return (f"{row['db']:28s} J={row['joints']:3d} {row['seconds']:5.1f}s {row['candidates_per_segment']:6.0f} cand/seg | "
            f"decision p99 {row['decision_cpu_ms_p99']:.3f} ms cpu ({row['decision_wall_ms_p99']:.3f} wall) {ok['decision']} | "
            f"frame p99 {row['frame_cpu_ms_p99']:.3f} ms cpu ({row['frame_wall_ms_p99']:.3f} wall) {ok['frame']} | "
            f"BAS {row['beat_alignment']:.3f} vs random {row['baseline_random']:.3f} = {row['alignment_ratio']:.2f}x {ok['alignment']} | "
            f"jump {row['joint_jump_ratio']:.2f}x lib p99.9 ({row['frames_over_library_p999']} frames) {ok['jump']} | "
            f"skate {row['foot_skating_ratio']:.2f}x lib | "
            f"r(dI_usr, dI_motion) {row['correlation_lag1']} measured, {row['correlation_engine']} engine, "
            f"{row['windows']} windows {ok['correlation']}")


if __name__ == "__main__":
    sys.exit(main())
