"""The interactive preview window (moderngl-window).

:func:`run_window` opens a window and plays a weight sequence on the
window's timer. It needs a display: without one it raises
:class:`~dam_live.errors.RenderError` telling the user to use
``--headless`` or set ``DISPLAY``. :func:`make_window_config` builds the
``WindowConfig`` class on its own, so it can be driven by moderngl-window's
headless window (tests) or any other window class.

Keys: space pauses, left/right step one frame while paused, O toggles the
channel bars, Esc closes.
"""

from __future__ import annotations

import logging
import math
import os
import sys
from typing import Sequence

import numpy as np

from ..errors import RenderError

__all__ = ["check_display", "frame_index", "make_window_config", "run_window"]

logger = logging.getLogger(__name__)


def check_display(environ: "dict[str, str] | None" = None, *, platform: str = sys.platform) -> None:
    """Raise :class:`RenderError` if there is no display to open a window on.

    On Linux and the BSDs a window needs ``DISPLAY`` (X11) or
    ``WAYLAND_DISPLAY``; other platforms always have a desktop.
    """
    env = os.environ if environ is None else environ
    if platform.startswith(("linux", "freebsd", "openbsd", "netbsd")):
        if not env.get("DISPLAY") and not env.get("WAYLAND_DISPLAY"):
            raise RenderError(
                "no display to open a preview window on (DISPLAY is not set): "
                "use --headless --out PATH (.mp4, .gif or a folder/) or set DISPLAY"
            )


def frame_index(time_s: float, *, fps: float, frame_count: int, loop: bool = True) -> int:
    """Row of a ``frame_count``-frame sequence to show at *time_s* seconds.

    Frame ``i`` covers ``[i / fps, (i + 1) / fps)``; past the end the
    sequence starts over (``loop``) or holds its last frame.
    """
    if frame_count < 1:
        raise ValueError("frame_count must be at least 1")
    if not math.isfinite(time_s) or time_s < 0:
        return 0
    i = int(math.floor(time_s * fps + 1e-9))
    return i % frame_count if loop else min(i, frame_count - 1)


def make_window_config(
    weights: np.ndarray,
    channels: Sequence[str],
    *,
    fps: float,
    size: tuple[int, int] = (640, 640),
    title: str = "dam-live preview",
    overlay: bool = True,
    loop: bool = True,
):
    """A moderngl-window ``WindowConfig`` subclass that plays *weights*.

    Parameters
    ----------
    weights : np.ndarray [shape=(T, C)]
        One row per frame, columns named by *channels*.
    channels : sequence of str
        ARKit channel names.
    fps : float
        Frame rate of *weights* (rows per second).
    size : (int, int)
        Initial window size in pixels.
    title : str
        Window title.
    overlay : bool
        Show the channel bars at start (the O key toggles them).
    loop : bool
        Start over at the end (default) or hold the last frame.
    """
    import moderngl_window as mglw

    from .renderer import FaceRenderer

    weights = np.asarray(weights, dtype=np.float64)
    channels = tuple(channels)
    if weights.ndim != 2 or weights.shape[1] != len(channels) or len(weights) == 0:
        raise RenderError(f"weights must have shape (T>0, {len(channels)}), got {weights.shape}")
    if not fps > 0:
        raise RenderError(f"fps must be positive, got {fps!r}")

    class PreviewWindow(mglw.WindowConfig):
        gl_version = (3, 3)
        window_size = (int(size[0]), int(size[1]))
        aspect_ratio = None
        resizable = True
        samples = 0  # the renderer does its own MSAA
        vsync = True

        def __init__(self, **kwargs):
            super().__init__(**kwargs)
            self.wnd.title = title
            self.show_overlay = overlay
            self.paused_at: float | None = None
            self.step = 0
            self.renderer = None
            self._make_renderer(self.wnd.buffer_size)

        def _make_renderer(self, buffer_size) -> None:
            if self.renderer is not None:
                self.renderer.release()
            width, height = max(8, int(buffer_size[0])), max(8, int(buffer_size[1]))
            self.renderer = FaceRenderer((width, height), ctx=self.ctx)

        def current_index(self, time_s: float) -> int:
            if self.paused_at is None:
                return frame_index(time_s, fps=fps, frame_count=len(weights), loop=loop)
            paused = frame_index(self.paused_at, fps=fps, frame_count=len(weights), loop=loop)
            return (paused + self.step) % len(weights)

        def on_render(self, time: float, frame_time: float) -> None:
            index = self.current_index(time)
            self.renderer.draw(weights[index], channels, target=self.wnd.fbo, overlay=self.show_overlay)

        def on_resize(self, width: int, height: int) -> None:
            self._make_renderer(self.wnd.buffer_size)

        def on_key_event(self, key, action, modifiers) -> None:
            keys = self.wnd.keys
            if action != keys.ACTION_PRESS:
                return
            if key == keys.SPACE:
                if self.paused_at is None:
                    self.paused_at, self.step = self.timer.time, 0
                    self.timer.pause()
                else:
                    self.paused_at = None
                    self.timer.toggle_pause()
            elif key == keys.RIGHT and self.paused_at is not None:
                self.step += 1
            elif key == keys.LEFT and self.paused_at is not None:
                self.step -= 1
            elif key == keys.O:
                self.show_overlay = not self.show_overlay
            elif key == keys.ESCAPE:
                self.wnd.close()

        def on_close(self) -> None:
            if self.renderer is not None:
                self.renderer.release()
                self.renderer = None

    return PreviewWindow


def run_window(
    weights: np.ndarray,
    channels: Sequence[str],
    *,
    fps: float,
    size: tuple[int, int] = (640, 640),
    title: str = "dam-live preview",
    overlay: bool = True,
    window: str = "pyglet",
) -> None:
    """Open a window and play *weights* until it is closed (blocking).

    *window* is a moderngl-window backend name (``pyglet``, ``glfw``,
    ``sdl2``, ...; default ``pyglet``).

    Raises
    ------
    RenderError
        Without a display, or if the window cannot be opened.
    """
    check_display()
    try:
        import moderngl_window as mglw
    except ImportError as error:
        raise RenderError(f"the preview window needs moderngl-window ({error}); pip install moderngl-window") from None
    config_cls = make_window_config(weights, channels, fps=fps, size=size, title=title, overlay=overlay)
    try:
        window_cls = mglw.get_local_window_cls(window)
        wnd = window_cls(
            title=title,
            size=config_cls.window_size,
            resizable=True,
            gl_version=config_cls.gl_version,
            vsync=True,
            samples=0,
        )
    except Exception as error:
        raise RenderError(
            f"could not open a {window} window ({error}); use --headless --out PATH instead"
        ) from None
    from moderngl_window.timers.clock import Timer

    mglw.activate_context(window=wnd)
    config = config_cls(ctx=wnd.ctx, wnd=wnd, timer=Timer())
    wnd.config = config
    try:
        mglw.run_window_config_instance(config)
    except RenderError:
        raise
    except Exception as error:
        raise RenderError(f"the preview window failed: {error}") from None
