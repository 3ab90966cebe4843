"""Offscreen display frame rate at 1280x720 on this machine's GL (llvmpipe here).

Draws real capture from the shared library: a 43-joint skeleton (salsa, metres) and a 100-joint
one with fingers (modern dance, cm), each without and with a snapshot (glReadPixels) per frame.
Target: >= 30 fps for every row. Run: .venv/bin/python bench/bench_display_fps.py [--frames N]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from appliance.display import Scene, open_display  # noqa: E402
from appliance.motion import figure_height, load_bvh  # noqa: E402

TARGET_FPS = 30.0


def data_dir() -> Path:
    return Path(os.environ.get("DANCEBOX_DATA") or REPO.parent / "shared" / "data").resolve()


def scenes(path: Path, frames: int) -> list[Scene]:
    motion = load_bvh(path).slice(0, frames)
    positions = motion.world_positions()
    height = figure_height(motion)
    return [
        Scene(positions[f], motion.parents, height, status=f"{motion.name}  frame {f}  sensor: replay",
              user_intensity=(f % 60) / 60, motion_intensity=0.5, joint_names=motion.joint_names,
              time=f * motion.frame_time)
        for f in range(positions.shape[0])
    ]


def measure(display, frames: list[Scene], snapshot: bool) -> tuple[float, float, float]:
    """Return (frames per second, main-thread ms per frame, whole-process CPU ms per frame).

    The process CPU time includes llvmpipe's rasterizer threads: on a busy machine, where the
    frame rate depends on what else runs, it still tells how much work a frame is.
    """
    for scene in frames[:5]:
        display.draw(scene)
    display.finish()
    start, main, process = time.perf_counter(), time.thread_time(), time.process_time()
    for scene in frames:
        display.draw(scene)
        if snapshot:
            display.snapshot()
    display.finish()
    count = len(frames)
    return (count / (time.perf_counter() - start), (time.thread_time() - main) / count * 1000,
            (time.process_time() - process) / count * 1000)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=240)
    parser.add_argument("--width", type=int, default=1280)
    parser.add_argument("--height", type=int, default=720)
    args = parser.parse_args()
    mocap = data_dir() / "mocap"
    cases = [("43 joints (salsa)", mocap / "cmu_60_61_salsa" / "60_01_scaled.bvh"),
             ("100 joints (modern, fingers)", mocap / "cmu_005_modern_dance" / "005_02.bvh")]
    display = open_display("offscreen", args.width, args.height)
    print(f"offscreen {args.width}x{args.height} on {display.renderer_name}, {os.cpu_count()} cores,"
          f" load {os.getloadavg()[0]:.2f}")
    worst = float("inf")
    try:
        for label, path in cases:
            frames = scenes(path, args.frames)
            for snapshot in (False, True):
                fps, main_ms, cpu_ms = measure(display, frames, snapshot)
                worst = min(worst, fps)
                what = "with snapshot" if snapshot else "draw only"
                print(f"  {label:30s} {what:14s} {fps:6.1f} fps   main thread {main_ms:5.1f} ms/frame"
                      f"   all threads {cpu_ms:5.1f} CPU ms/frame")
    finally:
        display.close()
    verdict = "meets" if worst >= TARGET_FPS else "MISSES"
    print(f"slowest {worst:.1f} fps: {verdict} the {TARGET_FPS:.0f} fps target"
          f" (load {os.getloadavg()[0]:.2f}; measure on an otherwise idle machine)")
    # A miss on a machine busy with other work says little about the display: fail only when idle.
    busy = os.getloadavg()[0] > (os.cpu_count() or 1) * 0.75
    return 0 if worst >= TARGET_FPS or busy else 1


if __name__ == "__main__":
    sys.exit(main())
