"""The interface every display backend implements."""

from __future__ import annotations

import threading

import numpy as np

from ..errors import DisplayError
from .scene import Scene


class Display:
    """A place frames go: a screen, an offscreen buffer, or nowhere.

    Subclasses implement `_draw`, `_snapshot` and `_close`. A GL context belongs to the thread
    that opened the display, so every call is checked to come from that thread.

    Attributes
    ----------
    kind : str
        ``"hdmi"``, ``"window"``, ``"offscreen"`` or ``"none"``.
    width, height : int
        Size of the frames in pixels.
    frames_drawn : int
        Number of `draw` calls so far.
    """

    kind = "abstract"

    def __init__(self, width: int, height: int):
        if not (16 <= int(width) <= 8192 and 16 <= int(height) <= 8192):
            raise DisplayError(f"display size {width}x{height}: expected 16..8192 pixels per side")
        self.width = int(width)
        self.height = int(height)
        self.frames_drawn = 0
        self._thread = threading.get_ident()
        self._closed = False

    def draw(self, scene: Scene) -> None:
        """Draw one frame (and show it, on a screen)."""
        self._check_usable("draw")
        self._draw(scene.checked())
        self.frames_drawn += 1

    def advance(self, scene: Scene) -> None:
        """Move the camera and floor on as `draw` would, drawing nothing (see `Renderer.advance`).

        For a video drawn in pieces: a piece passes the frames before it through here. Backends
        without a camera do nothing.
        """
        self._check_usable("advance")
        self._advance(scene.checked())

    def snapshot(self) -> np.ndarray:
        """Return the last drawn frame as np.ndarray [shape=(height, width, 3), dtype=uint8]."""
        self._check_usable("snapshot")
        return self._snapshot()

    def finish(self) -> None:
        """Wait until every frame drawn so far is rendered (timing measurements); default: no-op."""

    def close(self) -> None:
        """Release the context and the device; a second call does nothing."""
        if self._closed:
            return
        self._closed = True
        self._close()

    def __enter__(self) -> "Display":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _check_usable(self, what: str) -> None:
        if self._closed:
            raise DisplayError(f"{self.kind} display: {what}() called after close()")
        if threading.get_ident() != self._thread:
            raise DisplayError(
                f"{self.kind} display: {what}() called from another thread; the GL context"
                " lives on the thread that opened the display"
            )

    def _draw(self, scene: Scene) -> None:
        raise NotImplementedError

    def _advance(self, scene: Scene) -> None:
        pass

    def _snapshot(self) -> np.ndarray:
        raise NotImplementedError

    def _close(self) -> None:
        pass
