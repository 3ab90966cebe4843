"""The control socket part: the server thread, the requests it hands over, and their faults.

Requests are carried out on the daemon's loop, by the command table the daemon gives
:meth:`ControlPort.serve`; this part checks each against what a remote may ask (paths confined
to the state directory), and a request that throws is answered ``ok: false`` with the reason.
Without a socket (a path that cannot be bound) the box dances on, the reason in status.
"""

from __future__ import annotations

import logging
from typing import Any, Callable

from ..config import Config
from .base import Part, describe

log = logging.getLogger("dancebox.daemon")


class ControlPort(Part):
    """Serves ``[control] socket`` with :class:`~appliance.control.ControlServer`."""

    name = "control"
    sections = ("control",)

    def __init__(self, status: Callable[[], dict], state_dir: str):
        super().__init__()
        self.server = None
        self.state_dir = state_dir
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

    def serve(self, commands: dict[str, Callable[..., dict]]) -> None:
        """Answer every waiting request with `commands` (``set(key, value)``, ``load(path)``, ...)."""
        for request in self.pending():
            message = request.message
            try:
                reply = self._handle(message, commands)
            except Exception as exc:  # a request must never take the loop down
                log.exception("control request %r failed", message.get("cmd"))
                reply = {"ok": False, "error": describe(exc)}
            request.answer(reply)

    def _handle(self, message: dict, commands: dict[str, Callable[..., dict]]) -> dict:
        from ..control import remote_setting_problem

        cmd = message["cmd"]
        if cmd not in commands:
            return {"ok": False, "error": f"unknown command {cmd!r}"}
        if cmd == "set":
            if "key" not in message or "value" not in message:
                return {"ok": False, "error": "set needs a key and a value"}
            key = str(message["key"])
            refused = remote_setting_problem(key, message["value"], self.state_dir)
            return {"ok": False, "error": refused} if refused else commands["set"](key, message["value"])
        if cmd == "load":
            path = message.get("path", "")
            refused = remote_setting_problem("song.database", path, self.state_dir)
            return {"ok": False, "error": refused} if refused else commands["load"](str(path))
        return commands[cmd]()

    def close(self) -> None:
        if self.server is not None:
            server, self.server = self.server, None
            server.close()

    def status(self) -> dict[str, Any]:
        return {"control_error": self.fault}
