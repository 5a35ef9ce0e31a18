"""The preview window, driven by moderngl-window's headless window (no display)."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from dam_live.errors import RenderError
from dam_live.preview.window import ClockTimer, check_display, frame_index, make_window_config, run_window


def test_no_display_is_a_clear_render_error():
    with pytest.raises(RenderError, match="--headless"):
        check_display({}, platform="linux")
    check_display({"DISPLAY": ":0"}, platform="linux")
    check_display({"WAYLAND_DISPLAY": "wayland-0"}, platform="linux")
    check_display({}, platform="darwin")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="DISPLAY matters on Linux only")
def test_run_window_without_display_fails_before_opening_anything(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(RenderError, match="set DISPLAY"):
        run_window(np.zeros((2, 1)), ["JawOpen"], fps=10)


def test_frame_index_follows_the_clock():
    assert [frame_index(t, fps=10, frame_count=3) for t in (0.0, 0.099, 0.1, 0.25, 0.3, 0.41)] == [0, 0, 1, 2, 0, 1]
    assert frame_index(5.0, fps=10, frame_count=3, loop=False) == 2
    assert frame_index(float("nan"), fps=10, frame_count=3) == 0
    assert frame_index(-1.0, fps=10, frame_count=3) == 0
    with pytest.raises(RenderError):
        frame_index(0.0, fps=10, frame_count=0)


def test_window_config_checks_its_input():
    pytest.importorskip("moderngl_window")
    with pytest.raises(RenderError, match="shape"):
        make_window_config(np.zeros((3, 2)), ["JawOpen"], fps=10)
    with pytest.raises(RenderError, match="fps"):
        make_window_config(np.zeros((3, 1)), ["JawOpen"], fps=0)


@pytest.mark.gl
def test_window_config_draws_the_frame_for_the_time():
    pytest.importorskip("moderngl_window")
    from moderngl_window.context.headless import Window

    try:
        wnd = Window(size=(96, 96), gl_version=(3, 3), backend="egl")
    except Exception as error:
        pytest.skip(f"no headless GL window: {error}")
    weights = np.array([[0.0], [1.0]])
    config_cls = make_window_config(weights, ["JawOpen"], fps=10, size=(96, 96), overlay=False)
    config = config_cls(ctx=wnd.ctx, wnd=wnd)

    def frame_at(t):
        wnd.use()
        config.on_render(t, 0.0)
        return np.frombuffer(wnd.fbo.read(components=3), np.uint8).reshape(96, 96, 3).astype(int)

    closed, opened, closed_again = frame_at(0.05), frame_at(0.15), frame_at(0.25)
    assert np.abs(opened - closed).max() > 60  # the jaw opened
    np.testing.assert_array_equal(closed, closed_again)  # looped back to frame 0
    config.on_resize(128, 96)
    config.on_close()
    wnd.destroy()


class _Clock:
    """A hand-set clock (``now()`` in seconds), like an audio player's position."""

    def __init__(self, t: float = 100.0) -> None:
        self.t = t

    def now(self) -> float:
        return self.t


def test_clock_timer_follows_its_clock_and_pauses():
    clock = _Clock()
    timer = ClockTimer(clock)
    assert timer.time == 0.0 and timer.stop() == (0.0, 0.0)
    timer.start()
    clock.t += 0.25
    assert timer.next_frame() == pytest.approx((0.25, 0.25))
    timer.pause()
    assert timer.is_paused and not timer.is_running
    clock.t += 5.0  # paused: the time shown stands still
    assert timer.time == pytest.approx(0.25)
    timer.toggle_pause()
    clock.t += 0.5  # resumed: continues from where it stopped
    assert timer.time == pytest.approx(0.75)
    timer.time = 2.0  # seek
    assert timer.time == pytest.approx(2.0)
    clock.t += 0.1
    assert timer.next_frame()[0] == pytest.approx(2.1)
    assert timer.stop() == pytest.approx((2.1, 5.85))


@pytest.mark.gl
def test_window_frames_follow_the_timer_clock():
    pytest.importorskip("moderngl_window")
    from moderngl_window.context.headless import Window

    try:
        wnd = Window(size=(96, 96), gl_version=(3, 3), backend="egl")
    except Exception as error:
        pytest.skip(f"no headless GL window: {error}")
    clock = _Clock()
    timer = ClockTimer(clock)
    weights = np.array([[0.0], [1.0]])
    config_cls = make_window_config(weights, ["JawOpen"], fps=10, size=(96, 96), overlay=False, loop=False)
    config = config_cls(ctx=wnd.ctx, wnd=wnd, timer=timer)
    timer.start()

    def draw_after(seconds):  # one frame as moderngl-window's loop draws it: the timer's time
        clock.t += seconds
        wnd.use()
        config.on_render(*timer.next_frame())
        return np.frombuffer(wnd.fbo.read(components=3), np.uint8).reshape(96, 96, 3).astype(int)

    closed = draw_after(0.05)
    opened = draw_after(0.1)  # 0.15 s on the clock: frame 1
    assert np.abs(opened - closed).max() > 60
    config.on_key_event(wnd.keys.SPACE, wnd.keys.ACTION_PRESS, None)  # pause: through the timer
    assert timer.is_paused
    config.on_key_event(wnd.keys.SPACE, wnd.keys.ACTION_PRESS, None)
    clock.t = 90.0  # the clock went back (a seek in the audio): the window follows
    timer.time = 0.0
    np.testing.assert_array_equal(draw_after(0.0), closed)
    config.on_close()
    wnd.destroy()
