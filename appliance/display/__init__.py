"""The box's display: the dancer as shaded limbs over a floor, with a status line and meters.

``open_display(kind, width, height, **opts)`` with kinds ``hdmi`` (KMS/DRM on a console box),
``window`` (a desktop window), ``offscreen`` (EGL surfaceless, PNG frames on request) and ``none``.
Every display has ``draw(scene)``, ``snapshot() -> (H, W, 3) uint8``, ``close()`` and ``kind``;
its GL context lives on the thread that opened it.
"""

from __future__ import annotations

import difflib

from ..errors import DisplayError
from . import _gl  # noqa: F401  (fixes PyOpenGL's platform to EGL before anything imports it)
from .base import Display
from .png import encode_png, write_png
from .scene import Scene

KINDS = ("hdmi", "window", "offscreen", "none")

__all__ = ["Display", "DisplayError", "KINDS", "Scene", "encode_png", "open_display", "write_png"]


def open_display(kind: str, width: int = 1280, height: int = 720, **opts) -> Display:
    """Open a display backend.

    Parameters
    ----------
    kind : str
        One of ``hdmi``, ``window``, ``offscreen``, ``none``.
    width, height : int
        Frame size in pixels (``hdmi`` uses the screen's own mode unless told otherwise).
    **opts
        Backend options: ``camera_azimuth`` (degrees) for all drawing backends; ``framebuffers``
        (1 or 2, see `OffscreenDisplay`) for ``offscreen``; ``title`` and
        ``fullscreen`` for ``window``; ``device`` (e.g. ``/dev/dri/card1``) and ``vsync`` for
        ``hdmi``.

    Raises
    ------
    DisplayError
        Unknown kind or option, or a backend that cannot start here (no DRM device, no desktop
        session, no EGL), with the reason and what to use instead.
    """
    if kind == "none":
        _no_options(kind, opts, ())
        from .null import NullDisplay

        return NullDisplay(width, height)
    if kind == "offscreen":
        _no_options(kind, opts, ("camera_azimuth", "framebuffers"))
        from .egl_offscreen import OffscreenDisplay

        return OffscreenDisplay(width, height, **opts)
    if kind == "window":
        _no_options(kind, opts, ("camera_azimuth", "title", "fullscreen"))
        from .window import WindowDisplay

        return WindowDisplay(width, height, **opts)
    if kind == "hdmi":
        _no_options(kind, opts, ("camera_azimuth", "device", "vsync"))
        from .kms import KmsDisplay

        return KmsDisplay(width, height, **opts)
    guess = difflib.get_close_matches(str(kind), KINDS, n=1)
    hint = f"; did you mean {guess[0]!r}?" if guess else ""
    raise DisplayError(f"display kind {kind!r} is not one of {', '.join(KINDS)}{hint}")


def _no_options(kind: str, opts: dict, allowed: tuple[str, ...]) -> None:
    unknown = sorted(set(opts) - set(allowed))
    if unknown:
        known = ", ".join(allowed) or "none"
        raise DisplayError(f"{kind} display: unknown option(s) {', '.join(unknown)} (known: {known})")
