"""Does the dancer face the viewer? Mean absolute angle between its facing and the camera, per song x library.

The pairs are those of ``bench_dance.py``: every shared full song of 90 s or more and every
annotated clip (30 s GTZAN, SIMAC), against both shared libraries (salsa, modern); the databases
are built the same way (human or silver beat annotations where the song has them) and in the same
work folder, so the two benches share them. For each pair the box's engine runs over the whole song
on a virtual clock at 30 frames per second (no visitor: the neutral intensity), and each frame's
facing is measured from the body (:func:`appliance.engine.facing.facing_yaw`: the normal of the
thigh and shoulder lines). One row per pair (a pair that cannot be built or run is a row saying
why), side by side for the engine without and with the facing steer (:mod:`appliance.engine.facing`):

* ``fixed``: mean |facing - camera| with the camera where it starts (in front, +Z);
* ``follow``: the same against the display's camera as it follows the dancer gently
  (:class:`~appliance.display.camera.CameraFollow`), which is what a viewer of the video sees;
* ``front%``: share of frames within 45 degrees of the camera (follow);
* ``jumps``: frames where some joint moves further than the library's own 99.9th percentile step
  (``evaluate.library_motion_stats``), without and with the steer: turning must not make pops;

and PASS when ``follow`` and ``fixed`` are under 45 degrees on every pair (``fixed`` too, so that
the steer, not the camera, does the work).

Run: ``.venv/bin/python bench/bench_facing.py [--work DIR] [--songs PATTERN ...] [--libraries salsa modern]
[--long | --clips] [--json]``. Minutes per long song; two runs on disjoint ``--songs`` share the cores.
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import math
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from bench_dance import LIBRARIES, LONG_S, analyse, build, find_songs  # noqa: E402

from bench._data import data_dir  # noqa: E402

TARGET_DEG = 45.0
FPS = 30.0


def measure(db, steer: bool, step_limit: float) -> dict:
    """The engine over the whole song at ``FPS``: facing against both cameras, joint jumps."""
    from appliance.display.camera import CameraFollow
    from appliance.engine import DanceEngine
    from appliance.engine.facing import facing_yaw, side_joints, wrap

    engine = DanceEngine(db)
    engine.facing.enabled = engine.facing.enabled and steer
    left, right = side_joints(db.skeleton())
    duration = float(db.header["song"].get("duration") or db.segments[-1, 1])
    camera = CameraFollow()
    fixed, follow, jumps = [], [], 0
    previous = None
    for k in range(int(duration * FPS)):
        frame = engine.frame(k / FPS)
        facing = float(facing_yaw(frame.positions, left, right))
        azimuth = camera.update(facing, 1.0 / FPS)
        fixed.append(abs(float(wrap(facing))))
        follow.append(abs(float(wrap(facing - azimuth))))
        if previous is not None and np.linalg.norm(frame.positions - previous, axis=1).max() > step_limit:
            jumps += 1
        previous = np.array(frame.positions)
    fixed_deg, follow_deg = np.degrees(fixed), np.degrees(follow)
    turns = engine.facing.turns
    return {"fixed": float(fixed_deg.mean()), "follow": float(follow_deg.mean()),
            "front": float(np.mean(follow_deg < 45.0)), "turns": len(turns), "jumps": jumps,
            "mean_turn_deg": float(np.degrees(np.abs(turns)).mean()) if turns else 0.0, "seconds": duration}


def measure_pair(song, library: str, work: Path, data: Path, music, baseline: bool = True) -> dict:
    from appliance.database import SongDatabase
    from offline_tools.evaluate import library_motion_stats

    out = work / f"{song.name}__{library}.dbx"
    build(music, data / LIBRARIES[library], out, rebuild=False)
    db = SongDatabase.load(out)
    # Per database, as eval does: the pool (the library's frames this song's candidates use) differs per song.
    step = library_motion_stats(db, FPS)["step_p999"]
    after = measure(db, True, step)
    before = measure(db, False, step) if baseline else {"fixed": math.nan, "follow": math.nan, "jumps": -1}
    return {"song": song.name, "library": library, "seconds": round(after["seconds"], 1),
            "fixed_before": round(before["fixed"], 1), "follow_before": round(before["follow"], 1),
            "fixed": round(after["fixed"], 1), "follow": round(after["follow"], 1),
            "front_share": round(after["front"], 3), "turns": after["turns"],
            "mean_turn_deg": round(after["mean_turn_deg"], 1),
            "jumps_before": before["jumps"], "jumps": after["jumps"]}


def _line(row: dict) -> str:
    head = f"{row['song'][:44]:44s} {row['library']:6s}"
    if "error" in row:
        return f"{head} {'':6s}  NOT MEASURED: {row['error']}"
    return (f"{head} {row['seconds']:6.1f} s  without steer: fixed {row['fixed_before']:5.1f} follow "
            f"{row['follow_before']:5.1f} jumps {row['jumps_before']:3d}  |  with: fixed {row['fixed']:5.1f} "
            f"follow {row['follow']:5.1f} deg, {100 * row['front_share']:4.0f}% within 45, jumps {row['jumps']:3d}, "
            f"{row['turns']} turns of {row['mean_turn_deg']:.0f} deg")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=Path("/tmp/dancebox-bench-dance"),
                        help="databases go here (the default is bench_dance.py's, so both share them)")
    parser.add_argument("--songs", nargs="*", help="shell patterns on song names (default: all)")
    parser.add_argument("--libraries", nargs="*", choices=sorted(LIBRARIES), default=sorted(LIBRARIES, reverse=True))
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--long", action="store_true", help="only the songs of 90 s or more")
    group.add_argument("--clips", action="store_true", help="only the annotated clips")
    parser.add_argument("--steer-only", action="store_true",
                        help="skip the engine without the steer (half the time; its columns print nan)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    data = data_dir()
    args.work.mkdir(parents=True, exist_ok=True)
    songs = find_songs(data)
    if args.songs:
        songs = [s for s in songs if any(fnmatch.fnmatch(s.name, p) for p in args.songs)]
    if args.long or args.clips:
        songs = [s for s in songs if (s.seconds >= LONG_S) == args.long]
    rows: list[dict] = []
    for song in songs:
        try:
            music = analyse(song)
        except Exception as exc:  # noqa: BLE001 - one bad song never stops the bench
            music, reason = None, f"cannot analyse: {type(exc).__name__}: {exc}"
        for library in args.libraries:
            try:
                if music is None:
                    raise RuntimeError(reason)
                row = measure_pair(song, library, args.work, data, music, baseline=not args.steer_only)
            except Exception as exc:  # noqa: BLE001 - the pair is listed, the rest goes on
                row = {"song": song.name, "library": library, "error": f"{type(exc).__name__}: {exc}"}
            rows.append(row)
            if not args.json:
                print(_line(row), flush=True)
    measured = [r for r in rows if "error" not in r]
    ok = bool(measured) and len(measured) == len(rows) and all(
        r["follow"] < TARGET_DEG and r["fixed"] < TARGET_DEG for r in measured)
    worst = max(measured, key=lambda r: max(r["follow"], r["fixed"]), default=None)
    if args.json:
        print(json.dumps({"rows": rows, "target_deg": TARGET_DEG, "ok": ok}))
    else:
        over = sum(max(r["follow"], r["fixed"]) >= TARGET_DEG for r in measured)
        worst_text = (f"worst {worst['song']} x {worst['library']}: follow {worst['follow']:.1f}, fixed "
                      f"{worst['fixed']:.1f} deg" if worst else "nothing measured")
        print(f"{'PASS' if ok else 'FAIL'}: {len(measured)} of {len(rows)} pairs measured, {over} at or over "
              f"{TARGET_DEG:g} deg; {worst_text}; jumps without / with the steer "
              f"{sum(max(r['jumps_before'], 0) for r in measured)} / {sum(r['jumps'] for r in measured)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
