"""A GLES2 context on an SDL2 window: shared by the ``window`` and ``hdmi`` (kmsdrm) backends.

SDL2 is used for both because its kmsdrm driver does the whole KMS dance (pick the connector
and mode, GBM surface, page flips, vsync) that EGL-on-GBM code would repeat, and the same code
then runs in a desktop window during development.
"""

from __future__ import annotations

import ctypes

import numpy as np

from ..errors import DisplayError
from . import _gl
from .base import Display
from .scene import Scene


def load_sdl():
    """Import PySDL2, raising DisplayError when it or libSDL2 is missing."""
    try:
        import sdl2
    except ImportError as exc:  # PySDL2 raises ImportError when libSDL2 cannot be found
        raise DisplayError(
            f"cannot load SDL2 ({exc}); install the 'device' extra (PySDL2) and Debian's"
            " libsdl2-2.0-0"
        ) from exc
    return sdl2


class SdlGlDisplay(Display):
    """Draws into an SDL2 window with an OpenGL ES 2 context, swapping once per frame.

    Parameters
    ----------
    width, height : int
        Window size; 0 for the screen's current mode (fullscreen).
    video_driver : str or None
        SDL video driver to start (``"kmsdrm"``); None lets SDL choose (X11, Wayland).
    fullscreen : bool
    title : str
    vsync : bool
        Wait for the screen's refresh in each swap.
    camera_azimuth : float
    """

    def __init__(self, width: int, height: int, *, video_driver: str | None, fullscreen: bool,
                 title: str, vsync: bool, camera_azimuth: float, what: str):
        sdl2 = self._sdl = load_sdl()
        self._what = what
        self._window = self._context = None
        # Every backend loads GL through EGL; on X11 SDL would otherwise pick GLX.
        sdl2.SDL_SetHint(b"SDL_VIDEO_X11_FORCE_EGL", b"1")
        if sdl2.SDL_Init(0) != 0 or sdl2.SDL_VideoInit(video_driver.encode() if video_driver else None) != 0:
            raise DisplayError(f"{what}: SDL cannot start video ({_sdl_error(sdl2)})")
        try:
            width, height = self._screen_size(width, height)
            super().__init__(width, height)
            self._open_window(width, height, fullscreen, title, vsync)
            from .renderer import Renderer

            self._gl = _gl.gles2()
            self._renderer = Renderer(self.width, self.height, camera_azimuth=camera_azimuth)
        except Exception:
            self._teardown()
            raise
        self._last_scene: Scene | None = None
        self.quit_requested = False

    def _screen_size(self, width: int, height: int) -> tuple[int, int]:
        if width and height:
            return width, height
        sdl2 = self._sdl
        mode = sdl2.SDL_DisplayMode()
        if sdl2.SDL_GetCurrentDisplayMode(0, ctypes.byref(mode)) != 0:
            raise DisplayError(f"{self._what}: no screen mode ({_sdl_error(sdl2)}); is a monitor connected?")
        return mode.w, mode.h

    def _open_window(self, width: int, height: int, fullscreen: bool, title: str, vsync: bool) -> None:
        sdl2 = self._sdl
        for attribute, value in (
            (sdl2.SDL_GL_CONTEXT_PROFILE_MASK, sdl2.SDL_GL_CONTEXT_PROFILE_ES),
            (sdl2.SDL_GL_CONTEXT_MAJOR_VERSION, 2),
            (sdl2.SDL_GL_CONTEXT_MINOR_VERSION, 0),
            (sdl2.SDL_GL_DOUBLEBUFFER, 1),
            (sdl2.SDL_GL_DEPTH_SIZE, 16),
        ):
            sdl2.SDL_GL_SetAttribute(attribute, value)
        flags = sdl2.SDL_WINDOW_OPENGL | sdl2.SDL_WINDOW_SHOWN
        if fullscreen:
            flags |= sdl2.SDL_WINDOW_FULLSCREEN_DESKTOP
        position = sdl2.SDL_WINDOWPOS_CENTERED
        self._window = sdl2.SDL_CreateWindow(title.encode(), position, position, width, height, flags)
        if not self._window:
            raise DisplayError(f"{self._what}: cannot open a {width}x{height} GL window ({_sdl_error(sdl2)})")
        self._context = sdl2.SDL_GL_CreateContext(self._window)
        if not self._context:
            raise DisplayError(f"{self._what}: no OpenGL ES 2 context ({_sdl_error(sdl2)})")
        sdl2.SDL_GL_MakeCurrent(self._window, self._context)
        sdl2.SDL_GL_SetSwapInterval(1 if vsync else 0)
        drawable_w, drawable_h = ctypes.c_int(), ctypes.c_int()
        sdl2.SDL_GL_GetDrawableSize(self._window, ctypes.byref(drawable_w), ctypes.byref(drawable_h))
        if drawable_w.value > 0 and drawable_h.value > 0:
            self.width, self.height = drawable_w.value, drawable_h.value

    def _draw(self, scene: Scene) -> None:
        self._make_current()
        self._renderer.draw(scene)
        self._last_scene = scene
        self._sdl.SDL_GL_SwapWindow(self._window)
        self._pump_events()

    def _snapshot(self) -> np.ndarray:
        # After a swap the back buffer is undefined: draw the last frame again, read it and do
        # not show it (the next draw overwrites it). Costs a frame, only when asked.
        self._make_current()
        if self._last_scene is None:
            return np.zeros((self.height, self.width, 3), dtype=np.uint8)
        self._renderer.draw(self._last_scene, advance=False)
        return self._renderer.read_pixels()

    def _make_current(self) -> None:
        if self._sdl.SDL_GL_GetCurrentContext() != self._context:
            self._sdl.SDL_GL_MakeCurrent(self._window, self._context)
        self._gl.glBindFramebuffer(self._gl.GL_FRAMEBUFFER, 0)

    def _pump_events(self) -> None:
        sdl2 = self._sdl
        event = sdl2.SDL_Event()
        while sdl2.SDL_PollEvent(ctypes.byref(event)):
            if event.type == sdl2.SDL_QUIT:
                self.quit_requested = True

    def _close(self) -> None:
        try:
            self._make_current()
            self._renderer.release()
        finally:
            self._teardown()

    def _teardown(self) -> None:
        sdl2 = self._sdl
        if self._context:
            sdl2.SDL_GL_DeleteContext(self._context)
            self._context = None
        if self._window:
            sdl2.SDL_DestroyWindow(self._window)
            self._window = None
        sdl2.SDL_VideoQuit()


def _sdl_error(sdl2) -> str:
    message = sdl2.SDL_GetError()
    return message.decode(errors="replace") if message else "no reason given"
