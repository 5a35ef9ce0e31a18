"""Clocks and the fixed-rate frame schedule of the live runner.

Time is injected: everything that needs "now" takes a :class:`Clock`.
:class:`MonotonicClock` is the real one; :class:`ManualClock` only moves when
a test advances it, so a test can run the whole server loop tick by tick.

:class:`FrameClock` is the schedule: tick *k* is due at ``t0 + k / fps``,
computed from *k* every time (never accumulated), so there is no drift over
an hour or a week. When the process falls behind, it does not catch up: the
next tick handled is the latest one already due, and the ones passed over
are counted in :attr:`FrameClock.skipped` (drop, don't fast-forward).
"""

from __future__ import annotations

import asyncio
import math
import time
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

from ..errors import ConfigError

__all__ = ["Clock", "MonotonicClock", "ManualClock", "Tick", "FrameClock", "DEFAULT_FPS"]

#: Frames per second of the live runner unless told otherwise.
DEFAULT_FPS = 60.0


@runtime_checkable
class Clock(Protocol):
    """Seconds on a monotonic time line, and a way to wait for a moment."""

    def now(self) -> float:
        """Current time, seconds (arbitrary origin, never going back)."""

    async def sleep_until(self, deadline: float) -> None:
        """Return once ``now() >= deadline`` (or soon after)."""


#: Seconds at the end of a wait that :class:`MonotonicClock` sleeps with
#: :func:`time.sleep` instead of asyncio: asyncio's timers wake 1-2 ms late
#: (epoll's timeout is whole milliseconds), time.sleep within about 0.1 ms.
#: The loop is blocked for at most this long (the GIL is released).
PRECISE_TAIL = 0.002


class MonotonicClock:
    """The real clock: :func:`time.monotonic`, :func:`asyncio.sleep`, and a
    short blocking sleep for the last :data:`PRECISE_TAIL` seconds of a wait."""

    def now(self) -> float:
        return time.monotonic()

    async def sleep_until(self, deadline: float) -> None:
        delay = deadline - time.monotonic()
        # Sleeping 0 still yields to other tasks, which the server loop needs.
        await asyncio.sleep(delay - PRECISE_TAIL if delay > PRECISE_TAIL else 0)
        self.block_until(deadline)

    def block_until(self, deadline: float) -> None:
        """Wait until *deadline* without yielding to other tasks (a blocking
        :func:`time.sleep`, within about 0.1 ms): for the moment between a
        tick's frames being ready and their due time."""
        rest = deadline - time.monotonic()
        if rest > 0:
            time.sleep(rest)


class ManualClock:
    """A clock that moves only when told (tests).

    Parameters
    ----------
    start : float, default 0.0
        Initial time, seconds.

    :meth:`sleep_until` waits (asynchronously) until :meth:`advance` or
    :meth:`set` moves the time past the deadline.
    """

    def __init__(self, start: float = 0.0) -> None:
        self._now = float(start)
        self._moved: asyncio.Event | None = None

    def now(self) -> float:
        return self._now

    def set(self, t: float) -> None:
        """Move to time *t* (not earlier than now)."""
        t = float(t)
        if not t >= self._now:
            raise ConfigError(f"ManualClock cannot go back from {self._now!r} to {t!r}")
        self._now = t
        if self._moved is not None:
            self._moved.set()

    def advance(self, seconds: float) -> None:
        """Move forward by *seconds* (>= 0)."""
        self.set(self._now + float(seconds))

    async def sleep_until(self, deadline: float) -> None:
        while self._now < deadline:
            if self._moved is None:
                self._moved = asyncio.Event()
            self._moved.clear()
            await self._moved.wait()


@dataclass(frozen=True, slots=True)
class Tick:
    """One due frame of the schedule.

    Attributes
    ----------
    index : int
        k, counted from the schedule's start.
    time : float
        When it was due, ``t0 + k / fps`` (clock seconds).
    late : float
        How long after its due time it was handled (seconds, >= 0).
    skipped : int
        Ticks passed over just before this one (the process fell behind).
    """

    index: int
    time: float
    late: float
    skipped: int


class FrameClock:
    """Fixed-rate schedule: tick k at ``t0 + k / fps``, drop-don't-catch-up.

    Parameters
    ----------
    fps : float, default 60.0
    t0 : float, default 0.0
        Clock time of tick 0.
    late_after : float, optional
        A tick handled more than this many seconds after it was due counts
        in :attr:`late`; default half a frame period (a tick a whole period
        late is never handed out: the next one is, and it is counted as
        skipped).

    Attributes
    ----------
    ticks : int
        Ticks handed out.
    skipped : int
        Ticks passed over because the caller fell behind.
    late : int
        Ticks handed out more than *late_after* after their due time.
    max_late : float
        Largest lateness seen, seconds.
    """

    def __init__(self, fps: float = DEFAULT_FPS, *, t0: float = 0.0, late_after: float | None = None) -> None:
        if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not (math.isfinite(fps) and 0 < fps <= 1000):
            raise ConfigError(f"fps must be a number in (0, 1000], got {fps!r}")
        if not math.isfinite(t0):
            raise ConfigError(f"t0 must be finite, got {t0!r}")
        self.fps = float(fps)
        self.period = 1.0 / self.fps
        self.t0 = float(t0)
        self.late_after = 0.5 * self.period if late_after is None else float(late_after)
        self._last = -1
        self.ticks = 0
        self.skipped = 0
        self.late = 0
        self.max_late = 0.0

    def time_of(self, index: int) -> float:
        """Due time of tick *index* (computed, not accumulated)."""
        return self.t0 + index / self.fps

    @property
    def last_index(self) -> int:
        """Index of the last tick handed out (-1 before the first)."""
        return self._last

    def next_due(self) -> float:
        """Due time of the next tick not yet handed out."""
        return self.time_of(self._last + 1)

    def poll(self, now: float) -> Tick | None:
        """The tick to handle at *now*, or None if none is due yet.

        If several are due, only the latest is returned; the others are
        counted as skipped.
        """
        # The 1e-9 absorbs float error when now is exactly a due time.
        latest = math.floor((now - self.t0) * self.fps + 1e-9)
        if latest <= self._last:
            return None
        skipped = latest - self._last - 1
        self._last = latest
        due = self.time_of(latest)
        late = max(0.0, now - due)
        self.ticks += 1
        self.skipped += skipped
        if late > self.late_after:
            self.late += 1
        if late > self.max_late:
            self.max_late = late
        return Tick(latest, due, late, skipped)

    def stats(self) -> dict[str, float]:
        """ticks, skipped, late, max_late (seconds)."""
        return {"ticks": self.ticks, "skipped": self.skipped, "late": self.late, "max_late": self.max_late}
