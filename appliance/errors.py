"""One small exception hierarchy for everything a user can feed the product.

Every message says what was expected, what arrived, where (file:line or config key) and, when it
can be guessed, the likely cause. Catch `DanceboxError` to catch them all.
"""

from __future__ import annotations


class DanceboxError(Exception):
    """Base of every error the product raises on bad input or a faulty device."""


class BvhError(DanceboxError):
    """A BVH file that cannot be read: names the file, the line and what was expected."""

    def __init__(self, message: str, path: str | None = None, line: int | None = None):
        where = ""
        if path is not None:
            where = f"{path}:{line}: " if line is not None else f"{path}: "
        super().__init__(where + message)
        self.path = path
        self.line = line


class DatabaseError(DanceboxError):
    """A song database that is missing, truncated, altered or of an unknown version."""


class SensorError(DanceboxError, OSError):
    """A sensor that cannot be opened, went away, or sends bytes that make no sense."""


class ConfigError(DanceboxError):
    """A configuration file or setting with wrong keys, types or ranges (all problems at once)."""

    def __init__(self, problems: list[str] | str, path: str | None = None):
        if isinstance(problems, str):
            problems = [problems]
        self.problems = list(problems)
        self.path = path
        head = f"{path}: " if path else ""
        if len(self.problems) == 1:
            text = head + self.problems[0]
        else:
            text = head + f"{len(self.problems)} problems:\n  " + "\n  ".join(self.problems)
        super().__init__(text)


class AudioError(DanceboxError):
    """A song that cannot be decoded or an audio device that cannot be opened."""


class DisplayError(DanceboxError):
    """A display backend that cannot be started (no GPU, no DRM device, no EGL)."""


class AnalysisError(DanceboxError):
    """Workstation analysis that cannot go on: silent audio, an empty library, no candidates..."""
