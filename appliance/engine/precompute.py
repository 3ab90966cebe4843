"""What the engine derives from a database's pool once, computed when the database is written.

Reading the pool's motion beats, speed limits, the joint weights of eq. 1 and every frame's facing
back out of a large pool takes seconds (forward kinematics of every frame, a least-squares fit):
about 3 s for a 90 s song on a workstation, several times that on a small box. None of it depends
on the engine's settings, so :func:`~appliance.database.write_database` stores it in the file
(:data:`~appliance.database.ENGINE_SCHEMA`) and the engine reads it back at start. What does depend on a setting (the
violent frames and speed caps for ``max_warp``) is computed from these arrays in milliseconds;
the rhythm misfit of every candidate (the time warp's walk over the beats, 0.1 s for a 90 s song)
is stored for the default settings and computed again by an engine set otherwise.

The arrays are listed in :mod:`appliance.database`.
"""

from __future__ import annotations

import numpy as np

from ..database import ENGINE_SCHEMA
from .settings import EngineSettings

RHYTHM_DEFAULTS = EngineSettings()   # the rhythm misfit is stored for the default settings


def engine_arrays(db) -> dict[str, np.ndarray]:
    """Compute every array of :data:`ENGINE_SCHEMA` from ``db``'s own arrays.

    Parameters
    ----------
    db : SongDatabase
        Loaded or in memory (the writer passes the arrays it is about to write); only the arrays
        of ``database.SCHEMA`` and the header's skeleton and fps are read.
    """
    from .engine import analyse_pool, candidate_peaks, unscaled_effort, warp_keyframes
    from .facing import FacingSteer
    from .foot_contact import FootLock
    from .selection import Selector

    beats, _, fastest, limit, select = analyse_pool(db)
    selector = Selector(db, RHYTHM_DEFAULTS)
    selector.set_motion_beats(warp_keyframes(db, beats, RHYTHM_DEFAULTS))
    fixed, weights = unscaled_effort(db)
    lock = FootLock.for_database(db, stored=False)
    steer = FacingSteer(db, lock.height, stored=False)
    facing = steer.pool_facing if steer.enabled else np.zeros(0, dtype=np.float32)
    return {
        "pool_motion_beats": np.asarray(beats, dtype=np.float64),
        "pool_fastest_step": np.asarray(fastest, dtype=np.float64),
        "pool_step_limits": np.array([limit, select], dtype=np.float64),
        "pool_fixed_effort": np.asarray(fixed, dtype=np.float64),
        "joint_weights": np.asarray(weights, dtype=np.float64),
        "pool_facing": np.asarray(facing, dtype=np.float32),
        "foot_lock_levels": np.array([lock.floor, lock.step_speed], dtype=np.float64),
        "cand_peak_step": np.asarray(candidate_peaks(db, fastest), dtype=np.float64),
        "cand_rhythm_misfit": np.asarray(selector.rhythm_misfit, dtype=np.float64),
    }


def engine_header() -> dict:
    """The header entry ``engine_arrays``: the settings ``cand_rhythm_misfit`` was computed for
    (an engine with other values of them computes it itself)."""
    from .engine import RHYTHM_SETTINGS

    return {"rhythm_settings": {name: getattr(RHYTHM_DEFAULTS, name) for name in RHYTHM_SETTINGS}}


def stored_arrays(db) -> dict[str, np.ndarray]:
    """The arrays of :data:`ENGINE_SCHEMA` as ``db`` stores them, or computed when it does not
    (a database assembled in memory rather than loaded)."""
    arrays = getattr(db, "arrays", {})
    if all(name in arrays for name in ENGINE_SCHEMA):
        return {name: arrays[name] for name in ENGINE_SCHEMA}
    return engine_arrays(db)
