"""The loader trusts nothing in a file: the header is checked against the schema before use, the
checksum next, then the contents against the writer's invariants. Whatever a damaged or
mis-built database holds, the answer is a DatabaseError naming what, or a dance that runs."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from appliance.database import load_database
from appliance.engine import DanceEngine
from appliance.engine.settings import EngineSettings
from appliance.errors import DatabaseError

from engine_fixtures import synthetic_database
from fault_fixtures import altered_database, flipped_dtype_database, raw_database, wrong_contents_database


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    return synthetic_database(tmp_path_factory.mktemp("db") / "a.dbx")


def _mutations(db):
    """(label, arrays) pairs: each array shortened, emptied, zeroed, negated, given NaN or extremes."""
    for name, array in db.arrays.items():
        a = np.array(array)
        if len(a) > 1:
            yield f"{name} shorter", {name: a[:-1]}
        yield f"{name} empty", {name: a[:0]}
        if a.size:
            yield f"{name} zeros", {name: np.zeros_like(a)}
            b = a.copy()
            if a.dtype.kind == "f":
                b.flat[0] = np.nan
                yield f"{name} NaN", {name: b}
                yield f"{name} negated", {name: -a}
                yield f"{name} huge", {name: np.full_like(a, 1e30)}
            else:
                b.flat[-1] = np.iinfo(a.dtype).max
                yield f"{name} max", {name: b}
                if a.dtype.kind == "i":
                    c = a.copy()
                    c.flat[0] = -5
                    yield f"{name} negative", {name: c}


def test_wrong_contents_with_a_valid_checksum_are_refused_or_danced(source, tmp_path):
    db = load_database(source)
    refused = danced = 0
    for label, arrays in _mutations(db):
        path = altered_database(source, tmp_path / "m.dbx", **arrays)
        try:
            loaded = load_database(path)
        except DatabaseError as exc:
            assert str(path) in str(exc), label
            refused += 1
            continue
        engine = DanceEngine(loaded, EngineSettings(), seed=0)  # anything it raises fails the test
        for t in np.arange(0.0, 3.0, 0.1):
            engine.frame(t)
        danced += 1
    assert refused > 60 and danced > 10  # both branches are really taken


@pytest.mark.parametrize("change, why", [
    ({"skeleton": {"joint_names": ["a"]}}, "joint_names and parents differ"),
    ({"fps": 0}, "header fps"),
    ({"clips": []}, "names no clip"),
    ({"song": "x"}, "header song is str"),
    ({"skeleton": {"figure_height": "tall"}}, "figure_height"),
])
def test_a_header_that_lies_is_named(source, tmp_path, change, why):
    db = load_database(source)
    if "skeleton" in change:
        change = {"skeleton": {**db.header["skeleton"], **change["skeleton"]}}
    path = altered_database(source, tmp_path / "h.dbx", header=change)
    with pytest.raises(DatabaseError, match=why):
        load_database(path)


def _with_table(source, tmp_path, edit) -> str:
    """A copy whose header's array table was edited (checksum made valid again)."""
    data = bytearray(open(source, "rb").read())
    from appliance import database as dbfile
    import hashlib
    magic, version, length = dbfile._PREAMBLE.unpack_from(data, 0)
    header = json.loads(bytes(data[dbfile._PREAMBLE.size:dbfile._PREAMBLE.size + length]))
    edit(header["arrays"])
    text = json.dumps(header, separators=(",", ":")).encode()
    # Array offsets count from the header's end: a longer header takes more 64-byte blocks.
    grown = length + dbfile.ALIGN * -(-max(len(text) - length, 0) // dbfile.ALIGN)
    data[:dbfile._PREAMBLE.size + length] = (dbfile._PREAMBLE.pack(magic, version, grown) + text
                                             + b" " * (grown - len(text)))
    end = len(data) - 40
    data[end + 8:] = hashlib.sha256(bytes(data[:end])).digest()
    path = tmp_path / "t.dbx"
    path.write_bytes(bytes(data))
    return str(path)


@pytest.mark.parametrize("edit, why", [
    (lambda t: t["beats"].update(dtype="O"), "dtype 'O'"),
    (lambda t: t["beats"].update(dtype="(2,)f8,i4"), "dtype"),
    (lambda t: t["beats"].update(shape=[True]), "shape"),
    (lambda t: t["beats"].update(shape=[2**62]), "shape"),
    (lambda t: t["offsets"].update(shape=[4]), "1 dimensions, expected 2"),
    (lambda t: t["beats"].update(offset=3), "offset 3"),
    (lambda t: t["beats"].update(offset=t["parents"]["offset"]), "overlap"),
    (lambda t: t.update(parents="x"), "not an object"),
])
def test_the_array_table_is_checked_before_numpy_sees_it(source, tmp_path, edit, why):
    with pytest.raises(DatabaseError, match=why):
        load_database(_with_table(source, tmp_path, edit))


def test_nan_in_the_header_is_refused(tmp_path):
    path = tmp_path / "n.dbx"
    raw_database(path, {"song": {}, "skeleton": {}, "fps": 30, "clips": []}, {})
    path.write_bytes(path.read_bytes().replace(b'"fps":30', b'"fps":NaN', 1))
    with pytest.raises(DatabaseError, match="NaN is not a value"):
        load_database(path, verify=False)


def test_db_verify_names_a_flipped_bit_and_bad_contents(source, tmp_path):
    for make, why in ((flipped_dtype_database, "checksum mismatch"),
                      (wrong_contents_database, "a transition points to no candidate")):
        path = make(source, tmp_path / "bad.dbx")
        result = subprocess.run([sys.executable, "-m", "appliance", "db", "verify", str(path)],
                                capture_output=True, text=True, timeout=60)
        assert result.returncode == 2 and why in result.stderr and "Traceback" not in result.stderr
    path = flipped_dtype_database(source, tmp_path / "bad.dbx")
    with pytest.raises(DatabaseError, match="dtype ',f4'"):
        load_database(path, verify=False)  # without the checksum the schema still refuses it
