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


# The calls a frame makes, with plain C argument types: PyOpenGL's wrappers convert and check
# every argument in Python (~10 us a call, ~90 calls a frame); these cost ~1 us. Pointers are
# passed as integers (``array.ctypes.data``). Setup calls keep PyOpenGL's checked wrappers.
_FRAME_CALLS = {
    "glActiveTexture": (None, "I"), "glBindBuffer": (None, "II"), "glBindFramebuffer": (None, "II"),
    "glBindTexture": (None, "II"), "glBlendFunc": (None, "II"), "glBufferData": (None, "IpPI"),
    "glBufferSubData": (None, "IppP"),
    "glClear": (None, "I"), "glClearColor": (None, "ffff"), "glDisable": (None, "I"),
    "glDisableVertexAttribArray": (None, "I"), "glDrawArrays": (None, "Iii"), "glDrawElements": (None, "IiIP"),
    "glEnable": (None, "I"), "glEnableVertexAttribArray": (None, "I"), "glFlush": (None, ""),
    "glGetError": ("I", ""), "glGetIntegerv": (None, "IP"), "glPixelStorei": (None, "Ii"),
    "glReadPixels": (None, "iiiiIIP"), "glUniform1f": (None, "if"), "glUniform1i": (None, "ii"),
    "glUniform2f": (None, "iff"), "glUniform3f": (None, "ifff"), "glUniform4f": (None, "iffff"),
    "glUniform4fv": (None, "iiP"), "glUniformMatrix4fv": (None, "iiBP"), "glUseProgram": (None, "I"),
    "glVertexAttrib3f": (None, "Ifff"), "glVertexAttribPointer": (None, "IiIBiP"), "glViewport": (None, "iiii"),
}
_C_TYPES = {"I": "c_uint", "i": "c_int", "f": "c_float", "B": "c_ubyte", "p": "c_ssize_t", "P": "c_void_p"}
_frame_gl = None


def frame_gles2():
    """The per-frame GLES2 calls as bare ctypes functions from PyOpenGL's own GLES2 library.

    Returns
    -------
    types.SimpleNamespace
        ``glUniform3f`` etc. with C argument types (pointers as ``int``); no error checks, so the
        caller checks ``glGetError`` once per frame.
    """
    global _frame_gl
    if _frame_gl is None:
        import ctypes
        import types

        gles2()
        from OpenGL import platform

        library = ctypes.CDLL(platform.PLATFORM.GLES2._name)  # own function objects: PyOpenGL's stay as they are
        calls = {}
        for name, (result, arguments) in _FRAME_CALLS.items():
            function = getattr(library, name)
            function.restype = getattr(ctypes, _C_TYPES[result]) if result else None
            function.argtypes = [getattr(ctypes, _C_TYPES[code]) for code in arguments]
            calls[name] = function
        _frame_gl = types.SimpleNamespace(**calls)
    return _frame_gl
