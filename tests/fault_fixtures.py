"""Damaged inputs for the fault tests and bench/bench_faults.py, made with the real file formats.

`raw_database` writes a database the way a buggy builder (or another version) would: a valid
checksum over contents that break the invariants, which only the loader's own check can catch.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from appliance import database as dbfile


def raw_database(path: str | Path, header: dict, arrays: dict[str, np.ndarray],
                 version: int = dbfile.FORMAT_VERSION) -> Path:
    """Write `arrays` and `header` in the .dbx layout with a valid checksum, skipping every check."""
    table, offset, blobs = {}, 0, []
    for name, array in arrays.items():
        array = np.ascontiguousarray(array)
        table[name] = {"dtype": array.dtype.str, "shape": list(array.shape), "offset": offset}
        blob = array.tobytes() + b"\0" * dbfile._pad(array.nbytes)
        blobs.append(blob)
        offset += len(blob)
    full = dict(header, format=dbfile.FORMAT_NAME, version=version, arrays=table)
    head = json.dumps(full, separators=(",", ":")).encode()
    head += b" " * dbfile._pad(dbfile._PREAMBLE.size + len(head))
    body = dbfile._PREAMBLE.pack(dbfile.MAGIC, version, len(head)) + head + b"".join(blobs)
    Path(path).write_bytes(body + dbfile.TRAILER_TAG + hashlib.sha256(body).digest())
    return Path(path)


def altered_database(source: str | Path, path: str | Path, *, header: dict | None = None,
                     **arrays: np.ndarray) -> Path:
    """A copy of `source` with some header keys or arrays replaced, checksum made valid again."""
    db = dbfile.load_database(source)
    base = {k: v for k, v in db.header.items() if k not in ("format", "version", "arrays")}
    contents = {name: np.array(a) for name, a in db.arrays.items()}
    contents.update(arrays)
    return raw_database(path, {**base, **(header or {})}, contents)


def old_format_database(source: str | Path, path: str | Path) -> Path:
    """`source` as format version 1 wrote it: the same song, without the engine's stored arrays."""
    db = dbfile.load_database(source)
    base = {k: v for k, v in db.header.items() if k not in ("format", "version", "arrays")}
    return raw_database(path, base, {name: np.array(db.arrays[name]) for name in dbfile.SCHEMA}, version=1)


def flipped_dtype_database(source: str | Path, path: str | Path) -> Path:
    """One flipped bit in the header: ``"<f4"`` read as ``",f4"`` (0x3c -> 0x2c)."""
    data = Path(source).read_bytes()
    at = data.index(b'"<f4"') + 1
    Path(path).write_bytes(data[:at] + bytes([data[at] ^ 0x10]) + data[at + 1:])
    return Path(path)


def wrong_contents_database(source: str | Path, path: str | Path) -> Path:
    """Valid checksum, broken contents: transitions pointing past the last candidate."""
    db = dbfile.load_database(source)
    target = np.array(db.trans_target) + db.num_candidates
    return altered_database(source, path, trans_target=target.astype("<i4"))


def song_database(source: str | Path, path: str | Path, song_file: str | Path) -> Path:
    """A copy of `source` whose header names `song_file`'s SHA-256 (a real pair of db and song)."""
    db = dbfile.load_database(source)
    song = dict(db.header["song"], sha256=dbfile.file_sha256(song_file))
    return altered_database(source, path, header={"song": song})


def write_wav(path: str | Path, seconds: float = 1.0, rate: int = 8000) -> Path:
    """A short quiet tone as a WAV file (a song file that exists)."""
    import wave

    t = np.arange(int(seconds * rate)) / rate
    samples = (1000 * np.sin(2 * np.pi * 220 * t)).astype("<i2")
    with wave.open(str(path), "wb") as out:
        out.setnchannels(1)
        out.setsampwidth(2)
        out.setframerate(rate)
        out.writeframes(samples.tobytes())
    return Path(path)
