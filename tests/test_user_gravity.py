"""A visitor who stops dancing reads calm at once, whichever way the remote ends up pointing."""

from __future__ import annotations

import numpy as np

from appliance.engine import EngineSettings
from appliance.engine.user_intensity import UserIntensity


def _take(seconds: float = 6.0, stop_at: float = 4.0, rate: float = 100.0) -> np.ndarray:
    """``(N, 4)`` samples: hard shaking pointing one way, then held still turned 90 degrees."""
    rng = np.random.default_rng(3)
    t = np.arange(int(seconds * rate)) / rate
    shaking = t < stop_at
    gravity = np.where(shaking[:, None], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0])
    accel = gravity + rng.normal(size=(len(t), 3)) * np.where(shaking, 1.0, 0.01)[:, None]
    accel[shaking] += [0.6, 0.0, 0.0]    # a dancing hand's mean reading is not gravity
    return np.column_stack([t, accel])


def test_a_visitor_who_stops_reads_calm_in_the_next_second_whichever_way_the_remote_points():
    samples = _take()
    user = UserIntensity(EngineSettings())
    user.push(samples[samples[:, 0] < 4.0])
    assert user.level(4.0, 1.0) > 0.9
    user.push(samples[samples[:, 0] >= 4.0])
    assert user.level(5.0, 1.0) < 0.1     # over the second after the hand stopped


def test_a_slowly_turning_hand_that_keeps_moving_is_not_read_as_still():
    # Shaking that never pauses keeps the slow gravity tracker: its level stays energetic.
    samples = _take(seconds=6.0, stop_at=10.0)
    user = UserIntensity(EngineSettings())
    user.push(samples)
    assert user.level(6.0, 1.0) > 0.9
