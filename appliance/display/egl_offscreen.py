"""The ``offscreen`` display: EGL on Mesa without any window system, drawing into an FBO.

Tried in order: Mesa's surfaceless platform (no device node, no X: works in containers and CI),
then EGL's default display. The context is OpenGL ES 2; frames go to a framebuffer object with
colour and depth renderbuffers, so no EGL surface is needed (a 1x1 pbuffer is made only when the
driver cannot make a context current without one). With ``framebuffers=2`` frames are drawn into
two FBOs in turn, so the one drawn before the last can be read back while the last is still being
rasterized (llvmpipe rasterizes in its own threads): the video render reads frames one behind.
"""

from __future__ import annotations

import ctypes
import os

import numpy as np

from ..errors import DisplayError
from ._gl import egl, frame_gles2, gles2
from .base import Display
from .scene import Scene

EGL_PLATFORM_SURFACELESS_MESA = 0x31DD


class OffscreenDisplay(Display):
    """Renders with EGL + GLES2 into an offscreen framebuffer; `snapshot` reads it back.

    Parameters
    ----------
    width, height : int
    camera_azimuth : float
        Degrees; see `Renderer`.
    framebuffers : int
        1, or 2 to draw into two framebuffers in turn (see `previous_rgba`).
    """

    kind = "offscreen"

    def __init__(self, width: int = 1280, height: int = 720, camera_azimuth: float = 0.0,
                 framebuffers: int = 1):
        super().__init__(width, height)
        if framebuffers not in (1, 2):
            raise DisplayError(f"offscreen display: framebuffers must be 1 or 2, got {framebuffers!r}")
        self.framebuffers = framebuffers
        self._egl = egl()
        self._context = _EglContext(self._egl)
        try:
            self._context.make_current()
            self._gl = gles2()
            self._frame_gl = frame_gles2()
            self._framebuffers = [_Framebuffer(self._gl, self.width, self.height) for _ in range(framebuffers)]
            self._framebuffer = self._framebuffers[0]  # the one drawn last
            from .renderer import Renderer

            self._renderer = Renderer(self.width, self.height, camera_azimuth=camera_azimuth)
        except Exception:
            self._context.destroy()
            raise
        self.renderer_name = _gl_string(self._gl, self._gl.GL_RENDERER)

    def _draw(self, scene: Scene) -> None:
        self._context.make_current()
        self._framebuffer = self._framebuffers[self.frames_drawn % len(self._framebuffers)]
        self._framebuffer.bind()
        self._renderer.draw(scene)
        # One check per frame (PyOpenGL's per-call checks may be off, see _gl.batch_rendering).
        error = int(self._frame_gl.glGetError())
        if error != self._gl.GL_NO_ERROR:
            raise DisplayError(f"GL error 0x{error:04x} while drawing a frame offscreen")
        # Start rasterizing now (llvmpipe works in other threads) while Python builds the next frame.
        self._frame_gl.glFlush()

    def _advance(self, scene: Scene) -> None:
        self._context.make_current()  # a new skeleton uploads its mesh
        self._renderer.advance(scene)

    def _snapshot(self) -> np.ndarray:
        self._context.make_current()
        self._framebuffer.bind()
        return self._renderer.read_pixels()

    def snapshot_rgba(self, out: np.ndarray | None = None) -> np.ndarray:
        """The last frame as GL stores it, np.ndarray [shape=(height, width, 4), dtype=uint8], bottom row first.

        For :class:`~appliance.display.video.VideoWriter` with ``rgba_bottom_up=True``; ``out`` is
        reused when given (no allocation per frame).
        """
        self._check_usable("snapshot_rgba")
        self._context.make_current()
        self._framebuffer.bind()
        return self._renderer.read_rgba(out)

    def previous_rgba(self, out: np.ndarray | None = None) -> np.ndarray:
        """The frame drawn before the last one, as `snapshot_rgba` gives it.

        Needs ``framebuffers=2`` and two frames drawn. That frame was handed to the rasterizer a
        whole frame ago, so reading it rarely waits, and the last one goes on rendering meanwhile.
        """
        self._check_usable("previous_rgba")
        if len(self._framebuffers) < 2 or self.frames_drawn < 2:
            raise DisplayError(f"offscreen display: previous_rgba needs framebuffers=2 and two frames drawn "
                               f"(has {len(self._framebuffers)} framebuffer(s), {self.frames_drawn} frame(s))")
        self._context.make_current()
        self._framebuffers[(self.frames_drawn - 2) % 2].bind()
        pixels = self._renderer.read_rgba(out)
        self._framebuffer.bind()
        return pixels

    def finish(self) -> None:
        """Wait until every frame drawn so far is rendered (for timing measurements)."""
        self._check_usable("finish")
        self._context.make_current()
        self._gl.glFinish()

    def _close(self) -> None:
        try:
            self._context.make_current()
            self._renderer.release()
            for framebuffer in self._framebuffers:
                framebuffer.delete()
        finally:
            self._context.destroy()


class _EglContext:
    """An EGL display + GLES2 context, with a pbuffer only if the driver needs one."""

    def __init__(self, EGL):
        self.EGL = EGL
        self.display = _open_egl_display(EGL)
        config = _choose_config(EGL, self.display)
        if not EGL.eglBindAPI(EGL.EGL_OPENGL_ES_API):
            raise DisplayError("EGL: this driver has no OpenGL ES API (eglBindAPI failed)")
        attributes = (EGL.EGLint * 3)(EGL.EGL_CONTEXT_CLIENT_VERSION, 2, EGL.EGL_NONE)
        self.context = EGL.eglCreateContext(self.display, config, EGL.EGL_NO_CONTEXT, attributes)
        if not self.context:
            raise DisplayError(f"EGL: cannot create an OpenGL ES 2 context ({_egl_error(EGL)})")
        self.surface = EGL.EGL_NO_SURFACE
        extensions = _egl_string(EGL, self.display, EGL.EGL_EXTENSIONS)
        if "EGL_KHR_surfaceless_context" not in extensions:
            size = (EGL.EGLint * 5)(EGL.EGL_WIDTH, 1, EGL.EGL_HEIGHT, 1, EGL.EGL_NONE)
            self.surface = EGL.eglCreatePbufferSurface(self.display, config, size)
            if not self.surface:
                raise DisplayError(f"EGL: cannot create a pbuffer surface ({_egl_error(EGL)})")

    def make_current(self) -> None:
        EGL = self.EGL
        if EGL.eglGetCurrentContext() == self.context:
            return
        if not EGL.eglMakeCurrent(self.display, self.surface, self.surface, self.context):
            raise DisplayError(f"EGL: cannot make the context current ({_egl_error(EGL)})")

    def destroy(self) -> None:
        EGL = self.EGL
        EGL.eglMakeCurrent(self.display, EGL.EGL_NO_SURFACE, EGL.EGL_NO_SURFACE, EGL.EGL_NO_CONTEXT)
        if self.surface != EGL.EGL_NO_SURFACE:
            EGL.eglDestroySurface(self.display, self.surface)
        EGL.eglDestroyContext(self.display, self.context)
        # No eglTerminate: the display handle is shared by every offscreen display in the
        # process, and terminating it would pull the context from under the others.


class _Framebuffer:
    """A framebuffer object with RGBA8 colour and 16-bit depth renderbuffers."""

    def __init__(self, gl, width: int, height: int):
        self.gl = gl
        self._bind = frame_gles2().glBindFramebuffer
        self.fbo = int(gl.glGenFramebuffers(1))
        self.color, self.depth = (int(b) for b in gl.glGenRenderbuffers(2))
        gl.glBindFramebuffer(gl.GL_FRAMEBUFFER, self.fbo)
        gl.glBindRenderbuffer(gl.GL_RENDERBUFFER, self.color)
        # GL_RGBA8_OES (0x8058): GLES2 core only has 16-bit colour formats.
        gl.glRenderbufferStorage(gl.GL_RENDERBUFFER, 0x8058, width, height)
        gl.glFramebufferRenderbuffer(gl.GL_FRAMEBUFFER, gl.GL_COLOR_ATTACHMENT0, gl.GL_RENDERBUFFER, self.color)
        gl.glBindRenderbuffer(gl.GL_RENDERBUFFER, self.depth)
        gl.glRenderbufferStorage(gl.GL_RENDERBUFFER, gl.GL_DEPTH_COMPONENT16, width, height)
        gl.glFramebufferRenderbuffer(gl.GL_FRAMEBUFFER, gl.GL_DEPTH_ATTACHMENT, gl.GL_RENDERBUFFER, self.depth)
        status = gl.glCheckFramebufferStatus(gl.GL_FRAMEBUFFER)
        if status != gl.GL_FRAMEBUFFER_COMPLETE:
            raise DisplayError(
                f"GL: offscreen framebuffer {width}x{height} incomplete (status 0x{int(status):x});"
                " the driver may lack GL_OES_rgb8_rgba8 or the size is too large"
            )

    def bind(self) -> None:
        self._bind(self.gl.GL_FRAMEBUFFER, self.fbo)

    def delete(self) -> None:
        gl = self.gl
        gl.glBindFramebuffer(gl.GL_FRAMEBUFFER, 0)
        gl.glDeleteRenderbuffers(2, [self.color, self.depth])
        gl.glDeleteFramebuffers(1, [self.fbo])


_shared_display = None


def _open_egl_display(EGL):
    """Initialise (once per process) an EGL display that needs no window system."""
    global _shared_display
    if _shared_display is not None:
        return _shared_display
    tried = []
    client_extensions = _egl_string(EGL, EGL.EGL_NO_DISPLAY, EGL.EGL_EXTENSIONS)
    candidates = []
    if "EGL_MESA_platform_surfaceless" in client_extensions:
        candidates.append(("surfaceless", lambda: EGL.eglGetPlatformDisplayEXT(
            EGL_PLATFORM_SURFACELESS_MESA, EGL.EGL_DEFAULT_DISPLAY, None)))
    candidates.append(("default", lambda: EGL.eglGetDisplay(EGL.EGL_DEFAULT_DISPLAY)))
    for name, get_display in candidates:
        if name == "default":
            # Mesa reads this when no platform is named; without it, it would look for X11.
            os.environ.setdefault("EGL_PLATFORM", "surfaceless")
        try:
            display = get_display()
        except Exception as exc:  # PyOpenGL raises its own GLError types from EGL calls
            tried.append(f"{name}: {exc}")
            continue
        if not display:
            tried.append(f"{name}: no display")
            continue
        major, minor = EGL.EGLint(), EGL.EGLint()
        try:
            ok = EGL.eglInitialize(display, ctypes.pointer(major), ctypes.pointer(minor))
        except Exception as exc:
            tried.append(f"{name}: eglInitialize failed ({exc})")
            continue
        if ok:
            _shared_display = display
            return display
        tried.append(f"{name}: eglInitialize failed ({_egl_error(EGL)})")
    raise DisplayError(
        "EGL: no display for offscreen rendering (" + "; ".join(tried) + "). Install Debian's"
        " libegl1, libegl-mesa0 and libgl1-mesa-dri (Mesa's llvmpipe renders without a GPU)"
    )


def _choose_config(EGL, display):
    wanted = (EGL.EGLint * 13)(
        EGL.EGL_RENDERABLE_TYPE, EGL.EGL_OPENGL_ES2_BIT, EGL.EGL_SURFACE_TYPE, EGL.EGL_PBUFFER_BIT,
        EGL.EGL_RED_SIZE, 8, EGL.EGL_GREEN_SIZE, 8, EGL.EGL_BLUE_SIZE, 8, EGL.EGL_NONE, 0, 0,
    )
    config, found = EGL.EGLConfig(), EGL.EGLint()
    if not EGL.eglChooseConfig(display, wanted, ctypes.pointer(config), 1, ctypes.pointer(found)) or found.value < 1:
        raise DisplayError(f"EGL: no OpenGL ES 2 configuration with 8-bit colour ({_egl_error(EGL)})")
    return config


def _egl_string(EGL, display, name) -> str:
    try:
        value = EGL.eglQueryString(display, name)
    except Exception:
        return ""
    return value.decode() if isinstance(value, bytes) else str(value or "")


def _egl_error(EGL) -> str:
    try:
        return f"EGL error 0x{int(EGL.eglGetError()):04x}"
    except Exception as exc:
        return str(exc)


def _gl_string(gl, name) -> str:
    pointer = gl.glGetString(name)
    try:
        return ctypes.string_at(ctypes.cast(pointer, ctypes.c_void_p)).decode(errors="replace")
    except (TypeError, ctypes.ArgumentError):
        return str(pointer)
