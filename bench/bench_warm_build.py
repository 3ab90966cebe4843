"""Warm build time of the 91 s song against the 69-minute mixed library, this code beside another.

The build ``bench_retarget``'s warm-build line times: the shared salsa and modern libraries read
from the analysis cache, the modern takes retargeted onto the salsa skeleton (from the cache), the
whole repeated to ``bench_table1``'s 69 minutes, then candidates, connectivity and the database of
``bench_table1``'s 91 s cut of a shared song (its music analysed before, untimed).

``--baseline DIR`` names a checkout of other code (an older commit: ``git worktree add /tmp/base
<commit>``, or ``git archive <commit> | tar -x -C /tmp/base``). Each round runs one fresh process per
tree, the trees alternating, so that both see the same machine load; each process builds once to
load its kernels and page the library in, then ``--repeats`` timed builds. Printed per tree: wall
and CPU seconds (this process and its library workers) of the warm build (best and median over
every timed build), and wall seconds per stage. The two trees' candidates, transitions and database
digests are compared: a faster build must build the same database.

Run: ``.venv/bin/python bench/bench_warm_build.py [--baseline DIR] [--rounds 3] [--repeats 2] [--jobs 2]``
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
TARGET_S = 3.0
STAGES = ("library", "retarget", "candidates", "connectivity", "write")


def cpu_seconds() -> float:
    """CPU seconds of this process and its finished children (the library's worker processes)."""
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def child(out: Path, song: Path, repeats: int, jobs: int) -> None:
    """Run in a tree's own process (``PYTHONPATH`` = that tree): time warm builds, save what they built."""
    import numpy as np

    sys.path.insert(0, os.environ["PYTHONPATH"].split(os.pathsep)[0])
    from bench._data import data_dir
    from bench.bench_table1 import LIBRARY_MINUTES, repeated_library
    from offline_tools.build import BuildSettings, build_from_analyses
    from offline_tools.library import load_library
    from offline_tools.music_analysis import analyse_music
    from offline_tools.retarget import onto_one_skeleton

    data = data_dir()
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        music = analyse_music(song)
        for attempt in range(repeats + 1):  # the first loads the kernels and pages the library in
            wall, cpu = time.perf_counter(), cpu_seconds()
            library = load_library([data / "mocap"], jobs=jobs)
            load_s = time.perf_counter() - wall
            clock = time.perf_counter()
            mixed = onto_one_skeleton(library, "daz")
            retarget_s = time.perf_counter() - clock
            clips = repeated_library(mixed.clips, LIBRARY_MINUTES)
            result = build_from_analyses(music, clips, mixed.family, Path(tmp) / "91.dbx", BuildSettings())
            run = {"wall_s": time.perf_counter() - wall, "cpu_s": cpu_seconds() - cpu,
                   "stages": dict(result.timings, library=load_s, retarget=retarget_s)}
            if attempt:
                runs.append(run)
        c, t = result.candidates, result.transitions
        np.savez(out.with_suffix(".npz"), **{f"cand_{k}": getattr(c, k) for k in (
            "segment_offsets", "clip", "start", "frames", "scale", "score", "best_score", "above_threshold")},
                 **{f"trans_{k}": getattr(t, k) for k in ("offsets", "target", "cost", "fallback")})
    out.write_text(json.dumps({"runs": runs, "sha256": result.summary["sha256"], "clips": len(clips),
                               "minutes": sum(c.motion.duration for c in clips) / 60,
                               "candidates": int(c.num_candidates), "transitions": int(t.count)}))


def run_tree(tree: Path, out: Path, song: Path, repeats: int, jobs: int) -> dict:
    env = dict(os.environ, PYTHONPATH=str(tree))
    subprocess.run([sys.executable, str(Path(__file__).resolve()), "--child", str(out), "--song", str(song),
                    "--repeats", str(repeats), "--jobs", str(jobs)], env=env, check=True, cwd=str(tree))
    return json.loads(out.read_text())


def same_results(a: Path, b: Path) -> list[str]:
    """Names of the arrays that differ between two trees' builds (empty: the same)."""
    import numpy as np

    with np.load(a) as x, np.load(b) as y:
        return [k for k in x.files if x[k].shape != y[k].shape or not np.array_equal(x[k], y[k])]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", help="a checkout of other code to time beside this one")
    parser.add_argument("--rounds", type=int, default=3, help="processes per tree, alternating (default 3)")
    parser.add_argument("--repeats", type=int, default=2, help="timed builds per process (default 2)")
    parser.add_argument("--jobs", type=int, default=2, help="library worker processes, as bench_retarget (default 2)")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    parser.add_argument("--song", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(Path(args.child), Path(args.song), args.repeats, args.jobs)
        return 0
    sys.path.insert(0, str(REPO))
    from bench._data import data_dir
    from bench.bench_table1 import SONGS, cut_song

    trees = {"this tree": REPO}
    if args.baseline:
        trees = {"baseline": Path(args.baseline).resolve(), **trees}
    results: dict[str, list[dict]] = {name: [] for name in trees}
    with tempfile.TemporaryDirectory() as tmp:
        song = cut_song(data_dir() / SONGS[91], 91.0, Path(tmp))  # one file: the same header in both databases
        outputs = {}
        for round_ in range(args.rounds):
            for name, tree in trees.items():
                outputs[name] = Path(tmp) / f"{name.replace(' ', '_')}_{round_}.json"
                results[name].append(run_tree(tree, outputs[name], song, args.repeats, args.jobs))
                print(f"round {round_ + 1}/{args.rounds}: {name} done", file=sys.stderr, flush=True)
        differ = same_results(*(o.with_suffix(".npz") for o in outputs.values())) if len(trees) == 2 else None

    first = next(iter(results.values()))[0]
    print(f"warm build: the 91 s song against {first['clips']} clips ({first['minutes']:.1f} min, salsa + modern "
          f"retargeted onto the salsa skeleton, library analysis and retargeting from the cache); "
          f"{args.rounds} processes x {args.repeats} builds per tree, alternating; load average "
          f"{os.getloadavg()[0]:.1f} at the end on {os.cpu_count()} cores")
    print()
    print("| tree | warm build wall (best / median) | CPU (best / median) | "
          + " | ".join(f"{s} wall (median)" for s in STAGES) + f" | under {TARGET_S:g} s |")
    print("|---|---|---|" + "---|" * len(STAGES) + "---|")
    for name, rounds in results.items():
        runs = [r for one in rounds for r in one["runs"]]
        wall, cpu = [r["wall_s"] for r in runs], [r["cpu_s"] for r in runs]
        stages = [f"{statistics.median(r['stages'].get(s, 0.0) for r in runs):.2f} s" for s in STAGES]
        print(f"| {name} | {min(wall):.2f} / {statistics.median(wall):.2f} s | "
              f"{min(cpu):.2f} / {statistics.median(cpu):.2f} s | " + " | ".join(stages)
              + f" | {'yes' if statistics.median(wall) < TARGET_S else 'no'} (median) |")
    print("(CPU seconds are the estimate for a quiet machine: on a loaded one the wall also counts waiting "
          "for the cores, and OpenBLAS's threads, spinning for their turn, make its products slower still; "
          "OPENBLAS_NUM_THREADS=1 takes them out of both trees)")
    if len(trees) == 2:
        (a, ra), (b, rb) = results.items()
        med = {n: statistics.median(r["wall_s"] for one in rs for r in one["runs"]) for n, rs in results.items()}
        cpu = {n: statistics.median(r["cpu_s"] for one in rs for r in one["runs"]) for n, rs in results.items()}
        print()
        print(f"{b} / {a}: wall x{med[b] / med[a]:.2f}, CPU x{cpu[b] / cpu[a]:.2f} (medians)")
        same_digest = ra[-1]["sha256"] == rb[-1]["sha256"]
        print(f"same candidates and transitions: {'yes' if not differ else 'no, ' + ', '.join(differ)}; "
              f"same database bytes (sha256): {'yes' if same_digest else 'no'}; "
              f"{rb[-1]['candidates']} candidates, {rb[-1]['transitions']} transitions")
    return 0


if __name__ == "__main__":
    sys.exit(main())
