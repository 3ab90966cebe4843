"""The dance engine against its targets (issue 4), on shared songs and the shared mocap library.

For each (song, library): build the song database with the real builder, simulate a calm /
energetic / calm accelerometer take from motion capture (an accelerometer in the right hand of
calm and of energetic dancers, written as a Wii Remote take and decoded by the box's own driver),
render the song with it on a virtual clock, and score the render with ``dancebox-build eval``'s
functions. Printed, with PASS/FAIL:

* engine start (the database already loaded): at most 0.2 s;
* per decision (eq. 4's selection; the segment it switches to is prepared on the frames before
  the switch plays, and counted there): p99 at most 0.5 ms;
* per displayed frame, pose synthesis: p99 at most 0.5 ms (43 and 100 joints);
* beat alignment (Bailando, sigma 0.05 s) at least 2x that of random real dance (the library's
  clips laid on the song at random offsets, see ``evaluate.random_baseline``);
* no joint jump above the library's 99.9th percentile of per-frame joint displacement;
* intensity-change correlation (user vs dance, per decision) at least 0.7.

Times are thread CPU time (what the engine costs; robust when other processes share the cores)
with wall-clock time next to them.

``--baseline DIR`` times another checkout of the project (``git archive REV | tar -x -C DIR``)
against this one instead, on the same databases (its copy written as format version 1 when it is
older) and the same takes, alternating the two ``--repeats`` times in subprocesses, and prints the
median of each figure side by side with the ratio: on a shared machine only such ratios mean much.

With ``--least-of K`` each of those runs plays the song K times and also reports, per frame and
per decision, the least of the K times ("least" rows): the code's own cost, with most of what
other processes on a shared machine add (interruptions, evicted caches) filtered out.

``--instructions`` (with ``--baseline``) counts instead the instructions each engine's decisions
execute, under callgrind (valgrind's; ``make bench`` installs it): the same count on every run,
for the changes a shared machine's timings cannot resolve. It is work, not time (a cold cache's
cost is not in it), and slow (about 5 minutes for 30 s of song).

Run: ``.venv/bin/python bench/bench_engine.py [--work DIR] [--quick] [--library NAME] [--json] [--baseline DIR [--repeats N] [--least-of K] [--instructions]]``
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from bench._data import CALM, ENERGETIC, data_dir, passage_specs  # noqa: E402
from bench._engine_timing import drive, start, summary  # noqa: E402

SONGS = {
    "blues": "music/gtzan/blues.00017.wav",
    "disco": "music/gtzan/disco.00004.wav",
    "armygeddon": "music/fretsonfire/muldjord__armygeddon.ogg",
}
# The song ends in near silence: no library rhythm matches its last segment above the default.
BUILD_ARGS = {"armygeddon": ["--threshold", "0"]}
LIBRARIES = {"salsa43": "mocap/cmu_60_61_salsa", "modern100": "mocap/cmu_005_modern_dance"}
RUNS = [("blues", "salsa43"), ("disco", "salsa43"), ("armygeddon", "salsa43"), ("blues", "modern100"),
        ("armygeddon", "modern100")]
# Clips (file, start, end) an accelerometer in the right hand reads as calm or as energetic.
TARGETS = {"start_s": 0.2, "decision_ms": 0.5, "frame_ms": {43: 0.5, 100: 0.5}, "alignment_ratio": 2.0,
           "jump_ratio": 1.0, "correlation": 0.7}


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
    from appliance.engine.render import load_sensor
    from offline_tools.evaluate import evaluate

    db, engine, started = start(str(db_path))
    samples = load_sensor(take_url)
    count = int(min(seconds, float(db.segments[-1, 1])) * fps)
    times = drive(engine, samples, count, fps, keep=True)
    timing = summary(times)
    dance = replace(db.skeleton(times["rotations"], times["roots"]), frame_time=1.0 / fps)
    report = evaluate(db, dance, samples=samples, log=list(engine.decisions))
    response = report["response"]
    return {
        "db": db_path.name, "joints": len(db.parents), "seconds": count / fps,
        "load_s": round(started["load_s"], 3), "engine_load_s": round(started["start_wall_s"], 3),
        "engine_start_cpu_s": round(started["start_cpu_s"], 3),
        "candidates_per_segment": round(db.num_candidates / db.num_segments, 1),
        "decisions": timing["decisions"],
        "decision_cpu_ms_p50": timing["decision_cpu_ms_p50"], "decision_cpu_ms_p99": timing["decision_cpu_ms_p99"],
        "decision_wall_ms_p99": timing["decision_wall_ms_p99"],
        "frame_cpu_ms_p50": timing["frame_cpu_ms_p50"], "frame_cpu_ms_p99": timing["frame_cpu_ms_p99"],
        "frame_wall_ms_p99": timing["frame_wall_ms_p99"],
        "beat_alignment": round(report["beat_alignment"], 3),
        "baseline_random": round(report["baseline_random"]["beat_alignment"], 3),
        "alignment_ratio": round(report["alignment_vs_baseline"], 2),
        "joint_jump_ratio": round(report["joint_jump_ratio"], 2),
        "frames_over_library_p999": report["frames_over_library_p999"],
        "foot_skating_ratio": round(report.get("foot_skating_ratio") or 0.0, 2),
        "correlation_lag1": _r(response["pearson_lag1"]), "correlation_engine": _r(response.get("pearson_engine")),
        "windows": response["windows"],
        "load_avg_1min": round(os.getloadavg()[0], 2),   # the machine is shared: how busy it was
    }


def _p(values, q) -> float:
    return round(float(np.percentile(values, q)), 4) if len(values) else float("nan")


def _r(value) -> float | None:
    return None if value is None else round(value, 2)


def verdicts(row: dict) -> dict:
    frame_target = TARGETS["frame_ms"][43 if row["joints"] <= 43 else 100]
    return {
        "start": row["engine_start_cpu_s"] <= TARGETS["start_s"],
        "decision": row["decision_cpu_ms_p99"] <= TARGETS["decision_ms"],
        "frame": row["frame_cpu_ms_p99"] <= frame_target,
        "alignment": row["alignment_ratio"] >= TARGETS["alignment_ratio"],
        "jump": row["joint_jump_ratio"] <= TARGETS["jump_ratio"],
        "correlation": (row["correlation_lag1"] or 0.0) >= TARGETS["correlation"],
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", default="/tmp/dancebox-bench-engine", help="databases and takes go here")
    parser.add_argument("--seconds", type=float, default=90.0, help="longest render per song")
    parser.add_argument("--quick", action="store_true", help="only the first run")
    parser.add_argument("--library", choices=sorted(LIBRARIES), help="only the runs on this library")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--baseline", help="another checkout of the project: time it against this one")
    parser.add_argument("--repeats", type=int, default=3, help="with --baseline: runs of each, alternating")
    parser.add_argument("--least-of", type=int, default=1,
                        help="with --baseline: each run also takes, per frame and per decision, the least time of "
                             "this many identical runs (filters a shared machine's interruptions)")
    parser.add_argument("--instructions", action="store_true",
                        help="with --baseline: count the decisions' instructions under callgrind instead of timing "
                             "them (slow: use --seconds 30)")
    args = parser.parse_args()
    if args.instructions and not args.baseline:
        parser.error("--instructions counts against another checkout: give it with --baseline DIR")
    data, work = data_dir(), Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    if args.baseline and args.instructions:
        return count_instructions(data, work, Path(args.baseline), args)
    if args.baseline:
        return compare(data, work, Path(args.baseline), args)
    rows = []
    for song, library in _runs(args):
        db_path, take, seconds = prepare(data, work, song, library, args.seconds)
        row = run_one(db_path, take, seconds)
        row["pass"] = verdicts(row)
        rows.append(row)
        if not args.json:
            print(_line(row), flush=True)
    if args.json:
        print(json.dumps(rows))
    return 0


def _runs(args) -> list[tuple[str, str]]:
    """The (song, library) pairs asked for: all, the first (``--quick``), or one library's."""
    runs = [run for run in RUNS if args.library in (None, run[1])]
    return runs[:1] if args.quick else runs


def prepare(data: Path, work: Path, song: str, library: str, longest: float) -> tuple[Path, str, float]:
    """The pair's database (built when missing), its take and the seconds played: the song's, at most ``longest``."""
    from appliance.database import SongDatabase

    db_path = work / f"{song}_{library}.dbx"
    build(data / SONGS[song], data / LIBRARIES[library], db_path, BUILD_ARGS.get(song, []))
    seconds = min(longest, float(SongDatabase.load(db_path, verify=False).segments[-1, 1]))
    return db_path, make_take(data, seconds, work / f"take_{int(seconds)}s.jsonl"), seconds


COMPARED = [("start_cpu_s", "start s cpu"), ("start_wall_s", "start s wall"), ("load_s", "load s wall"),
            ("decision_cpu_ms_p99", "decision p99 ms cpu"), ("decision_wall_ms_p99", "decision p99 ms wall"),
            ("frame_cpu_ms_p99", "frame p99 ms cpu"), ("frame_wall_ms_p99", "frame p99 ms wall"),
            ("decision_cpu_ms_p50", "decision p50 ms cpu"), ("frame_cpu_ms_p50", "frame p50 ms cpu")]

LEAST = [("least_decision_cpu_ms_p99", "least decision p99 cpu"), ("least_frame_cpu_ms_p99", "least frame p99 cpu"),
         ("least_decision_cpu_ms_p50", "least decision p50 cpu"), ("least_frame_cpu_ms_p50", "least frame p50 cpu")]


def compare(data: Path, work: Path, baseline: Path, args) -> int:
    """Time ``baseline``'s engine against this one's, alternating runs, medians side by side."""
    results = []
    for song, library in _runs(args):
        db_path, take, seconds = prepare(data, work, song, library, args.seconds)
        old_path = _for_baseline(db_path, baseline)
        runs: dict[str, list[dict]] = {"baseline": [], "this": []}
        for _ in range(max(args.repeats, 1)):
            for name, code, path in (("baseline", baseline, old_path), ("this", REPO, db_path)):
                env = dict(os.environ, PYTHONPATH=str(code))
                out = subprocess.run([sys.executable, str(REPO / "bench" / "_engine_timing.py"), str(path), take,
                                      str(seconds), str(args.least_of)],
                                     env=env, check=True, capture_output=True, text=True).stdout
                runs[name].append(json.loads(out.strip().splitlines()[-1]))
        row = {"db": db_path.name, "joints": runs["this"][0]["joints"], "repeats": len(runs["this"]),
               "load_avg_1min": round(os.getloadavg()[0], 2)}
        compared = COMPARED + (LEAST if args.least_of > 1 else [])
        for key, _ in compared:
            old = float(np.median([r[key] for r in runs["baseline"]]))
            new = float(np.median([r[key] for r in runs["this"]]))
            row[key] = {"baseline": round(old, 4), "this": round(new, 4), "ratio": round(old / new, 2) if new else None}
        results.append(row)
        if not args.json:
            print(f"{row['db']} (J={row['joints']}, median of {row['repeats']} alternating runs each, "
                  f"load average {row['load_avg_1min']:.1f} on {os.cpu_count()} cores)", flush=True)
            for key, label in compared:
                v = row[key]
                print(f"    {label:22s} baseline {v['baseline']:9.4f}  this {v['this']:9.4f}  = {v['ratio']}x faster",
                      flush=True)
    if args.json:
        print(json.dumps(results))
    return 0


def count_instructions(data: Path, work: Path, baseline: Path, args) -> int:
    """Instructions per decision of ``baseline``'s engine and this one's, counted by callgrind
    (``_engine_timing.count_decisions``): the same figure on every run, so a change of a few
    per cent shows, where the timings of a shared machine move by tens of per cent from run to
    run. It counts work, not time: what a cold cache adds to a decision is not in it."""
    if shutil.which("valgrind") is None:
        print("valgrind is not installed (apt-get install valgrind): no instruction counts", file=sys.stderr)
        return 1
    results = []
    for song, library in _runs(args):
        db_path, take, seconds = prepare(data, work, song, library, args.seconds)
        jobs = {}
        for name, code, path in (("baseline", baseline, _for_baseline(db_path, baseline)), ("this", REPO, db_path)):
            out = work / f"callgrind.{name}.out"
            command = ["valgrind", "--tool=callgrind", "--toggle-collect=filter_next", f"--callgrind-out-file={out}",
                       sys.executable, str(REPO / "bench" / "_engine_timing.py"), "--count", str(path), take,
                       str(seconds)]
            jobs[name] = (subprocess.Popen(command, env=dict(os.environ, PYTHONPATH=str(code)), text=True,
                                           stdout=subprocess.PIPE, stderr=subprocess.PIPE), out)
        row = {"db": db_path.name, "seconds": seconds}
        for name, (job, out) in jobs.items():   # both at once: a count does not depend on the other's load
            stdout, stderr = job.communicate()
            out.unlink(missing_ok=True)
            counted = re.search(r"Collected : (\d+)", stderr)
            if job.returncode != 0 or counted is None:
                raise RuntimeError(f"callgrind run of the {name} engine failed:\n{stderr[-2000:]}")
            decisions = json.loads(stdout.strip().splitlines()[-1])["decisions"]
            row[name] = {"decisions": decisions, "instructions_per_decision": int(counted.group(1)) // max(decisions, 1)}
        old, new = row["baseline"]["instructions_per_decision"], row["this"]["instructions_per_decision"]
        row["ratio"] = round(old / new, 3) if new else None
        results.append(row)
        if not args.json:
            print(f"{row['db']} ({seconds:.0f} s, {row['this']['decisions']} decisions): instructions per decision "
                  f"baseline {old:,}  this {new:,}  = {row['ratio']}x fewer", flush=True)
    if args.json:
        print(json.dumps(results))
    return 0


def _for_baseline(db_path: Path, baseline: Path) -> Path:
    """The database as ``baseline``'s loader reads it: the same arrays, as format version 1 when
    that checkout predates the stored engine arrays (version 2)."""
    text = (baseline / "appliance" / "database.py").read_text()
    if "ENGINE_SCHEMA" in text:
        return db_path
    from appliance import database as dbfile

    out = db_path.with_suffix(".v1.dbx")
    if out.exists() and out.stat().st_mtime >= db_path.stat().st_mtime:
        return out
    db = dbfile.load_database(db_path)
    header = {k: v for k, v in db.header.items() if k not in ("format", "version", "arrays")}
    arrays = {name: np.ascontiguousarray(db.arrays[name]) for name in dbfile.SCHEMA}
    table, offset, blobs = {}, 0, []
    for name, array in arrays.items():
        table[name] = {"dtype": array.dtype.str, "shape": list(array.shape), "offset": offset}
        blobs.append(array.tobytes() + b"\0" * dbfile._pad(array.nbytes))
        offset += len(blobs[-1])
    head = json.dumps(dict(header, format=dbfile.FORMAT_NAME, version=1, arrays=table), separators=(",", ":")).encode()
    head += b" " * dbfile._pad(dbfile._PREAMBLE.size + len(head))
    body = dbfile._PREAMBLE.pack(dbfile.MAGIC, 1, len(head)) + head + b"".join(blobs)
    out.write_bytes(body + dbfile.TRAILER_TAG + hashlib.sha256(body).digest())
    return out


def _line(row: dict) -> str:
    ok = {k: "PASS" if v else "FAIL" for k, v in row["pass"].items()}
    return (f"{row['db']:28s} J={row['joints']:3d} {row['seconds']:5.1f}s {row['candidates_per_segment']:6.0f} cand/seg | "
            f"start {row['engine_start_cpu_s']:.3f} s cpu ({row['engine_load_s']:.3f} wall, load {row['load_s']:.3f}) "
            f"{ok['start']} | "
            f"decision p99 {row['decision_cpu_ms_p99']:.3f} ms cpu ({row['decision_wall_ms_p99']:.3f} wall) {ok['decision']} | "
            f"frame p99 {row['frame_cpu_ms_p99']:.3f} ms cpu ({row['frame_wall_ms_p99']:.3f} wall) {ok['frame']} | "
            f"BAS {row['beat_alignment']:.3f} vs random {row['baseline_random']:.3f} = {row['alignment_ratio']:.2f}x {ok['alignment']} | "
            f"jump {row['joint_jump_ratio']:.2f}x lib p99.9 ({row['frames_over_library_p999']} frames) {ok['jump']} | "
            f"skate {row['foot_skating_ratio']:.2f}x lib | "
            f"r(dI_usr, dI_motion) {row['correlation_lag1']} measured, {row['correlation_engine']} engine, "
            f"{row['windows']} windows {ok['correlation']} | load {row['load_avg_1min']:.1f}")


if __name__ == "__main__":
    sys.exit(main())
