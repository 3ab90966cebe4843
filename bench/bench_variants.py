"""Dance quality on motion and music the product has not seen (``tests/variants.py``).

The test suite only checks that each variant goes through; this prints how well it dances, so a
variant that builds but dances worse than the shared data shows up. For every motion variant
(against one song) and every song variant (against the shared Daz library cut): build seconds,
candidates per segment, beat alignment against random library excerpts, the largest joint jump
against the library's 99.9th percentile, foot skating against the library's, and how many
rendered frames are not standing (hips within 2 % of the height of the feet).

Run: ``.venv/bin/python bench/bench_variants.py [--work DIR] [--json] [--only NAME ...]``
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

from _data import REPO, data_dir

sys.path.insert(0, str(REPO / "tests"))

import numpy as np  # noqa: E402

import variants as V  # noqa: E402


def measure(run: dict, seconds: float) -> dict:
    from test_unseen_variants import _stance

    report, summary, db = run["report"], run["summary"], run["db"]
    height = float(db.header["skeleton"]["figure_height"])
    try:
        up = _stance(run["dance"], height)["hips_over_feet"]
        not_standing = float(np.mean(up < 0.02))
    except KeyError:  # a skeleton without named feet
        not_standing = None
    base = report.get("baseline_random", {}).get("beat_alignment")
    return {
        "build_s": round(seconds, 2),
        "skeleton": summary["skeleton"],
        "tempo": summary["tempo"],
        "candidates_per_segment": summary["candidates_per_segment_mean"],
        "fallbacks": summary["transition_fallbacks"],
        "beat_alignment": round(report["beat_alignment"], 3),
        "vs_random": round(report["beat_alignment"] / base, 2) if base else None,
        "jump_ratio": round(report["joint_jump_ratio"], 2) if report.get("joint_jump_ratio") else None,
        "skating_ratio": round(report["foot_skating_ratio"], 2) if report.get("foot_skating_ratio") else None,
        "not_standing": not_standing,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", help="folder for the generated files (default: a temporary one)")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--only", nargs="*", help="variant names to run")
    args = parser.parse_args()
    work = Path(args.work or tempfile.mkdtemp(prefix="dancebox-variants-"))
    os.environ.setdefault("DANCEBOX_CACHE", str(work / "cache"))
    from test_unseen_variants import run_pipeline  # after the cache is set

    data = data_dir()
    song = V.write_song_variant("stereo_48k_flac", data, work / "songs").path
    library = work / "daz"
    library.mkdir(parents=True, exist_ok=True)
    for motion in V.source_clips(data, "daz"):
        V.save_bvh(motion, library / f"{motion.name}.bvh")
    jobs = [("motion", n) for n in V.MOTION_VARIANTS] + [("song", n) for n in V.SONG_VARIANTS]
    results = {}
    for kind, name in jobs:
        if args.only and name not in args.only:
            continue
        start = time.perf_counter()
        try:
            if kind == "motion":
                variant = V.write_motion_variant(name, data, work / "motion")
                run = run_pipeline(variant.folder, song, work / "out" / name, skeleton=variant.skeleton)
            else:
                variant = V.write_song_variant(name, data, work / "songs" / name)
                run = run_pipeline(library, variant.path, work / "out" / name, render_start=variant.silence)
            results[name] = measure(run, time.perf_counter() - start)
        except Exception as exc:  # a bench reports every variant, whatever one of them does
            results[name] = {"error": f"{type(exc).__name__}: {exc}"[:300]}
        if not args.json:
            row = results[name]
            if "error" in row:
                print(f"{name:16s} ERROR {row['error']}")
            else:
                print(f"{name:16s} build {row['build_s']:5.1f} s  {row['skeleton'][:22]:22s} "
                      f"{row['tempo']:6.1f} BPM  cands {row['candidates_per_segment']:5.1f}  "
                      f"beat {row['beat_alignment']:.3f} ({row['vs_random']}x random)  "
                      f"jump {row['jump_ratio']}  skate {row['skating_ratio']}  "
                      f"not standing {row['not_standing']:.1%}")
    if args.json:
        print(json.dumps(results))
    return 1 if any("error" in r for r in results.values()) else 0


if __name__ == "__main__":
    sys.exit(main())
