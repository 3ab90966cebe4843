"""Where benchmarks find the shared data: ``$DANCEBOX_DATA`` or ``../shared/data`` beside the repo."""

from __future__ import annotations

import os
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))


def data_dir() -> Path:
    return Path(os.environ.get("DANCEBOX_DATA") or REPO.parent / "shared" / "data").resolve()


# Passages of the shared library a simulated visitor's hand follows: calm salsa steps, energetic
# modern dance (file under the data folder, start s, end s). The engine and dance benches share them.
CALM = [("mocap/cmu_60_61_salsa/60_15_scaled.bvh", 20.0, 34.0), ("mocap/cmu_60_61_salsa/60_14_scaled.bvh", 8.0, 14.0)]
ENERGETIC = [("mocap/cmu_005_modern_dance/005_06.bvh", 0.0, 7.3), ("mocap/cmu_005_modern_dance/005_19.bvh", 0.0, 7.1),
             ("mocap/cmu_005_modern_dance/005_08.bvh", 0.0, 6.0)]


def passage_specs(data: Path, pool: list[tuple[str, float, float]], seconds: float) -> list:
    """``ClipSpec``s cycling through ``pool``'s passages until they last ``seconds``."""
    from offline_tools.sensor_take import ClipSpec

    specs, total, i = [], 0.0, 0
    while total < seconds:
        path, a, b = pool[i % len(pool)]
        use = min(b - a, seconds - total)
        specs.append(ClipSpec(str(data / path), a, a + use))
        total += use
        i += 1
    return specs
