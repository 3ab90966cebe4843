"""The ``window`` display: a desktop window (X11 or Wayland) through SDL2, for development."""

from __future__ import annotations

import os

from ..errors import DisplayError
from ._sdl import SdlGlDisplay


class WindowDisplay(SdlGlDisplay):
    """A resizable-free desktop window showing the dancer; closing it sets `quit_requested`.

    Parameters
    ----------
    width, height : int
    title : str
    fullscreen : bool
    camera_azimuth : float
    """

    kind = "window"

    def __init__(self, width: int = 1280, height: int = 720, title: str = "dancebox",
                 fullscreen: bool = False, camera_azimuth: float = 0.0):
        # Named explicitly: left to choose, SDL falls back to its own "offscreen" or "dummy"
        # drivers and would report success with nothing on screen.
        drivers = [name for name, variable in (("wayland", "WAYLAND_DISPLAY"), ("x11", "DISPLAY"))
                   if os.environ.get(variable)]
        if not drivers:
            raise DisplayError(
                "window display: no desktop session (neither DISPLAY nor WAYLAND_DISPLAY is set);"
                " on a console box use --display hdmi, for tests or renders --display offscreen"
            )
        failures = []
        for driver in drivers:
            try:
                super().__init__(width, height, video_driver=driver, fullscreen=fullscreen, title=title,
                                 vsync=True, camera_azimuth=camera_azimuth, what=f"window display ({driver})")
                return
            except DisplayError as exc:
                failures.append(str(exc))
        raise DisplayError("; ".join(failures))
