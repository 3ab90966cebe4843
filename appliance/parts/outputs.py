"""The outputs part: BVH recordings of the live dance and OSC poses, both optional.

An output that cannot start or that fails while writing (a full disk, an unknown host) is
switched off with a clear line in status; the dance goes on. They follow the song: a new song
(another skeleton) reopens them.
"""

from __future__ import annotations

import logging
from typing import Any

from ..config import Config
from .base import Part, describe

log = logging.getLogger("dancebox.daemon")


class Outputs(Part):
    """The BVH recorder and the OSC sender (each None when off)."""

    name = "outputs"
    sections = ("outputs",)

    def __init__(self) -> None:
        super().__init__()
        self.bvh = None
        self.osc = None
        self._config: Config | None = None
        self._session = None

    def configure(self, config: Config) -> list[str]:
        self._config = config
        return self._open()

    def follow(self, session) -> None:
        """The song changed (None: halted): reopen on its skeleton."""
        self._session = session
        if self._config is not None:
            self._open()

    def _open(self) -> list[str]:
        from ..outputs import BvhRecorder, OscSender

        self.close()
        self.clear_fault()
        out, session = self._config.section("outputs"), self._session
        if session is None:
            return []
        try:
            if out["bvh_record"]:
                self.bvh = BvhRecorder(out["bvh_record"], session.db.skeleton(), self._config["display.fps"],
                                       seconds=out["bvh_seconds"], keep=out["bvh_keep"])
            if out["osc_host"]:
                from ..osc_formats import port_for

                # A preset's usual port (VMC: 39539) unless the config names one.
                port = port_for(out["osc_format"], out["osc_port"], "outputs.osc_port" in self._config.given)
                self.osc = OscSender(out["osc_host"], port, rate=out["osc_rate"], prefix=out["osc_prefix"],
                                     joint_names=session.joint_names, fmt=out["osc_format"],
                                     skeleton=session.db.skeleton(), figure_height=session.figure_height)
        except Exception as exc:
            # An optional output that cannot start is switched off with a clear line, not a halt.
            self.set_fault(f"output disabled: {describe(exc)}", exc)
            return [self.fault]
        return []

    def write(self, frame) -> None:
        if self.bvh is not None:
            try:
                self.bvh.add(frame.rotations, frame.root)
            except Exception as exc:
                self.set_fault(f"BVH recording stopped: {describe(exc)}", exc)
                self._close("bvh")
        if self.osc is not None:
            try:
                self.osc.send(frame)
            except Exception as exc:
                self.set_fault(f"OSC output stopped: {describe(exc)}", exc)
                self._close("osc")

    def _close(self, name: str) -> None:
        part = getattr(self, name)
        setattr(self, name, None)
        if part is not None:
            try:
                part.close()
            except Exception as exc:  # closing must reach every output
                log.warning("closing %s: %s", type(part).__name__, describe(exc))

    def close(self) -> None:
        self._close("bvh")
        self._close("osc")

    def status(self) -> dict[str, Any]:
        return {"outputs": [name for name in ("bvh", "osc") if getattr(self, name) is not None],
                "output_error": self.fault}
