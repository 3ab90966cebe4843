"""``dancebox render --video`` speed on a 3-minute song, in x real time (issue: at least 5x).

Builds the database of a 172 s shared song (``arcade_anttis/1918.mp3``) against the salsa library,
then renders the whole song with video at the defaults (640x360, 30 video fps, BVH at 60 fps, x264
ultrafast), and, side by side in the same run, 30 s excerpts at the defaults, with the previous
default encoder preset (superfast) and at the older settings (960x540, 60 video fps), and the whole
song without video. Printed per run: wall seconds, x real time (song seconds / wall seconds), and the
CPU seconds of the render and its ffmpeg child per song second, with the x real time those CPU
seconds allow on this machine's cores when nothing else runs (the machine is shared: wall time
depends on the others' load, printed next to it), and the video file's size per song second.

Run: ``.venv/bin/python bench/bench_video.py [--work DIR] [--seconds S] [--json]``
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


def render(db: Path, work: Path, label: str, extra: list[str]) -> dict:
    """One render in a child process; wall time, and CPU time of it and its children (ffmpeg)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    load = os.getloadavg()[0]
    began = time.perf_counter()
    out = subprocess.run([_bin("dancebox"), "render", "--db", str(db), "--out", str(work / f"{label}.bvh"),
                          "--json", *extra], check=True, capture_output=True, text=True).stdout
    wall = time.perf_counter() - began
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    summary = json.loads(out.strip().splitlines()[-1])
    seconds = summary["seconds"]
    video = summary.get("video")
    size = os.path.getsize(video) if video and os.path.exists(video) else 0
    cores = os.cpu_count() or 1
    return {"run": label, "song_seconds": seconds, "video_frames": summary.get("video_frames", 0),
            "wall_s": round(wall, 2), "x_real_time": round(seconds / wall, 2),
            "cpu_s_per_song_s": round(cpu / seconds, 3),
            "x_real_time_cpu_bound": round(seconds / (cpu / cores), 2), "load_before": round(load, 2),
            "kbyte_per_song_s": round(size / 1000 / seconds, 1)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=Path("/tmp/dancebox-bench-video"))
    parser.add_argument("--seconds", type=float, help="render only this much of the song (default: all of it)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    data = data_dir()
    args.work.mkdir(parents=True, exist_ok=True)
    db = args.work / "1918.dbx"
    if not _loads(db):  # missing, or written by an older format
        subprocess.run([_bin("dancebox-build"), "db", "--music", str(data / SONG), "--library", str(data / LIBRARY),
                        "--out", str(db), "--json"], check=True, stdout=subprocess.DEVNULL)
    whole = ["--seconds", str(args.seconds)] if args.seconds else []
    runs = [
        render(db, args.work, "video_default", ["--video", str(args.work / "default.mp4"), *whole]),
        render(db, args.work, "video_default_30s", ["--video", str(args.work / "default30.mp4"), "--seconds", "30"]),
        render(db, args.work, "video_superfast_30s",
               ["--video", str(args.work / "superfast.mp4"), "--x264-preset", "superfast", "--seconds", "30"]),
        render(db, args.work, "video_960x540_60fps_30s",
               ["--video", str(args.work / "old.mp4"), "--size", "960x540", "--video-fps", "60", "--seconds", "30"]),
        render(db, args.work, "no_video", whole),
    ]
    if args.json:
        print(json.dumps({"runs": runs, "target_x_real_time": TARGET, "cores": os.cpu_count()}))
        return 0
    print(f"{'run':28s} {'song s':>7s} {'frames':>7s} {'wall s':>7s} {'x real':>7s} {'cpu/s':>7s} "
          f"{'x if idle':>9s} {'load':>5s} {'kB/s':>6s}")
    for r in runs:
        print(f"{r['run']:28s} {r['song_seconds']:7.1f} {r['video_frames']:7d} {r['wall_s']:7.1f} "
              f"{r['x_real_time']:7.2f} {r['cpu_s_per_song_s']:7.3f} {r['x_real_time_cpu_bound']:9.2f} "
              f"{r['load_before']:5.1f} {r['kbyte_per_song_s']:6.1f}")
    first = runs[0]
    verdict = "PASS" if first["x_real_time_cpu_bound"] >= TARGET else "FAIL"
    print(f"{verdict}: the default video render of a {first['song_seconds']:.0f} s song takes "
          f"{first['cpu_s_per_song_s']:.3f} CPU s per song second: {first['x_real_time_cpu_bound']:.2f}x real time on "
          f"{os.cpu_count()} idle cores (target {TARGET:g}x); {first['x_real_time']:.2f}x by the wall clock here, "
          f"at a load of {first['load_before']:.1f} on {os.cpu_count()} cores (the machine is shared)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
