"""``dancebox render --video`` speed on a 3-minute song, in x real time (issue: at least 5x by the wall clock).

Builds the database of a 172 s shared song (``arcade_anttis/1918.mp3``) against the salsa library,
then renders the whole song with video at the defaults (640x360, 30 video fps, BVH at 60 fps, x264
ultrafast, one drawing job per usable core) and with ``--video-jobs 1``, and, side by side in the
same run, 30 s excerpts at the defaults, with llvmpipe's rasterizer threads per job at 1 and 2
instead of the default 0 (``LP_NUM_THREADS``), with the previous default encoder preset (superfast)
and at the older settings (960x540, 60 video fps), and the whole song without video. Printed per
run: wall seconds, x real time by the wall clock (song seconds / wall seconds), the CPU seconds of
the render and its children (drawing jobs, ffmpeg) per song second, and the x real time those CPU
seconds allow on this machine's cores when nothing else runs: spread over all cores, but not
shorter than the dance, which runs on one (the machine is shared: wall time depends on the others'
load, printed next to it), and the video file's size per song second.

``--against DIR`` (another checkout, e.g. ``git worktree add --detach /tmp/main main``) renders the
whole song with video at the defaults alternately with this checkout's code and that one's,
``--rounds`` times each, and prints the least wall time and CPU per song second of each side by
side: on a shared machine only measurements taken together compare.

Run: ``.venv/bin/python bench/bench_video.py [--work DIR] [--seconds S] [--against DIR [--rounds N]] [--json]``
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from bench._data import data_dir  # noqa: E402

SONG = "music/arcade_anttis/1918.mp3"
LIBRARY = "mocap/cmu_60_61_salsa"
TARGET = 5.0


def _bin(name: str) -> str:
    local = REPO / ".venv" / "bin" / name
    return str(local) if local.exists() else str(Path(sys.executable).parent / name)


def _loads(db: Path) -> bool:
    from appliance.database import SongDatabase
    from appliance.errors import DanceboxError

    try:
        SongDatabase.load(db, verify=False)
        return True
    except (DanceboxError, OSError):
        return False


def render(db: Path, work: Path, label: str, extra: list[str], code: Path = REPO, env: dict | None = None) -> dict:
    """One render in a child process running the code in ``code``; wall time, and CPU time of it and
    its children (drawing jobs, ffmpeg). ``env``: extra environment variables."""
    env = dict(os.environ, **(env or {}),
               PYTHONPATH=os.pathsep.join(filter(None, [str(code), os.environ.get("PYTHONPATH")])))
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    load = os.getloadavg()[0]
    began = time.perf_counter()
    out = subprocess.run([sys.executable, "-m", "appliance", "render", "--db", str(db),
                          "--out", str(work / f"{label}.bvh"), "--json", *extra],
                         check=True, capture_output=True, text=True, cwd=code, env=env).stdout
    wall = time.perf_counter() - began
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    summary = json.loads(out.strip().splitlines()[-1])
    seconds = summary["seconds"]
    video = summary.get("video")
    size = os.path.getsize(video) if video and os.path.exists(video) else 0
    cores = len(os.sched_getaffinity(0))
    # Spread over all cores, but not shorter than the dance, which runs on one (while the jobs draw
    # the pieces it has reached). Older code reports no dance time, and its CPU counts as spread
    # over all cores too, which flatters it: it ran on one thread and the GL threads it fed.
    serial = min(float(summary.get("dance_cpu_seconds", 0.0)), cpu)
    idle_wall = max(cpu / cores, serial)
    return {"run": label, "song_seconds": seconds, "video_frames": summary.get("video_frames", 0),
            "video_jobs": summary.get("video_jobs"), "wall_s": round(wall, 2), "x_real_time": round(seconds / wall, 2),
            "cpu_s_per_song_s": round(cpu / seconds, 3), "dance_cpu_s": round(serial, 2),
            "x_real_time_cpu_bound": round(seconds / idle_wall, 2), "load_before": round(load, 2),
            "kbyte_per_song_s": round(size / 1000 / seconds, 1)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=Path("/tmp/dancebox-bench-video"))
    parser.add_argument("--seconds", type=float, help="render only this much of the song (default: all of it)")
    parser.add_argument("--against", type=Path, help="another checkout to compare with, side by side")
    parser.add_argument("--rounds", type=int, default=2, help="renders of each checkout with --against (default 2)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    if args.against is not None and not (args.against / "appliance" / "__init__.py").is_file():
        parser.error(f"--against {args.against}: not a dancebox checkout (no appliance/ package there)")
    data = data_dir()
    args.work.mkdir(parents=True, exist_ok=True)
    db = args.work / "1918.dbx"
    if not _loads(db):  # missing, or written by an older format
        subprocess.run([_bin("dancebox-build"), "db", "--music", str(data / SONG), "--library", str(data / LIBRARY),
                        "--out", str(db), "--json"], check=True, stdout=subprocess.DEVNULL)
    whole = ["--seconds", str(args.seconds)] if args.seconds else []
    if args.against is not None:
        return compare(db, args.work, whole, args.against.resolve(), args.rounds, args.json)
    runs = [
        render(db, args.work, "video_default", ["--video", str(args.work / "default.mp4"), *whole]),
        render(db, args.work, "video_jobs_1", ["--video", str(args.work / "jobs1.mp4"), "--video-jobs", "1", *whole]),
        render(db, args.work, "video_default_30s", ["--video", str(args.work / "default30.mp4"), "--seconds", "30"]),
        *(render(db, args.work, f"video_30s_lp_threads_{n}", ["--video", str(args.work / f"lp{n}.mp4"), "--seconds", "30"],
                 env={"LP_NUM_THREADS": str(n)}) for n in (1, 2)),
        render(db, args.work, "video_superfast_30s",
               ["--video", str(args.work / "superfast.mp4"), "--x264-preset", "superfast", "--seconds", "30"]),
        render(db, args.work, "video_960x540_60fps_30s",
               ["--video", str(args.work / "old.mp4"), "--size", "960x540", "--video-fps", "60", "--seconds", "30"]),
        render(db, args.work, "no_video", whole),
    ]
    cores = len(os.sched_getaffinity(0))
    if args.json:
        print(json.dumps({"runs": runs, "target_x_real_time": TARGET, "cores": cores}))
        return 0
    print(f"{'run':28s} {'song s':>7s} {'frames':>7s} {'jobs':>4s} {'wall s':>7s} {'x real':>7s} {'cpu/s':>7s} "
          f"{'x if idle':>9s} {'load':>5s} {'kB/s':>6s}")
    for r in runs:
        print(f"{r['run']:28s} {r['song_seconds']:7.1f} {r['video_frames']:7d} {r['video_jobs'] or 0:4d} "
              f"{r['wall_s']:7.1f} {r['x_real_time']:7.2f} {r['cpu_s_per_song_s']:7.3f} "
              f"{r['x_real_time_cpu_bound']:9.2f} {r['load_before']:5.1f} {r['kbyte_per_song_s']:6.1f}")
    first = runs[0]
    verdict = "PASS" if first["x_real_time"] >= TARGET else "FAIL"
    print(f"{verdict}: the default video render of a {first['song_seconds']:.0f} s song in {first['video_jobs']} jobs: "
          f"{first['x_real_time']:.2f}x real time by the wall clock here (target {TARGET:g}x), at a load of "
          f"{first['load_before']:.1f} on {cores} cores (the machine is shared); it takes {first['cpu_s_per_song_s']:.3f} "
          f"CPU s per song second, which allows {first['x_real_time_cpu_bound']:.2f}x on {cores} idle cores")
    return 0


def compare(db: Path, work: Path, whole: list[str], other: Path, rounds: int, as_json: bool) -> int:
    """The default video render, this checkout and ``other`` alternately; least CPU of each."""
    sides = {"this": REPO, "against": other}
    runs = {name: [] for name in sides}
    for round_ in range(rounds):
        for name, code in sides.items():
            runs[name].append(render(db, work, f"{name}_{round_}", ["--video", str(work / f"{name}.mp4"), *whole],
                                     code))
    if as_json:
        print(json.dumps({"runs": runs, "checkouts": {k: str(v) for k, v in sides.items()}, "target_x_real_time": TARGET,
                          "cores": len(os.sched_getaffinity(0))}))
        return 0
    print(f"{'checkout':40s} {'round':>5s} {'wall s':>7s} {'x real':>7s} {'cpu/s':>7s} {'x if idle':>9s} {'load':>5s}")
    for round_ in range(rounds):
        for name, code in sides.items():
            r = runs[name][round_]
            print(f"{str(code):40s} {round_:5d} {r['wall_s']:7.1f} {r['x_real_time']:7.2f} {r['cpu_s_per_song_s']:7.3f} "
                  f"{r['x_real_time_cpu_bound']:9.2f} {r['load_before']:5.1f}")
    best = {name: min(r["cpu_s_per_song_s"] for r in rs) for name, rs in runs.items()}
    fastest = {name: min(r["wall_s"] for r in rs) for name, rs in runs.items()}
    seconds = runs["this"][0]["song_seconds"]
    print(f"least wall time: this {fastest['this']:.1f} s ({seconds / fastest['this']:.2f}x real time), against "
          f"{fastest['against']:.1f} s ({seconds / fastest['against']:.2f}x): this takes "
          f"{fastest['this'] / fastest['against']:.2f} of its wall time")
    print(f"least CPU per song second: this {best['this']:.3f}, against {best['against']:.3f} "
          f"(this takes {best['this'] / best['against']:.2f} of it)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
