"""The floor under the dancer as a round mesh, with its lighting worked out per vertex in numpy.

A software rasterizer pays for every operation on every floor pixel, and the floor covers half
the screen; so what varies smoothly (the stage light falling off from the dancer, the fade into
the background, how large a pixel is on the floor, which sets the grid lines' antialiasing) is
computed at ~1000 vertices here and interpolated, leaving the pixel shader the grid lines and, in
the inner disk only, one shadow-map fetch.
"""

from __future__ import annotations

import numpy as np

# Ring radii in figure heights; the shadow map is sampled inside INNER_RINGS only.
RING_RADII = np.array([0.0, 0.12, 0.3, 0.5, 0.75, 1.05, 1.4, 1.8, 2.3, 2.9, 3.7, 4.7, 6.0, 7.5, 9.0])
INNER_RINGS = 7  # rings 0..6: radius up to 1.4 heights, where blob shadows fall
SEGMENTS = 24
LIGHT_RADIUS = 2.2  # figure heights over which the stage light falls to its rim level
LIGHT_RIM = 0.45
FOG_START, FOG_END = 2.3, 9.0
GRID_LINE_WIDTH = 0.012  # half width, as a share of the grid spacing


class FloorMesh:
    """Static topology and per-ring lighting; `vertices` places it for one frame."""

    def __init__(self):
        angles = np.linspace(0.0, 2.0 * np.pi, SEGMENTS, endpoint=False)
        self._unit = np.stack([np.cos(angles), np.sin(angles)], axis=1)  # (S, 2)
        r = np.repeat(RING_RADII, SEGMENTS)
        self._radius = r  # in figure heights, per vertex
        spot = 1.0 - (1.0 - LIGHT_RIM) * _smoothstep(0.0, LIGHT_RADIUS, r)
        fog = _smoothstep(FOG_START, FOG_END, r)
        self._lighting = np.stack([spot, fog, np.zeros_like(r)], axis=1).astype(np.float32)
        self.inner_indices = _ring_triangles(0, INNER_RINGS - 1)
        self.outer_indices = _ring_triangles(INNER_RINGS - 1, len(RING_RADII) - 1)
        self.vertex_count = r.size

    def vertices(self, center_x: float, center_z: float, floor_y: float, height: float,
                 eye: np.ndarray, pixel_angle: float, spacing: float) -> np.ndarray:
        """Per-vertex attributes for the shaders, np.ndarray [shape=(V, 9), dtype=float32].

        Columns: world position (3); "normal" = (pixel size on the floor, grid-line visibility,
        0); "colour" = (stage light, fog, 0).
        """
        ring = RING_RADII * height
        xz = ring[:, None, None] * self._unit[None]  # (R, S, 2)
        out = np.empty((self.vertex_count, 9), dtype=np.float32)
        out[:, 0] = xz[..., 0].ravel() + center_x
        out[:, 1] = floor_y
        out[:, 2] = xz[..., 1].ravel() + center_z
        to_eye = eye[None, :] - out[:, :3]
        distance = np.linalg.norm(to_eye, axis=1)
        grazing = np.maximum(np.abs(to_eye[:, 1]) / np.maximum(distance, 1e-9), 0.2)
        pixel = distance * pixel_angle / grazing
        out[:, 3] = pixel
        # Grid lines closer together than a few pixels would shimmer: fade them out.
        out[:, 4] = 1.0 - _smoothstep(0.08, 0.35, pixel / spacing)
        out[:, 5] = 0.0
        out[:, 6:] = self._lighting
        return out


def _ring_triangles(first: int, last: int) -> np.ndarray:
    """uint16 triangle indices joining rings first..last (inclusive)."""
    rings = np.arange(first, last)[:, None]
    seg = np.arange(SEGMENTS)[None, :]
    a = rings * SEGMENTS + seg
    b = rings * SEGMENTS + (seg + 1) % SEGMENTS
    c, d = a + SEGMENTS, b + SEGMENTS
    return np.stack([a, b, d, a, d, c], axis=-1).reshape(-1).astype(np.uint16)


def _smoothstep(edge0: float, edge1: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - edge0) / (edge1 - edge0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)
