"""Where benchmarks find the shared data: ``$DANCEBOX_DATA`` or ``../shared/data`` beside the repo."""

from __future__ import annotations

import hashlib
import os
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))


def data_dir() -> Path:
    return Path(os.environ.get("DANCEBOX_DATA") or REPO.parent / "shared" / "data").resolve()


# Passages of the shared library a simulated visitor's hand follows: calm salsa steps, energetic
# modern dance (file under the data folder, start s, end s). The engine and dance benches share them.
# Each stays on its own side of the device prior's midpoint (STEP_G2) in every half second of the
# simulated right hand (passage_decades; tests/test_bench_passages.py holds them to it): a calm
# passage with a lively second in it, or an energetic one that starts or ends still, is no step of
# the visitor, and a response measured on it is the take's, not the engine's. Each span is its
# clip's longest such run. (The spans used before, 60_14 8-14 s, 005_19 0-7.1 s, 005_08 0-6 s and
# 005_06 0-7.3 s, held a lively second and 1-2 s still ends.)
CALM = [("mocap/cmu_60_61_salsa/60_15_scaled.bvh", 18.0, 29.5), ("mocap/cmu_60_61_salsa/60_14_scaled.bvh", 10.0, 15.5)]
ENERGETIC = [("mocap/cmu_005_modern_dance/005_06.bvh", 0.0, 6.0), ("mocap/cmu_005_modern_dance/005_19.bvh", 1.0, 6.0),
             ("mocap/cmu_005_modern_dance/005_08.bvh", 0.0, 4.5)]
# The geometric middle of the device prior's calm sway and energetic dancing (g^2, gravity-free).
STEP_G2 = 0.316
# Names cached takes, so a take made from other passages is never read back as this one.
PASSAGES_KEY = hashlib.sha1(repr((CALM, ENERGETIC)).encode()).hexdigest()[:8]


def passage_decades(data: Path, passage: tuple[str, float, float], rate: float = 100.0) -> np.ndarray:
    """Gravity-free energy ``(H,)`` of each half second of ``passage``'s right hand, in decades of g^2.

    Read as the engine reads a visitor: the simulated specific force through
    :class:`~appliance.engine.user_intensity.UserIntensity` (its gravity tracker and eq. 2's window).
    """
    from appliance.engine import EngineSettings, UserIntensity
    from offline_tools.sensor_take import ClipSpec, simulate_force

    path, a, b = passage
    g = simulate_force([ClipSpec(str(data / path), a, b)], "right_hand", rate)
    user = UserIntensity(EngineSettings())
    user.push(np.column_stack([np.arange(len(g)) / rate, g]))
    halves = np.arange(1, int(len(g) / rate / 0.5) + 1) * 0.5
    return np.log10([user.window(t, 0.5, 0.5) for t in halves])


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
