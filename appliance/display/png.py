"""PNG writing with zlib and struct alone (the box has no PIL)."""

from __future__ import annotations

import os
import struct
import zlib

import numpy as np

from ..errors import DisplayError

_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_FILTER_UP = 2


def encode_png(image: np.ndarray, compression: int = 6) -> bytes:
    """Encode an RGB image as PNG bytes.

    Parameters
    ----------
    image : np.ndarray [shape=(H, W, 3), dtype=uint8]
    compression : int
        zlib level 0-9; 6 is a good size/speed balance for rendered frames.

    Returns
    -------
    bytes
        A complete PNG file (8-bit RGB, every row filtered with "Up").
    """
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise DisplayError(f"PNG: expected an (H, W, 3) uint8 image, got {image.shape} {image.dtype}")
    height, width = image.shape[:2]
    if height == 0 or width == 0:
        raise DisplayError(f"PNG: image of size {width}x{height} is empty")
    # "Up" filter: rows minus the row above (mod 256). Rendered frames are mostly smooth
    # vertically, so this shrinks files several-fold for the cost of one numpy subtraction.
    rows = image.reshape(height, width * 3)
    filtered = np.empty((height, width * 3 + 1), dtype=np.uint8)
    filtered[:, 0] = _FILTER_UP
    filtered[0, 1:] = rows[0]
    np.subtract(rows[1:], rows[:-1], out=filtered[1:, 1:], dtype=np.uint8, casting="unsafe")
    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"".join(
        [
            _SIGNATURE,
            _chunk(b"IHDR", header),
            _chunk(b"IDAT", zlib.compress(filtered.tobytes(), compression)),
            _chunk(b"IEND", b""),
        ]
    )


def write_png(path: str | os.PathLike, image: np.ndarray, compression: int = 6) -> None:
    """Write an RGB image to a PNG file, atomically (a reader never sees half a file).

    Parameters
    ----------
    path : str or PathLike
    image : np.ndarray [shape=(H, W, 3), dtype=uint8]
    compression : int
        zlib level 0-9.
    """
    data = encode_png(image, compression)
    path = os.fspath(path)
    partial = f"{path}.partial"
    try:
        with open(partial, "wb") as out:
            out.write(data)
        os.replace(partial, path)
    except OSError as exc:
        raise DisplayError(f"PNG: cannot write {path}: {exc.strerror or exc}") from exc


def _chunk(kind: bytes, payload: bytes) -> bytes:
    crc = zlib.crc32(kind + payload) & 0xFFFFFFFF
    return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", crc)
