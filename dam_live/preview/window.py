"""The interactive preview window (moderngl-window).

:func:`run_window` opens a window and plays a weight sequence on the
window's timer: by default the wall clock from when the window opens; give
``timer=ClockTimer(clock)`` to follow another clock — any object with a
``now()`` method in seconds (the :class:`~dam_live.live.clock.Clock`
protocol), such as an audio player's position, so the mouth stays on the
sound. It needs a display: without one it raises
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
import time
from typing import Sequence

import numpy as np

from ..errors import RenderError

__all__ = ["ClockTimer", "check_display", "frame_index", "make_window_config", "run_window"]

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


class ClockTimer:
    """A moderngl-window timer whose time comes from a clock.

    moderngl-window asks its timer for the time of every frame it draws;
    this one answers ``clock.now() - start`` (seconds), so the window shows
    what the clock says: the wall clock (:func:`time.monotonic`, the
    default), a :class:`~dam_live.live.clock.ManualClock` in tests, or the
    playback position of an audio file. Pausing freezes the time shown;
    resuming continues from there (the paused span is skipped); setting
    :attr:`time` seeks.

    It has the methods of ``moderngl_window.timers.base.BaseTimer`` (start,
    pause, toggle_pause, stop, next_frame, time, fps) without importing
    moderngl-window.

    Parameters
    ----------
    clock : object with ``now() -> float``, optional
        Seconds; monotonic. Default: :func:`time.monotonic`.
    """

    def __init__(self, clock=None) -> None:
        self._now = time.monotonic if clock is None else clock.now
        self._start: float | None = None
        self._paused_at: float | None = None
        self._offset = 0.0
        self._last = 0.0
        self._frames = 0
        self._fps = 0.0

    @property
    def is_paused(self) -> bool:
        return self._paused_at is not None

    @property
    def is_running(self) -> bool:
        return self._paused_at is None

    @property
    def time(self) -> float:
        """Seconds shown (0 before :meth:`start`)."""
        if self._start is None:
            return 0.0
        now = self._paused_at if self._paused_at is not None else self._now()
        return now - self._start - self._offset

    @time.setter
    def time(self, value: float) -> None:
        self._offset += self.time - max(0.0, float(value))

    @property
    def fps(self) -> float:
        return self._fps

    @property
    def fps_average(self) -> float:
        shown = self.time
        return self._frames / shown if self._frames and shown > 0 else 0.0

    def next_frame(self) -> tuple[float, float]:
        """(time, seconds since the previous frame); once per drawn frame."""
        self._frames += 1
        current = self.time
        delta, self._last = current - self._last, current
        self._fps = 1.0 / delta if delta > 0 else 0.0
        return current, delta

    def start(self) -> None:
        """Start, or resume after :meth:`pause`."""
        if self._start is None:
            self._start = self._now()
            self._last = 0.0
        elif self._paused_at is not None:
            self._offset += self._now() - self._paused_at
            self._paused_at = None

    def pause(self) -> None:
        if self._start is not None and self._paused_at is None:
            self._paused_at = self._now()

    def toggle_pause(self) -> None:
        if self.is_paused:
            self.start()
        else:
            self.pause()

    def stop(self) -> tuple[float, float]:
        """(time shown, seconds since start)."""
        if self._start is None:
            return 0.0, 0.0
        return self.time, self._now() - self._start


def frame_index(time_s: float, *, fps: float, frame_count: int, loop: bool = True) -> int:
    """Row of a ``frame_count``-frame sequence to show at *time_s* seconds.

    Frame ``i`` covers ``[i / fps, (i + 1) / fps)``; past the end the
    sequence starts over (``loop``) or holds its last frame.
    """
    if frame_count < 1:
        raise RenderError("frame_count must be at least 1")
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
    timer: ClockTimer | None = None,
) -> None:
    """Open a window and play *weights* until it is closed (blocking).

    *window* is a moderngl-window backend name (``pyglet``, ``glfw``,
    ``sdl2``, ...; default ``pyglet``). *timer* gives the time of each
    frame (default ``ClockTimer()``: seconds since the window opened).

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
    mglw.activate_context(window=wnd)
    config = config_cls(ctx=wnd.ctx, wnd=wnd, timer=timer if timer is not None else ClockTimer())
    wnd.config = config
    try:
        mglw.run_window_config_instance(config)
    except RenderError:
        raise
    except Exception as error:
        raise RenderError(f"the preview window failed: {error}") from None
