"""The engine dances exactly the recorded dance (tests/engine_reference.py): speed work on the frame
and decision paths must not change a single pose by more than 1e-9."""

from __future__ import annotations

import numpy as np
import pytest

from engine_reference import LIBRARIES, dance, decisions, load_reference, reference_database

TOLERANCE = 1e-9
ROUNDED = 1.01e-6   # the decision log rounds its numbers to 6 decimals
# A decision's cost sums float32 pool arrays; numpy sums them in SIMD lanes as wide as the CPU's
# (AVX2 or AVX-512), so another machine's cost may differ in its 8th significant digit.
COST_RELATIVE = 1e-7


@pytest.fixture(scope="module")
def record():
    return load_reference()


@pytest.fixture(scope="module")
def databases(tmp_path_factory, shared_data):
    built = {}
    for name, (folder, count, _) in LIBRARIES.items():
        if (folder, count) not in built:
            built[folder, count] = reference_database(shared_data, name, tmp_path_factory.mktemp("ref") / f"{name}.dbx")
    return {name: built[folder, count] for name, (folder, count, _) in LIBRARIES.items()}


@pytest.mark.parametrize("name", list(LIBRARIES))
def test_the_engine_dances_the_recorded_dance(name, record, databases):
    want, got = record[name], dance(databases[name], name)
    # The record exercises what the frame path does: displacement, held-back frames, facing turns.
    assert np.sum(want["scalars"][:, 0] != 1.0) > 100 and len(want["turns"]) >= 1
    np.testing.assert_array_equal(got["scalars"][:, 1:3], want["scalars"][:, 1:3])   # segment, candidate
    for key in ("root", "scalars", "rot_proj", "pos_proj", "full_rotations", "full_positions", "turns"):
        assert got[key].shape == want[key].shape, key
        np.testing.assert_allclose(got[key], want[key], rtol=0.0, atol=TOLERANCE, err_msg=key)
    assert int(got["governed"][0]) == int(want["governed"][0])
    for a, b in zip(decisions(got), decisions(want), strict=True):
        assert {k: v for k, v in a.items() if not isinstance(v, float)} == \
               {k: v for k, v in b.items() if not isinstance(v, float)}
        for key, value in b.items():
            if isinstance(value, float):
                assert abs(a[key] - value) <= ROUNDED + COST_RELATIVE * abs(value), (key, a, b)
