"""What every part of the daemon has in common: a name, a fault of its own, and a boundary.

A part owns one job of the box (the song, the sensors, the screen, the outputs, the control
socket) and everything that can go wrong with it. The daemon's loop calls a part only through
:meth:`Part.guard`, so an exception of any type inside a part becomes that part's ``fault``
(logged once per distinct cause, shown in status) and the loop goes on: the whole daemon exits
only on SIGTERM or ``--duration``.
"""

from __future__ import annotations

import logging
from typing import Any, Callable, TypeVar

from ..config import Config

log = logging.getLogger("dancebox.daemon")

T = TypeVar("T")


class Part:
    """Base of the daemon's parts (Klipper's "printer objects", in small).

    Attributes
    ----------
    name : str
        The key of the part in the daemon's table and in log lines.
    sections : tuple of str
        The config sections the part reads; a reload that changes one of them reconfigures it.
    fault : str or None
        Why the part is degraded (None: working), shown by ``ctl status`` and on the screen.
    """

    name = "part"
    sections: tuple[str, ...] = ()

    def __init__(self) -> None:
        self.fault: str | None = None
        self._logged: str | None = None

    # ------------------------------------------------------------------ life
    def configure(self, config: Config) -> list[str]:
        """Take the part's sections of `config` (at start and when one of them changed).

        Returns
        -------
        list of str
            What could not be applied, for the ``ok: false`` of a ``ctl set`` or a reload.
        """
        return []

    def close(self) -> None:
        """Release what the part holds (devices, sockets, files); safe to call twice."""

    def status(self) -> dict[str, Any]:
        """A small dict merged into the daemon's status (the part's own keys only)."""
        return {}

    # ------------------------------------------------------------------ the boundary
    def guard(self, what: str, call: Callable[..., T], *args: Any, default: T = None, **kwargs: Any) -> T:
        """``call(*args, **kwargs)``; any exception becomes this part's fault and `default`."""
        try:
            return call(*args, **kwargs)
        except Exception as exc:  # the boundary: every type, not only DanceboxError
            self.set_fault(f"{what}: {describe(exc)}", exc)
            return default

    def set_fault(self, message: str, exc: BaseException | None = None, *, cause: str | None = None) -> None:
        """Enter the degraded state, logging once per `cause` (default the message), not per frame."""
        self.fault = message
        if (cause or message) != self._logged:
            self._logged = cause or message
            if exc is not None and not _expected(exc):
                log.error("%s: %s", self.name, message, exc_info=exc)
            else:
                log.error("%s: %s", self.name, message)

    def clear_fault(self) -> None:
        if self.fault is not None:
            log.info("%s: recovered (was: %s)", self.name, self.fault.splitlines()[0])
        self.fault = self._logged = None


def describe(exc: BaseException) -> str:
    """A product error's own message; anything else with its type, which names the bug."""
    if _expected(exc):
        return str(exc)
    return f"{type(exc).__name__}: {exc}"


def _expected(exc: BaseException) -> bool:
    from ..errors import DanceboxError

    return isinstance(exc, DanceboxError)
