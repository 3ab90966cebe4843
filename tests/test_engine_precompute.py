"""The engine's pool analysis is stored with the database and read back at start, not recomputed."""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import pytest

from appliance.database import ENGINE_SCHEMA, SCHEMA, SongDatabase, load_database
from appliance.engine import DanceEngine, EngineSettings
from appliance.engine.precompute import engine_arrays
from appliance.errors import DatabaseError
from engine_fixtures import real_database
from fault_fixtures import old_format_database


@pytest.fixture(scope="module")
def salsa_path(tmp_path_factory, shared_data):
    files = sorted((shared_data / "mocap" / "cmu_60_61_salsa").glob("*.bvh"))[:3]
    return real_database(tmp_path_factory.mktemp("db") / "salsa.dbx", files, seconds=24.0, max_frames=2400)


def _in_memory(db: SongDatabase) -> SongDatabase:
    """The same database without its stored engine arrays (the engine has to compute them)."""
    return replace(db, arrays={name: db.arrays[name] for name in SCHEMA})


def test_the_stored_arrays_are_what_the_engine_would_compute(salsa_path):
    db = load_database(salsa_path)
    fresh = engine_arrays(_in_memory(db))
    assert set(fresh) == set(ENGINE_SCHEMA)
    for name, (dtype, _) in ENGINE_SCHEMA.items():
        np.testing.assert_array_equal(getattr(db, name), np.asarray(fresh[name]).astype(dtype), err_msg=name)
    assert len(db.pool_facing) == len(db.pool_rotations)   # the CMU skeleton has thighs and arms
    assert db.pool_step_limits[1] >= db.pool_step_limits[0] > 0.0
    assert np.all(np.diff(db.pool_motion_beats) > 0)


def test_engine_start_reads_the_stored_arrays_and_dances_as_if_it_had_computed_them(salsa_path):
    db = load_database(salsa_path)
    bare = _in_memory(db)
    cpu = time.thread_time()
    recomputing = DanceEngine(bare)
    recompute_s = time.thread_time() - cpu
    cpu = time.thread_time()
    engine = DanceEngine(db)
    start_s = time.thread_time() - cpu
    # The very arrays of the mapped file, not copies of a recomputation.
    assert np.shares_memory(engine._fastest, db.pool_fastest_step)
    assert np.shares_memory(engine.selector.joint_weights, db.joint_weights)
    assert engine.facing.pool_facing is db.pool_facing
    assert (engine.foot_lock.floor, engine.foot_lock.step_speed) == tuple(db.foot_lock_levels)
    assert np.shares_memory(engine.selector.rhythm_misfit, db.cand_rhythm_misfit)
    np.testing.assert_array_equal(engine.selector.rhythm_misfit, recomputing.selector.rhythm_misfit)
    assert start_s < 0.5 * recompute_s, (start_s, recompute_s)
    for k in range(240):
        a, b = engine.frame(k / 30.0), recomputing.frame(k / 30.0)
        np.testing.assert_array_equal(a.positions, b.positions)
    assert list(engine.decisions) == list(recomputing.decisions)


def test_an_old_format_database_is_refused_with_the_advice_to_rebuild_it(salsa_path, tmp_path):
    old = old_format_database(salsa_path, tmp_path / "old.dbx")
    for verify in (True, False):
        with pytest.raises(DatabaseError) as caught:
            load_database(old, verify=verify)
        message = str(caught.value)
        assert str(old) in message and "format version 1" in message
        assert "rebuild it with dancebox-build db" in message


def test_the_stored_rhythm_misfit_is_only_used_for_the_settings_it_was_computed_for(salsa_path):
    db = load_database(salsa_path)
    other = DanceEngine(db, EngineSettings(max_warp=0.1))
    assert not np.shares_memory(other.selector.rhythm_misfit, db.cand_rhythm_misfit)
    np.testing.assert_array_equal(other.selector.rhythm_misfit,
                                  DanceEngine(_in_memory(db), EngineSettings(max_warp=0.1)).selector.rhythm_misfit)
    other.update_settings(max_warp=EngineSettings().max_warp)   # back to what the database holds
    np.testing.assert_array_equal(other.selector.rhythm_misfit, db.cand_rhythm_misfit)
