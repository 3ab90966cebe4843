"""The song database file: round trip, memory mapping, and refusal of damaged copies."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from appliance.database import SCHEMA, SongDatabase, load_database, write_database
from appliance.errors import DatabaseError


def tiny_database(path, candidates_per_segment=3, segments=2, joints=4, pool=40):
    rng = np.random.default_rng(0)
    c = candidates_per_segment * segments
    rotations = rng.normal(size=(pool, joints, 4))
    rotations /= np.linalg.norm(rotations, axis=-1, keepdims=True)
    arrays = {
        "parents": np.array([-1, 0, 1, 2]), "offsets": rng.normal(size=(joints, 3)),
        "end_site_parents": np.array([3]), "end_site_offsets": np.ones((1, 3)),
        "pool_rotations": rotations, "pool_root": rng.normal(size=(pool, 3)),
        "pool_weight_effort": rng.random(pool), "pool_keyframes": np.array([3, 10, 20]),
        "beats": np.arange(8) * 0.5, "beat_in_bar": np.tile([1, 2, 3, 4], 2),
        "segments": np.array([[0.0, 2.0], [2.0, 4.0]]), "segment_energy": np.array([0.2, 0.9]),
        "segment_cand_offsets": np.arange(segments + 1) * candidates_per_segment,
        "cand_clip": np.zeros(c), "cand_start": np.arange(c) * 5, "cand_frames": np.full(c, 5),
        "cand_scale": np.ones(c), "cand_score": rng.random(c), "cand_intensity": rng.random(c),
        "trans_offsets": np.concatenate([[0], np.cumsum([3, 3, 3, 0, 0, 0])]),
        "trans_target": np.array([3, 4, 5] * 3), "trans_cost": rng.random(9), "trans_fallback": np.zeros(9),
    }
    header = {
        "song": {"name": "tiny.wav", "sha256": "0" * 64, "duration": 4.0, "tempo": 120.0, "meter": 4},
        "skeleton": {"family": "test-4", "joint_names": ["a", "b", "c", "d"], "rotation_orders": ["ZXY"] * 4},
        "fps": 30.0, "clips": [{"name": "clip.bvh", "sha256": "1" * 64, "fps": 30.0}],
    }
    digest = write_database(path, header, arrays)
    return digest, arrays


def test_round_trip_memory_mapped(tmp_path):
    path = tmp_path / "song.dbx"
    digest, arrays = tiny_database(path)
    db = SongDatabase.load(path)
    assert db.sha256 == digest
    for name, (dtype, _) in SCHEMA.items():
        np.testing.assert_allclose(getattr(db, name), np.asarray(arrays[name]).astype(dtype), err_msg=name)
        assert getattr(db, name).dtype == np.dtype(dtype)
    assert not db.pool_rotations.flags.writeable  # read-only view of the mapped file
    targets, costs, fallback = db.transitions(1)
    assert list(targets) == [3, 4, 5]
    assert list(db.segment_candidates(1)) == [3, 4, 5]
    motion = db.skeleton(db.pool_rotations[:5], db.pool_root[:5])
    assert motion.world_positions().shape == (5, 4, 3)
    assert db.summary()["candidates_per_segment_mean"] == 3.0


def test_empty_arrays_round_trip(tmp_path):
    """A skeleton without End Sites and a last segment without transitions are normal."""
    path = tmp_path / "song.dbx"
    tiny_database(path)
    db = load_database(path)
    arrays = {name: np.asarray(getattr(db, name)) for name in SCHEMA}
    arrays["end_site_parents"] = np.zeros(0)
    arrays["end_site_offsets"] = np.zeros((0, 3))
    write_database(tmp_path / "bare.dbx", db.header, arrays)
    bare = load_database(tmp_path / "bare.dbx")
    assert bare.end_site_offsets.shape == (0, 3)
    np.testing.assert_array_equal(bare.pool_rotations, db.pool_rotations)


def test_truncated_copy_is_refused(tmp_path):
    path = tmp_path / "song.dbx"
    tiny_database(path)
    data = path.read_bytes()
    (tmp_path / "cut.dbx").write_bytes(data[: len(data) // 2])
    with pytest.raises(DatabaseError, match="truncated"):
        load_database(tmp_path / "cut.dbx")
    (tmp_path / "stub.dbx").write_bytes(data[:20])
    with pytest.raises(DatabaseError, match="too short"):
        load_database(tmp_path / "stub.dbx")


def test_flipped_byte_is_refused(tmp_path):
    path = tmp_path / "song.dbx"
    tiny_database(path)
    data = bytearray(path.read_bytes())
    data[-100] ^= 0x01
    path.write_bytes(bytes(data))
    with pytest.raises(DatabaseError, match="checksum mismatch"):
        load_database(path)


def test_other_files_and_versions_are_refused(tmp_path):
    path = tmp_path / "song.dbx"
    tiny_database(path)
    data = bytearray(path.read_bytes())
    other = tmp_path / "other.dbx"
    other.write_bytes(b"PK\x03\x04" + bytes(data[4:]))
    with pytest.raises(DatabaseError, match="not a dancebox song database"):
        load_database(other)
    data[8] = 99  # version field
    other.write_bytes(bytes(data))
    with pytest.raises(DatabaseError, match="format version 99"):
        load_database(other)
    with pytest.raises(DatabaseError, match="cannot open"):
        load_database(tmp_path / "missing.dbx")


def test_writer_refuses_inconsistent_arrays(tmp_path):
    path = tmp_path / "song.dbx"
    _, arrays = tiny_database(path)
    arrays["cand_start"] = arrays["cand_start"] + 1000
    header = json.loads(json.dumps({"song": {}, "skeleton": {"joint_names": list("abcd")}, "fps": 30, "clips": []}))
    with pytest.raises(DatabaseError, match="outside the frame pool"):
        write_database(tmp_path / "bad.dbx", header, arrays)
    assert not (tmp_path / "bad.dbx").exists()


def test_db_verify_command(tmp_path):
    path = tmp_path / "song.dbx"
    digest, _ = tiny_database(path)
    ok = subprocess.run([sys.executable, "-m", "appliance", "db", "verify", str(path), "--json"],
                        capture_output=True, text=True)
    assert ok.returncode == 0, ok.stderr
    assert json.loads(ok.stdout)["sha256"] == digest
    data = bytearray(path.read_bytes())
    data[200] ^= 0xFF
    path.write_bytes(bytes(data))
    bad = subprocess.run([sys.executable, "-m", "appliance", "db", "verify", str(path)],
                         capture_output=True, text=True)
    assert bad.returncode == 2
    assert "checksum mismatch" in bad.stderr and "Traceback" not in bad.stderr
