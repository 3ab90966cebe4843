"""The 2D layer over the scene: status line, intensity meters, the halted message.

Everything is built as textured quads over the embedded font atlas (rectangles sample its solid
cell), in pixels from the top-left corner, so the whole layer is one vertex array and one draw.
"""

from __future__ import annotations

import math
import textwrap

import numpy as np

from . import font

FLOATS_PER_VERTEX = 8  # x, y, u, v, r, g, b, a

PANEL = (0.0, 0.0, 0.0, 0.55)
TEXT = (0.96, 0.96, 0.94, 1.0)
DIM_TEXT = (0.75, 0.77, 0.80, 1.0)
USER_METER = (0.98, 0.62, 0.22, 1.0)
MOTION_METER = (0.30, 0.80, 0.75, 1.0)
HALT_SHADE = (0.05, 0.0, 0.0, 0.62)
HALT_TITLE = (1.0, 0.35, 0.30, 1.0)


class OverlayBuilder:
    """Collects quads; `vertices()` gives np.ndarray [shape=(6 * quads, 8), dtype=float32]."""

    def __init__(self, atlas_shape: tuple[int, int]):
        self._atlas_h, self._atlas_w = atlas_shape
        top, left = font.cell_origin(font.SOLID_CODE)
        # The centre of the solid cell: nearest filtering anywhere near it gives full ink.
        self._solid_uv = ((left + 4) / self._atlas_w, (top + 5) / self._atlas_h)
        # Boxes and their colours are collected and turned into triangles in one pass at the end:
        # the status line changes every frame, and a numpy pass per piece cost more than drawing it.
        self._boxes: list[np.ndarray] = []
        self._colors: list[tuple] = []
        self._counts: list[int] = []

    def rect(self, x: float, y: float, w: float, h: float, color) -> None:
        """A filled rectangle, top-left at (x, y) pixels."""
        u, v = self._solid_uv
        self._add(np.array([[x, y, x + w, y + h, u, v, u, v]], dtype=np.float32), color)

    def text(self, text: str, x: float, y: float, scale: int, color) -> float:
        """Draw one line of text with its top-left at (x, y); return its width in pixels."""
        if not text:
            return 0.0
        codes = font.char_codes(text)
        boxes = np.empty((codes.size, 8), dtype=np.float32)
        boxes[:, 0] = x + np.arange(codes.size) * (font.ADVANCE * scale)
        boxes[:, 1] = y
        boxes[:, 2] = boxes[:, 0] + font.GLYPH_WIDTH * scale
        boxes[:, 3] = y + font.GLYPH_HEIGHT * scale
        boxes[:, 4:] = _glyph_uv(self._atlas_w, self._atlas_h)[codes - font.FIRST_CODE]
        self._add(boxes, color)
        return codes.size * font.ADVANCE * scale

    def vertices(self) -> np.ndarray:
        if not self._boxes:
            return np.zeros((0, FLOATS_PER_VERTEX), dtype=np.float32)
        colors = np.repeat(np.asarray(self._colors, dtype=np.float32), self._counts, axis=0)
        return _quads(np.concatenate(self._boxes), colors)

    def _add(self, boxes: np.ndarray, color) -> None:
        self._boxes.append(boxes)
        self._colors.append(tuple(color))
        self._counts.append(boxes.shape[0])


_glyph_uv_tables: dict[tuple[int, int], np.ndarray] = {}


def _glyph_uv(atlas_w: int, atlas_h: int) -> np.ndarray:
    """Atlas (u0, v0, u1, v1) of every glyph cell, np.ndarray [shape=(codes, 4), dtype=float32], made once per atlas."""
    table = _glyph_uv_tables.get((atlas_w, atlas_h))
    if table is None:
        cells = np.arange(font.SOLID_CODE - font.FIRST_CODE + 1)
        top = (cells // font.ATLAS_COLUMNS) * font.CELL_HEIGHT
        left = (cells % font.ATLAS_COLUMNS) * font.CELL_WIDTH
        table = np.stack([left / atlas_w, top / atlas_h, (left + font.GLYPH_WIDTH) / atlas_w,
                          (top + font.GLYPH_HEIGHT) / atlas_h], axis=1).astype(np.float32)
        _glyph_uv_tables[(atlas_w, atlas_h)] = table
    return table


def build_overlay(
    width: int,
    height: int,
    status: str,
    user_intensity: float,
    motion_intensity: float,
    halted: str | None,
    atlas_shape: tuple[int, int],
) -> np.ndarray:
    """Lay out the status strip, the two meters and the halted message for a frame size.

    Returns
    -------
    np.ndarray [shape=(N, 8), dtype=float32]
        Triangle vertices (pixel x, y, atlas u, v, rgba).
    """
    scale = max(1, round(height / 360))
    pad = 4 * scale
    line = font.LINE_HEIGHT * scale
    out = OverlayBuilder(atlas_shape)
    if status:
        out.rect(0, 0, width, line + 2 * pad, PANEL)
        out.text(_fit(status, width - 2 * pad, scale), pad, pad + scale, scale, TEXT)
    _meters(out, width, height, scale, user_intensity, motion_intensity)
    if halted:
        _halted(out, width, height, scale, halted)
    return out.vertices()


def _meters(out: OverlayBuilder, width, height, scale, user, motion) -> None:
    pad = 4 * scale
    label_w = 6 * font.ADVANCE * scale
    bar_w = max(40, int(width * 0.22))
    bar_h = 7 * scale
    rows = [("YOU", user, USER_METER), ("DANCE", motion, MOTION_METER)]
    box_h = len(rows) * (bar_h + pad) + pad
    top = height - box_h - 2 * pad
    out.rect(pad, top, label_w + bar_w + 3 * pad, box_h, PANEL)
    for row, (label, value, color) in enumerate(rows):
        y = top + pad + row * (bar_h + pad)
        out.text(label, 2 * pad, y - scale, scale, DIM_TEXT)
        x = 2 * pad + label_w
        value = float(value)
        fill = 0.0 if math.isnan(value) else min(max(value, 0.0), 1.0)   # NaN reads as empty
        out.rect(x, y, bar_w, bar_h, (1.0, 1.0, 1.0, 0.15))
        out.rect(x, y, bar_w * fill, bar_h, color)


def _halted(out: OverlayBuilder, width, height, scale, message: str) -> None:
    out.rect(0, 0, width, height, HALT_SHADE)
    title_scale = 3 * scale
    body_scale = max(1, round(1.5 * scale))
    columns = max(10, int(width * 0.84) // (font.ADVANCE * body_scale))
    lines = []
    for paragraph in message.splitlines() or [""]:
        lines += textwrap.wrap(paragraph, columns) or [""]
    lines = lines[:8]
    body_line = font.LINE_HEIGHT * body_scale
    title_h = font.LINE_HEIGHT * title_scale
    total = title_h + 2 * scale + len(lines) * body_line
    y = (height - total) / 2
    title = "HALTED"
    out.text(title, (width - len(title) * font.ADVANCE * title_scale) / 2, y, title_scale, HALT_TITLE)
    y += title_h + 2 * scale
    for text in lines:
        out.text(text, (width - len(text) * font.ADVANCE * body_scale) / 2, y, body_scale, TEXT)
        y += body_line


def _fit(text: str, width: float, scale: int) -> str:
    columns = max(1, int(width // (font.ADVANCE * scale)))
    return text if len(text) <= columns else text[: columns - 3] + "..."


# Which box column gives x, y, u, v at each of a quad's six triangle corners.
_CORNERS = np.array([[0, 1, 4, 5], [2, 1, 6, 5], [2, 3, 6, 7], [0, 1, 4, 5], [2, 3, 6, 7], [0, 3, 4, 7]])


def _quads(boxes: np.ndarray, colors) -> np.ndarray:
    """(N, 8) boxes (x0, y0, x1, y1, u0, v0, u1, v1) and RGBA colours ((N, 4) or one) -> (6N, 8) triangle vertices."""
    verts = np.empty((boxes.shape[0], 6, FLOATS_PER_VERTEX), dtype=np.float32)
    verts[:, :, :4] = boxes[:, _CORNERS]
    verts[:, :, 4:] = np.asarray(colors, dtype=np.float32).reshape(-1, 1, 4)
    return verts.reshape(-1, FLOATS_PER_VERTEX)
