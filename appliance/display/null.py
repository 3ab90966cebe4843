"""The ``none`` display: frames go nowhere (boxes without a screen, most tests)."""

from __future__ import annotations

import numpy as np

from .base import Display
from .scene import Scene


class NullDisplay(Display):
    """Accepts frames and draws nothing; `snapshot` gives a black frame of the configured size."""

    kind = "none"

    def __init__(self, width: int = 1280, height: int = 720):
        super().__init__(width, height)
        self.last_scene: Scene | None = None

    def _draw(self, scene: Scene) -> None:
        # Kept so a test or the control socket can see what would have been shown.
        self.last_scene = scene

    def _snapshot(self) -> np.ndarray:
        return np.zeros((self.height, self.width, 3), dtype=np.uint8)
