"""Shared by the display tests: a hand-built stick figure and pixel masks."""

from __future__ import annotations

import struct
import zlib

import numpy as np

# A T-pose 170 units tall facing +Z (towards the default camera), arms along X.
TPOSE_NAMES = (
    "Hips", "Spine", "Chest", "Neck", "Head",
    "LeftArm", "LeftForeArm", "LeftHand", "RightArm", "RightForeArm", "RightHand",
    "LeftUpLeg", "LeftLeg", "LeftFoot", "RightUpLeg", "RightLeg", "RightFoot",
)
TPOSE_PARENTS = np.array([-1, 0, 1, 2, 3, 2, 5, 6, 2, 8, 9, 0, 11, 12, 0, 14, 15])
TPOSE_HEIGHT = 170.0


def tpose(left_arm_x: float = 72.0) -> np.ndarray:
    """(17, 3) joint positions; ``left_arm_x`` is where the left hand reaches along X."""
    elbow = 18.0 + (left_arm_x - 18.0) / 2
    return np.array(
        [[0, 95, 0], [0, 115, 0], [0, 135, 0], [0, 150, 0], [0, 160, 0],
         [18, 142, 0], [elbow, 142, 0], [left_arm_x, 142, 0],
         [-18, 142, 0], [-45, 142, 0], [-72, 142, 0],
         [10, 92, 0], [10, 50, 0], [10, 8, 0], [-10, 92, 0], [-10, 50, 0], [-10, 8, 0]],
        dtype=np.float32,
    )


def figure_mask(image: np.ndarray) -> np.ndarray:
    """(H, W) bool: saturated pixels, i.e. the dancer (floor, sky and text are near grey)."""
    rgb = image.astype(np.int16)
    return (rgb.max(axis=2) - rgb.min(axis=2)) > 60


def decode_png(data: bytes) -> np.ndarray:
    """Decode an 8-bit RGB PNG (filters None, Sub, Up) with zlib: (H, W, 3) uint8."""
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    pos, chunks = 8, {}
    while pos < len(data):
        (length,) = struct.unpack(">I", data[pos:pos + 4])
        kind = data[pos + 4:pos + 8]
        payload = data[pos + 8:pos + 8 + length]
        (crc,) = struct.unpack(">I", data[pos + 8 + length:pos + 12 + length])
        assert crc == zlib.crc32(kind + payload) & 0xFFFFFFFF, f"bad CRC on {kind}"
        chunks[kind] = chunks.get(kind, b"") + payload
        pos += 12 + length
    width, height, depth, color, _, _, _ = struct.unpack(">IIBBBBB", chunks[b"IHDR"])
    assert (depth, color) == (8, 2)
    raw = np.frombuffer(zlib.decompress(chunks[b"IDAT"]), dtype=np.uint8).reshape(height, width * 3 + 1)
    out = np.zeros((height, width * 3), dtype=np.uint8)
    for y in range(height):
        kind, row = raw[y, 0], raw[y, 1:]
        if kind == 0:
            out[y] = row
        elif kind == 1:
            line = row.copy()
            for x in range(3, line.size):
                line[x] = (int(line[x]) + int(line[x - 3])) & 0xFF
            out[y] = line
        elif kind == 2:
            out[y] = row + (out[y - 1] if y else 0)
        else:
            raise AssertionError(f"filter {kind} not expected from our writer")
    return out.reshape(height, width, 3)
