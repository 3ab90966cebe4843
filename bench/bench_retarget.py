"""One database from a mixed library: the modern (100-joint) library alone against modern + salsa retargeted.

For each shared song of the engine bench (``bench_engine.SONGS``), two databases are built with the
real builder from the same music analysis: one from the 19 modern takes alone (2.5 minutes, the
CC_Base skeleton), one from the modern takes plus the 23 salsa takes retargeted onto that skeleton
(15 minutes). Each is danced with the engine bench's calm / energetic / calm Wii Remote take and
scored with ``dancebox-build eval``'s functions (:func:`offline_tools.evaluate.evaluate`). Printed:
candidates per music segment (target: mixed >= 5x modern alone), beat alignment against random
excerpts of the same library (target >= 2.5x), the intensity-change correlation (target >= 0.7), and
joint jumps against the library's 99.9th percentile per-frame step.

Then the warm build: the 91 s song (``bench_table1``'s cut) against ``bench_table1``'s 69-minute
library (the salsa skeleton), side by side without and with the modern takes retargeted into it,
with the library's analysis and the retargeting read from the cache (the song analysed before, on
its own line, as in ``bench_table1``'s "transition DB" column). Target: under 3 s.

Run: ``.venv/bin/python bench/bench_retarget.py [--quick] [--work DIR]``
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from bench._data import data_dir  # noqa: E402
from bench.bench_engine import BUILD_ARGS, SONGS, make_take, run_one  # noqa: E402
from bench.bench_table1 import LIBRARY_MINUTES, SONGS as TABLE1_SONGS, cut_song, repeated_library  # noqa: E402

TARGETS = {"candidates_ratio": 5.0, "alignment_ratio": 2.5, "correlation": 0.7, "warm_build_s": 3.0}


def libraries(data: Path):
    """(target family, modern clips, modern + salsa-retargeted clips, seconds to load and retarget)."""
    from offline_tools.library import load_library
    from offline_tools.retarget import onto_one_skeleton

    clock = time.perf_counter()
    library = load_library([data / "mocap"], jobs=2)
    mixed = onto_one_skeleton(library, "cc_base")
    seconds = time.perf_counter() - clock
    alone = [c for c in mixed.clips if c.family == mixed.family]
    return mixed.family, alone, mixed.clips, seconds


def score_song(name: str, data: Path, work: Path, family: str, sets: dict) -> list[dict]:
    from offline_tools.build import BuildSettings, build_from_analyses
    from offline_tools.candidates import CandidateSettings
    from offline_tools.music_analysis import analyse_music

    settings = BuildSettings()
    if "--threshold" in BUILD_ARGS.get(name, []):
        threshold = float(BUILD_ARGS[name][BUILD_ARGS[name].index("--threshold") + 1])
        settings = BuildSettings(candidates=CandidateSettings(threshold=threshold))
    music = analyse_music(data / SONGS[name])
    rows = []
    for label, clips in sets.items():
        db_path = work / f"{name}_{label}.dbx"
        result = build_from_analyses(music, clips, family, db_path, settings)
        seconds = min(90.0, float(result.segments[-1, 1]))
        take = make_take(data, seconds, work / f"take_{int(seconds)}s.jsonl")
        row = run_one(db_path, take, seconds)
        row.update(song=name, library=label, clips=len(clips),
                   library_minutes=sum(c.motion.duration for c in clips) / 60)
        rows.append(row)
    return rows


def warm_build(data: Path) -> list[dict]:
    """The 91 s song against ``bench_table1``'s 69-minute library, side by side with and without retargeting.

    Both onto the salsa skeleton (``bench_table1``'s): the salsa takes repeated to 69 minutes, and
    the salsa takes plus the modern ones retargeted onto them, repeated to 69 minutes. Everything
    but the song comes from the cache (one cold pass first fills it).
    """
    from offline_tools.build import BuildSettings, build_from_analyses
    from offline_tools.library import Library, load_library
    from offline_tools.music_analysis import analyse_music
    from offline_tools.retarget import onto_one_skeleton

    onto_one_skeleton(load_library([data / "mocap"], jobs=2), "daz")  # fills the cache when cold
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        song = cut_song(data / TABLE1_SONGS[91], 91.0, Path(tmp))
        clock = time.perf_counter()
        music = analyse_music(song)
        music_s = time.perf_counter() - clock
        for label, retargeted in (("salsa alone", False), ("salsa + modern retargeted", True)):
            clock = time.perf_counter()
            library = load_library([data / "mocap"], jobs=2)
            load_s = time.perf_counter() - clock
            if not retargeted:
                library = Library(clips=[c for c in library.clips if c.family.startswith("daz")])
            clock = time.perf_counter()
            mixed = onto_one_skeleton(library, "daz")
            clips = mixed.clips
            retarget_s = time.perf_counter() - clock
            clips = repeated_library(clips, LIBRARY_MINUTES)
            clock = time.perf_counter()
            result = build_from_analyses(music, clips, mixed.family, Path(tmp) / "91.dbx", BuildSettings())
            build_s = time.perf_counter() - clock
            rows.append({"library": label, "music_s": music_s, "library_s": load_s, "retarget_s": retarget_s,
                         "build_s": build_s, "total_s": load_s + retarget_s + build_s,
                         "minutes": sum(c.motion.duration for c in clips) / 60, "clips": len(clips),
                         "candidates_per_segment": result.summary["candidates_per_segment_mean"],
                         "stages": result.timings})
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", default="/tmp/dancebox-bench-retarget", help="databases and takes go here")
    parser.add_argument("--quick", action="store_true", help="the first song only, no warm build")
    args = parser.parse_args()
    data, work = data_dir(), Path(args.work)
    work.mkdir(parents=True, exist_ok=True)

    family, alone, mixed, seconds = libraries(data)
    print(f"library: {len(alone)} modern clips ({sum(c.motion.duration for c in alone) / 60:.1f} min) + "
          f"{len(mixed) - len(alone)} salsa clips retargeted onto {family} "
          f"({sum(c.motion.duration for c in mixed) / 60:.1f} min in all), loaded and retargeted in {seconds:.1f} s")
    rows = []
    for name in list(SONGS)[:1] if args.quick else SONGS:
        rows += score_song(name, data, work, family, {"modern alone": alone, "modern + salsa retargeted": mixed})

    print()
    print("| song | library | min | cand./segment | BAS | random | BAS ratio | r(dI_usr, dI_motion) | "
          "largest jump / lib p99.9 | frames over | foot skating / lib |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['song']} | {r['library']} | {r['library_minutes']:.1f} | {r['candidates_per_segment']:.0f} | "
              f"{r['beat_alignment']:.3f} | {r['baseline_random']:.3f} | {r['alignment_ratio']:.2f} | "
              f"{r['correlation_lag1']} | {r['joint_jump_ratio']:.2f} | {r['frames_over_library_p999']} | "
              f"{r['foot_skating_ratio']:.2f} |")
    print()
    for song in dict.fromkeys(r["song"] for r in rows):
        a, m = [r for r in rows if r["song"] == song]
        ratio = m["candidates_per_segment"] / a["candidates_per_segment"]
        verdict = {"candidates": ratio >= TARGETS["candidates_ratio"],
                   "BAS": m["alignment_ratio"] >= TARGETS["alignment_ratio"],
                   "r": (m["correlation_lag1"] or 0.0) >= TARGETS["correlation"]}
        print(f"{song}: candidates x{ratio:.1f} (target >= {TARGETS['candidates_ratio']:g}x); "
              f"BAS ratio {a['alignment_ratio']:.2f} -> {m['alignment_ratio']:.2f} (>= {TARGETS['alignment_ratio']}); "
              f"r {a['correlation_lag1']} -> {m['correlation_lag1']} (>= {TARGETS['correlation']}); "
              + ", ".join(f"{k} {'PASS' if v else 'FAIL'}" for k, v in verdict.items()))
    if not args.quick:
        print()
        print("warm build of the 91 s song against the 69-minute library (bench_table1's, the salsa skeleton), "
              "library analysis and retargeting from the cache:")
        print("| library | clips | min | library load | retargeting | database | total | cand./segment |")
        print("|---|---|---|---|---|---|---|---|")
        for w in warm_build(data):
            print(f"| {w['library']} | {w['clips']} | {w['minutes']:.1f} | {w['library_s']:.2f} s | "
                  f"{w['retarget_s']:.2f} s | {w['build_s']:.2f} s | {w['total_s']:.2f} s "
                  f"({'PASS' if w['total_s'] < TARGETS['warm_build_s'] else 'FAIL'} < {TARGETS['warm_build_s']:g} s) | "
                  f"{w['candidates_per_segment']:.0f} |")
        print(f"  (the song's analysis before it: {w['music_s']:.2f} s; database stages of the last row: "
              + ", ".join(f"{k} {v:.2f} s" for k, v in w["stages"].items()) + ")")
    return 0


if __name__ == "__main__":
    sys.exit(main())
