"""The ``hdmi`` display: full screen on a console box through KMS/DRM (SDL2's kmsdrm driver).

No X or Wayland: SDL2 opens the DRM device, takes the connected screen's current mode and
renders with OpenGL ES 2 through EGL on GBM, flipping pages on vsync. The service user needs
the ``video`` (and on some systems ``render``) group, and no desktop may hold the screen.
"""

from __future__ import annotations

import glob
import os
import re

from ..errors import DisplayError
from ._sdl import SdlGlDisplay


class KmsDisplay(SdlGlDisplay):
    """Full-screen GLES2 output on the HDMI screen of a console box.

    Parameters
    ----------
    width, height : int
        Ignored unless both given and the screen allows a window of that size; the screen's own
        mode is used otherwise (pass 0, 0).
    device : str or None
        DRM device node, e.g. ``/dev/dri/card1`` (a Pi 4/5 has the display on card1 and the 3D
        core on card0); by default SDL takes the first card that can set modes.
    vsync : bool
    camera_azimuth : float
    """

    kind = "hdmi"

    def __init__(self, width: int = 0, height: int = 0, device: str | None = None, vsync: bool = True,
                 camera_azimuth: float = 0.0):
        cards = [device] if device else sorted(glob.glob("/dev/dri/card*"))
        _check_cards(cards, device)
        if device:
            match = re.fullmatch(r"/dev/dri/card(\d+)", device)
            if not match:
                raise DisplayError(f"hdmi display: device {device!r} is not a /dev/dri/cardN node")
            # SDL's kmsdrm driver reads the card index from the environment when it starts.
            os.environ["SDL_KMSDRM_DEVICE_INDEX"] = match.group(1)
        super().__init__(width, height, video_driver="kmsdrm", fullscreen=True, title="dancebox",
                         vsync=vsync, camera_azimuth=camera_azimuth, what="hdmi display")


def _check_cards(cards: list[str], device: str | None) -> None:
    """Fail early, with the likely cause, when there is no DRM device we may open."""
    if not cards or not os.path.exists(cards[0]):
        where = device or "/dev/dri/card*"
        raise DisplayError(
            f"hdmi display: no DRM device ({where} does not exist); this machine has no GPU"
            " driver with modesetting (on a Raspberry Pi enable dtoverlay=vc4-kms-v3d in"
            " config.txt). Use --display offscreen or none here"
        )
    usable = [card for card in cards if os.access(card, os.R_OK | os.W_OK)]
    if not usable:
        raise DisplayError(
            f"hdmi display: no permission to open {', '.join(cards)}; add the service user to"
            " the 'video' group (and 'render' where it exists)"
        )
