"""Does the dancer face the viewer? Mean absolute angle between its facing and the camera, per song x library.

For every shared song of at least ``--min-seconds`` (default 45 s: the full-length songs; the 30 s
GTZAN excerpts with ``--min-seconds 0``) and both shared libraries: build the song database with
the real builder, run the box's engine over the whole song on a virtual clock at 30 frames per
second (no visitor: the neutral intensity), and measure each frame's facing from the body
(:func:`appliance.engine.facing.facing_yaw`: the normal of the thigh and shoulder lines). Printed,
side by side for the engine without and with the facing steer (:mod:`appliance.engine.facing`):

* ``fixed``: mean |facing - camera| with the camera where it starts (in front, +Z);
* ``follow``: the same against the display's camera as it follows the dancer gently
  (:class:`~appliance.display.camera.CameraFollow`), which is what a viewer of the video sees;
* ``front%``: share of frames within 45 degrees of the camera (follow);

and PASS when ``follow`` is under 45 degrees on every pair (and ``fixed`` too, so that the steer,
not the camera, does the work).

Run: ``.venv/bin/python bench/bench_facing.py [--work DIR] [--min-seconds S] [--json]``
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from bench._data import data_dir  # noqa: E402

LIBRARIES = {"salsa43": "mocap/cmu_60_61_salsa", "modern100": "mocap/cmu_005_modern_dance"}
AUDIO = (".wav", ".flac", ".ogg", ".mp3")
TARGET_DEG = 45.0
FPS = 30.0


def songs(data: Path, min_seconds: float) -> list[Path]:
    import soundfile

    out = []
    for path in sorted((data / "music").rglob("*")):
        if path.suffix.lower() not in AUDIO:
            continue
        try:
            seconds = soundfile.info(str(path)).duration
        except Exception:  # noqa: BLE001 - an undecodable file is not a song to dance to here
            continue
        if seconds >= min_seconds:
            out.append(path)
    return out


def build(song: Path, library: Path, out: Path) -> bool:
    if out.exists():
        return True
    command = [str(Path(sys.executable).parent / "dancebox-build"), "db", "--music", str(song),
               "--library", str(library), "--out", str(out), "--json"]
    done = subprocess.run(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    if done.returncode != 0:  # e.g. a song end with no rhythm: retry with every candidate allowed
        done = subprocess.run(command + ["--threshold", "0"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                              text=True)
    if done.returncode != 0:
        print(f"  build failed for {song.name} x {library.name}: {done.stderr.strip().splitlines()[-1:]}",
              file=sys.stderr)
    return done.returncode == 0


def measure(db_path: Path, steer: bool) -> dict:
    from appliance.database import SongDatabase
    from appliance.engine import DanceEngine
    from appliance.display.camera import CameraFollow
    from appliance.engine.facing import facing_yaw, side_joints, wrap

    db = SongDatabase.load(db_path)
    engine = DanceEngine(db)
    engine.facing.enabled = engine.facing.enabled and steer
    left, right = side_joints(db.skeleton())
    duration = float(db.header["song"].get("duration") or db.segments[-1, 1])
    camera = CameraFollow()
    fixed, follow = [], []
    for k in range(int(duration * FPS)):
        frame = engine.frame(k / FPS)
        facing = float(facing_yaw(frame.positions, left, right))
        azimuth = camera.update(facing, 1.0 / FPS)
        fixed.append(abs(float(wrap(facing))))
        follow.append(abs(float(wrap(facing - azimuth))))
    fixed_deg, follow_deg = np.degrees(fixed), np.degrees(follow)
    return {"fixed": float(fixed_deg.mean()), "follow": float(follow_deg.mean()),
            "front": float(np.mean(follow_deg < 45.0)), "turns": len(engine.facing.turns),
            "mean_turn_deg": float(np.degrees(np.abs(engine.facing.turns)).mean()) if engine.facing.turns else 0.0,
            "seconds": duration}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=Path("/tmp/dancebox-bench-facing"))
    parser.add_argument("--min-seconds", type=float, default=45.0)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    data = data_dir()
    args.work.mkdir(parents=True, exist_ok=True)
    rows = []
    for song in songs(data, args.min_seconds):
        for name, folder in LIBRARIES.items():
            db = args.work / f"{song.stem}__{name}.dbx"
            if not build(song, data / folder, db):
                rows.append({"song": song.name, "library": name, "error": "build failed"})
                continue
            before, after = measure(db, steer=False), measure(db, steer=True)
            row = {"song": song.name, "library": name, "seconds": round(after["seconds"], 1),
                   "fixed_before": round(before["fixed"], 1), "follow_before": round(before["follow"], 1),
                   "fixed": round(after["fixed"], 1), "follow": round(after["follow"], 1),
                   "front_share": round(after["front"], 3), "turns": after["turns"],
                   "mean_turn_deg": round(after["mean_turn_deg"], 1)}
            rows.append(row)
            if not args.json:
                print(f"{song.name[:44]:44s} {name:9s} {row['seconds']:6.1f} s  without steer: fixed "
                      f"{row['fixed_before']:5.1f} follow {row['follow_before']:5.1f}  |  with: fixed {row['fixed']:5.1f} "
                      f"follow {row['follow']:5.1f} deg, {100 * row['front_share']:4.0f}% within 45, "
                      f"{row['turns']} turns of {row['mean_turn_deg']:.0f} deg", flush=True)
    measured = [r for r in rows if "error" not in r]
    ok = bool(measured) and all(r["follow"] < TARGET_DEG and r["fixed"] < TARGET_DEG for r in measured)
    worst = max((r["follow"] for r in measured), default=math.nan)
    worst_fixed = max((r["fixed"] for r in measured), default=math.nan)
    if args.json:
        print(json.dumps({"rows": rows, "target_deg": TARGET_DEG, "ok": ok}))
    else:
        print(f"{'PASS' if ok else 'FAIL'}: worst pair {worst:.1f} deg from the following camera, "
              f"{worst_fixed:.1f} deg from the fixed one (target < {TARGET_DEG:g}) over {len(measured)} pairs"
              + (f", {len(rows) - len(measured)} not built" if len(rows) > len(measured) else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
