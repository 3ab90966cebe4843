"""Which screen the ``hdmi`` display uses, and a screen that is switched on after the box.

The kernel's DRM driver lists each output as ``/sys/class/drm/card<N>-<connector>/`` with a
``status`` (``connected``, ``disconnected``) and the ``modes`` the screen offers, preferred first.
A screen switched on after the box was not there when the display opened, so SDL found no
connected output and the daemon fell back to drawing nowhere: :class:`ScreenWatch` looks again
every few seconds and tells the daemon to open the display once a connector says ``connected``.
(With a forced mode on the kernel command line, ``video=HDMI-A-1:1280x720@60D``, the output is
on from boot and this never has to happen; install.sh sets it from ``[display]``.)
"""

from __future__ import annotations

import glob
import os
import re
from typing import Any

_VIDEO = re.compile(r"(?:^|\s)video=([A-Za-z0-9-]+):(\S+)")


def connectors(sys_root: str = "/sys") -> list[dict[str, Any]]:
    """Every DRM output: ``{"card", "connector", "connected", "modes"}``, sorted by name."""
    out = []
    for path in sorted(glob.glob(os.path.join(sys_root, "class/drm/card*-*"))):
        card, _, name = os.path.basename(path).partition("-")
        status = _read(os.path.join(path, "status"))
        if status is None:
            continue
        modes = (_read(os.path.join(path, "modes")) or "").split()
        out.append({"card": card, "connector": name, "connected": status.strip() == "connected", "modes": modes})
    return out


def forced_modes(cmdline: str) -> dict[str, str]:
    """``video=CONNECTOR:MODE`` parameters of a kernel command line: connector -> mode."""
    return {m.group(1): m.group(2) for m in _VIDEO.finditer(cmdline)}


def _read(path: str) -> str | None:
    try:
        with open(path) as handle:
            return handle.read()
    except OSError:
        return None


class ScreenWatch:
    """Knows the outputs; says when a screen has appeared.

    Parameters
    ----------
    sys_root, proc_root : str
        ``/sys`` and ``/proc`` (tests give folders shaped like them).
    """

    CHECK_EVERY_S = 3.0

    def __init__(self, sys_root: str = "/sys", proc_root: str = "/proc"):
        self.sys_root, self.proc_root = sys_root, proc_root
        self.wanted = ""
        self._next_check = 0.0

    def configure(self, section: dict[str, Any]) -> None:
        self.wanted = str(section.get("connector", "") or "")

    def connected(self) -> list[dict[str, Any]]:
        return [c for c in connectors(self.sys_root) if c["connected"]]

    def appeared(self, now: float) -> bool:
        """At most every few seconds: is a screen (the configured connector, else any) connected?"""
        if now < self._next_check:
            return False
        self._next_check = now + self.CHECK_EVERY_S
        return any(not self.wanted or c["connector"] == self.wanted for c in self.connected())

    def status(self, display=None) -> dict[str, Any]:
        """Connector and mode in use: the display's own size when open on a screen."""
        forced = forced_modes(_read(os.path.join(self.proc_root, "cmdline")) or "")
        live = self.connected()
        chosen = next((c for c in live if c["connector"] == self.wanted), live[0] if live else None)
        name = chosen["connector"] if chosen else (self.wanted or None)
        drawing = display is not None and getattr(display, "kind", "") == "hdmi"
        mode = f"{display.width}x{display.height}" if drawing else None
        if mode is None and chosen and name in forced:
            mode = forced[name]
        elif mode is None and chosen and chosen["modes"]:
            mode = chosen["modes"][0]
        return {"connector": name, "connected": chosen is not None, "mode": mode,
                "forced": forced.get(name) if name else None,
                "outputs": {f"{c['card']}-{c['connector']}": c["connected"] for c in connectors(self.sys_root)}}

    def close(self) -> None:
        pass
