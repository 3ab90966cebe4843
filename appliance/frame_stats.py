"""Frame timing of the daemon's loop: fps over the last second, frames over budget counted and
logged every ``BUDGET_LOG_EVERY_S`` (never hidden)."""

from __future__ import annotations

import logging
import time

log = logging.getLogger("dancebox.daemon")

BUDGET_LOG_EVERY_S = 10.0


class FrameStats:
    """Frame times: fps over the last second, frames over budget (counted and logged, never hidden)."""

    def __init__(self, fps: float):
        self.set_fps(fps)
        self.frames = 0
        self.over_budget = 0
        self.fps = 0.0
        self.worst_s = 0.0
        self._window_start = time.monotonic()
        self._window_frames = 0
        self._log_at = self._window_start + BUDGET_LOG_EVERY_S
        self._log_over = 0
        self._log_worst = 0.0

    def set_fps(self, fps: float) -> None:
        self.period = 1.0 / fps

    def record(self, work_s: float, now: float) -> None:
        self.frames += 1
        self._window_frames += 1
        self.worst_s = max(self.worst_s, work_s)
        if work_s > self.period:
            self.over_budget += 1
            self._log_over += 1
            self._log_worst = max(self._log_worst, work_s)
        if now - self._window_start >= 1.0:
            self.fps = self._window_frames / (now - self._window_start)
            self._window_start, self._window_frames = now, 0
        if now >= self._log_at:
            if self._log_over:
                log.warning("%d frames over the %.1f ms budget in the last %.0f s (worst %.1f ms, %d in all)",
                            self._log_over, 1e3 * self.period, BUDGET_LOG_EVERY_S, 1e3 * self._log_worst,
                            self.over_budget)
            self._log_at, self._log_over, self._log_worst = now + BUDGET_LOG_EVERY_S, 0, 0.0
