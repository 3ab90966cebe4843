"""The screen part: the display backend, its fallback when it fails, and PNG snapshots.

Without a screen the box still dances (sound, OSC, BVH): a backend that cannot start or that
fails while drawing is replaced by the null display, and the reason is shown in status. A
snapshot that cannot be written is a note, never a halt.
"""

from __future__ import annotations

import collections
import logging
import os
from typing import Any

from ..config import Config
from .base import Part, describe

log = logging.getLogger("dancebox.daemon")


class Screen(Part):
    """Draws a :class:`~appliance.display.Scene` per frame and keeps the latest snapshots."""

    name = "screen"
    sections = ("display",)

    def __init__(self) -> None:
        super().__init__()
        self.display = None
        self.snapshots: collections.deque[str] = collections.deque()
        self.snapshot_error: str | None = None
        self._opened_as: tuple | None = None
        self._section: dict[str, Any] = {}

    def configure(self, config: Config) -> list[str]:
        d = self._section = config.section("display")
        wanted = (d["backend"], d["width"], d["height"])
        if wanted != self._opened_as:
            self._open(*wanted)
        return []

    def _open(self, backend: str, width: int, height: int) -> None:
        from ..display import open_display

        self.close()
        self._opened_as = (backend, width, height)
        try:
            self.display = open_display(backend, width, height)
            self.clear_fault()
        except Exception as exc:
            # Without a screen the box still dances (OSC, BVH, sound); say so everywhere.
            self._fall_back(width, height, f"display {backend} unavailable, drawing nowhere: {describe(exc)}", exc)
        self.snapshots.clear()

    def _fall_back(self, width: int, height: int, message: str, exc: BaseException) -> None:
        from ..display.null import NullDisplay

        self.set_fault(message, exc)
        self.display = NullDisplay(width, height)

    def reopen(self) -> None:
        """Open the configured display again (a screen switched on after the box started)."""
        d = self._section
        self._open(d["backend"], d["width"], d["height"])

    def draw(self, scene) -> None:
        try:
            self.display.draw(scene)
        except Exception as exc:
            width, height = self.display.width, self.display.height
            self._close_display()
            self._fall_back(width, height, f"display failed, drawing nowhere from now on: {describe(exc)}", exc)
            return
        every = self._section.get("snapshot_every")
        folder = self._section.get("snapshot_dir")
        if folder and every and (self.display.frames_drawn - 1) % every == 0:
            self._snapshot(folder)

    def _snapshot(self, folder: str) -> None:
        from ..display import write_png

        path = os.path.join(folder, f"frame-{self.display.frames_drawn:07d}.png")
        try:
            os.makedirs(folder, exist_ok=True)
            write_png(path, self.display.snapshot())
        except Exception as exc:
            message = f"snapshot: {describe(exc)}"
            if message != self.snapshot_error:
                log.warning("%s", message)
            self.snapshot_error = message
            return
        self.snapshot_error = None
        self.snapshots.append(path)
        while len(self.snapshots) > self._section["snapshot_keep"]:
            try:
                os.unlink(self.snapshots.popleft())
            except OSError:
                pass

    def _close_display(self) -> None:
        if self.display is not None:
            try:
                self.display.close()
            except Exception as exc:  # a broken GL context may fail to close too
                log.warning("closing the display: %s", describe(exc))
        self.display = None

    def close(self) -> None:
        self._close_display()

    def status(self) -> dict[str, Any]:
        return {"display": self.display.kind if self.display is not None else None,
                "display_error": self.fault, "snapshot_error": self.snapshot_error}
