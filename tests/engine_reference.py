"""A recorded dance to hold the engine's frame output to, so that speed work cannot change it.

Two real databases (two salsa takes, 43 joints; four modern dance takes, 100 joints) written with
the real writer at a steady tempo, danced for ``SECONDS`` at 60 fps with a seeded calm / energetic /
calm accelerometer take, with decisions at every beat (many switches, blends, displacement, planted
feet, facing turns and held-back frames) and, on the modern one, also at every bar (the default).
Per frame the record keeps the root, d, the candidate and segment, the meters and, to keep the
file small, eight fixed random projections of the rotations and of the joint positions (a change
of 1e-9 in any one number moves them by about that much); every ``FULL_EVERY``-th frame is kept
whole. The decision log is kept whole.

The databases' engine arrays are computed by the writer (appliance/engine/precompute.py), so a
change there that moves them, or a deliberate change of the dance, shows here too: check that it
is meant, then record again.

Record it again (only when the dance is *meant* to change, and say why in the commit)::

    PYTHONPATH=. DANCEBOX_DATA=../shared/data .venv/bin/python tests/engine_reference.py --write
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from engine_fixtures import real_database  # noqa: E402

REFERENCE = HERE / "data" / "engine_reference.npz"
SECONDS = 16.0
FPS = 60.0
FULL_EVERY = 160
PROJECTIONS = 8
LIBRARIES = {  # name: (library folder, files, settings)
    "salsa43_beat": ("cmu_60_61_salsa", 2, {"switch_at": "beat"}),
    "modern100_beat": ("cmu_005_modern_dance", 4, {"switch_at": "beat"}),
    "modern100_bar": ("cmu_005_modern_dance", 4, {}),
}
DECISION_KEYS = ("t", "kind", "how", "music_segment", "candidate", "start_frame", "I_usr", "dI_usr", "I_motion",
                 "target", "d", "cost")


def reference_database(data: Path, name: str, out: Path):
    """The database of library ``name`` (written to ``out``), loaded."""
    from appliance.database import SongDatabase

    folder, count, _ = LIBRARIES[name]
    files = sorted((data / "mocap" / folder).glob("*.bvh"))[:count]
    return SongDatabase.load(real_database(out, files, seconds=SECONDS, max_frames=1200, stride=20))


def take(seconds: float, rate: float = 100.0, seed: int = 0) -> np.ndarray:
    """Calm, energetic, calm accelerometer samples ``(N, 4)`` (t, ax, ay, az in g), seeded."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(seconds * rate)) / rate
    sigma = np.where((t > seconds / 3) & (t < 2 * seconds / 3), 1.0, 0.04)
    accel = np.array([0.0, 1.0, 0.0]) + rng.normal(size=(len(t), 3)) * sigma[:, None]
    return np.column_stack([t, accel])


def projections(joints: int) -> tuple[np.ndarray, np.ndarray]:
    """Fixed random matrices ``(J * 4, P)`` and ``(J * 3, P)`` the per-frame record is projected on."""
    rng = np.random.default_rng(1234 + joints)
    return rng.normal(size=(joints * 4, PROJECTIONS)), rng.normal(size=(joints * 3, PROJECTIONS))


def dance(db, name: str) -> dict[str, np.ndarray]:
    """Run the engine on ``db`` as the reference does: the record's arrays (see the module doc)."""
    from appliance.engine import DanceEngine, EngineSettings

    engine = DanceEngine(db, settings=EngineSettings(**LIBRARIES[name][2]), seed=0)
    samples = take(SECONDS)
    joints = len(db.parents)
    rot_p, pos_p = projections(joints)
    count = int(SECONDS * FPS)
    out = {key: [] for key in ("root", "scalars", "rot_proj", "pos_proj", "full_rotations", "full_positions")}
    fed = 0
    for k in range(count):
        t = k / FPS
        upto = int(np.searchsorted(samples[:, 0], t, side="right"))
        engine.push_samples(samples[fed:upto])
        fed = upto
        f = engine.frame(t)
        out["root"].append(f.root)
        out["scalars"].append([f.d, f.segment, f.candidate, f.user_intensity, f.motion_intensity])
        out["rot_proj"].append(f.rotations.ravel() @ rot_p)
        out["pos_proj"].append(f.positions.ravel() @ pos_p)
        if k % FULL_EVERY == 0:
            out["full_rotations"].append(f.rotations)
            out["full_positions"].append(f.positions)
    arrays = {key: np.asarray(value, dtype=np.float64) for key, value in out.items()}
    log = [{key: d[key] for key in DECISION_KEYS} for d in engine.decisions]
    arrays["decisions"] = np.frombuffer(json.dumps(log).encode(), dtype=np.uint8)
    arrays["governed"] = np.array([engine.governed_frames])
    arrays["turns"] = np.asarray(engine.facing.turns, dtype=np.float64)
    return arrays


def load_reference() -> dict[str, dict[str, np.ndarray]]:
    """The recorded arrays per library name."""
    with np.load(REFERENCE, allow_pickle=False) as stored:
        record: dict[str, dict[str, np.ndarray]] = {}
        for key in stored.files:
            name, field = key.split("/", 1)
            record.setdefault(name, {})[field] = stored[key]
    return record


def decisions(arrays: dict[str, np.ndarray]) -> list[dict]:
    return json.loads(arrays["decisions"].tobytes().decode())


def main() -> int:
    import os
    import tempfile

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--write", action="store_true", help=f"write {REFERENCE.name}")
    args = parser.parse_args()
    data = Path(os.environ.get("DANCEBOX_DATA") or HERE.parent.parent / "shared" / "data")
    record, databases = {}, {}
    with tempfile.TemporaryDirectory() as work:
        for name, (folder, count, _) in LIBRARIES.items():
            if (folder, count) not in databases:
                databases[folder, count] = reference_database(data, name, Path(work) / f"{name}.dbx")
            arrays = dance(databases[folder, count], name)
            scalars = arrays["scalars"]
            print(f"{name}: {len(scalars)} frames, {len(decisions(arrays))} decisions, governed {int(arrays['governed'][0])}, "
                  f"d != 1 in {int(np.sum(scalars[:, 0] != 1.0))} frames, {len(arrays['turns'])} facing turns")
            record.update({f"{name}/{key}": value for key, value in arrays.items()})
    if args.write:
        np.savez_compressed(REFERENCE, **record)
        print(f"wrote {REFERENCE} ({REFERENCE.stat().st_size} bytes)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
