"""Import PyOpenGL's GLES2 bindings on the EGL platform, once, with a clear error if that fails.

Every backend here gets its context from EGL (Mesa offscreen, SDL2's kmsdrm, SDL2 windows with
EGL forced), so PyOpenGL must load its functions through EGL; the platform is fixed at PyOpenGL's
first import, hence the environment variable is set before it.
"""

from __future__ import annotations

import os
import sys

from ..errors import DisplayError

if "OpenGL" not in sys.modules:
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")


def batch_rendering() -> bool:
    """Turn off PyOpenGL's check after every GL call, for a process that draws frames as fast as it can.

    Those checks (a ``glGetError`` and Python bookkeeping per call, ~100 calls a frame) cost
    about a millisecond a frame with llvmpipe; the offscreen display checks ``glGetError`` once
    per frame instead (:meth:`OffscreenDisplay._draw`). Only possible before PyOpenGL is first
    imported (it reads the flag then); returns whether it took effect. ``dancebox render --video``
    calls it; the box's displays keep the per-call checks.
    """
    if "OpenGL" in sys.modules:
        return False
    os.environ.setdefault("PYOPENGL_ERROR_CHECKING", "0")
    return True


def gles2():
    """Return the ``OpenGL.GLES2`` module, raising DisplayError when PyOpenGL cannot load it."""
    try:
        from OpenGL import GLES2
    except ImportError as exc:
        raise DisplayError(
            f"cannot load OpenGL ES 2 through PyOpenGL ({exc}); install the 'device' extra"
            " (PyOpenGL) and Debian's libgles2 and libegl1"
        ) from exc
    return GLES2


def egl():
    """Return the ``OpenGL.EGL`` module, raising DisplayError when EGL cannot be loaded."""
    platform = os.environ.get("PYOPENGL_PLATFORM", "")
    if platform != "egl":
        raise DisplayError(
            f"PyOpenGL was set up for platform {platform!r} before the display started; the"
            " display needs PYOPENGL_PLATFORM=egl (import appliance.display before OpenGL)"
        )
    try:
        from OpenGL import EGL
    except (ImportError, AttributeError) as exc:
        raise DisplayError(
            f"cannot load EGL through PyOpenGL ({exc}); install Debian's libegl1 and libegl-mesa0"
        ) from exc
    return EGL
