"""The control socket part: the server thread and its faults (a path that cannot be bound).

Requests are carried out by the daemon's loop; this part only opens the socket, hands the
waiting requests over and closes it. Without a socket the box dances on (the reason in status).
"""

from __future__ import annotations

from typing import Any, Callable

from ..config import Config
from .base import Part, describe


class ControlPort(Part):
    """Serves ``[control] socket`` with :class:`~appliance.control.ControlServer`."""

    name = "control"
    sections = ("control",)

    def __init__(self, status: Callable[[], dict]):
        super().__init__()
        self.server = None
        self._status = status
        self._opened_as: tuple | None = None

    def configure(self, config: Config) -> list[str]:
        from ..control import ControlServer

        c = config.section("control")
        wanted = (c["socket"], c["group"])
        if wanted == self._opened_as and (self.server is not None or not c["socket"]):
            return []
        self.close()
        self._opened_as = wanted
        self.clear_fault()
        if not c["socket"]:
            return []
        try:
            self.server = ControlServer(c["socket"], self._status, group=c["group"]).start()
        except Exception as exc:
            self.set_fault(f"no control socket: {describe(exc)}", exc)
            return [self.fault]
        return []

    def pending(self) -> list:
        return self.server.pending() if self.server is not None else []

    def close(self) -> None:
        if self.server is not None:
            server, self.server = self.server, None
            server.close()

    def status(self) -> dict[str, Any]:
        return {"control_error": self.fault}
