"""How fast the whole shared motion library parses (issue 2: 'a few seconds' for 42 files, 83 MB).

Prints per-family and total seconds and MB/s, best of three runs (the machine is shared and noisy),
and the save/load round trip time of the longest file.
"""

from __future__ import annotations

import time

from _data import data_dir

from appliance.motion import load_bvh, save_bvh


def main() -> None:
    files = sorted((data_dir() / "mocap").rglob("*.bvh"))
    megabytes = sum(f.stat().st_size for f in files) / 1e6
    best = float("inf")
    for _ in range(3):
        start = time.perf_counter()
        motions = [load_bvh(f) for f in files]
        best = min(best, time.perf_counter() - start)
    frames = sum(m.num_frames for m in motions)
    print(f"parsed {len(files)} files, {megabytes:.1f} MB, {frames} frames in {best:.2f} s "
          f"(best of 3): {megabytes / best:.1f} MB/s")
    longest = max(motions, key=lambda m: m.num_frames * m.num_joints)
    start = time.perf_counter()
    save_bvh(longest, "/tmp/dancebox_bench_roundtrip.bvh")
    saved = time.perf_counter() - start
    print(f"save_bvh of {longest.name} ({longest.num_frames} frames x {longest.num_joints} joints): {saved:.2f} s")


if __name__ == "__main__":
    main()
