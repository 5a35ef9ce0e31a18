"""Frame schedule (computed ticks, drop-don't-catch-up) and the injected clocks."""

from __future__ import annotations

import asyncio
import math

import pytest

from dam_live.errors import ConfigError
from dam_live.live.clock import Clock, FrameClock, ManualClock, MonotonicClock


def test_tick_times_are_computed_not_accumulated():
    clock = FrameClock(60.0, t0=1000.25)
    hour = 60 * 3600
    assert clock.time_of(hour) == pytest.approx(1000.25 + 3600.0, abs=1e-9)
    accumulated = 1000.25
    for _ in range(hour):
        accumulated += 1.0 / 60.0
    # The naive sum drifts; the computed schedule does not.
    assert abs(clock.time_of(hour) - (1000.25 + 3600.0)) < abs(accumulated - (1000.25 + 3600.0))


def test_poll_hands_out_each_tick_once_at_its_time():
    clock = FrameClock(50.0, t0=10.0)
    assert clock.poll(9.99) is None
    first = clock.poll(10.0)
    assert (first.index, first.time, first.skipped) == (0, 10.0, 0)
    assert clock.poll(10.0) is None
    assert clock.poll(10.0199) is None
    second = clock.poll(10.02)
    assert (second.index, second.skipped) == (1, 0)
    assert second.time == pytest.approx(10.02)
    assert clock.next_due() == pytest.approx(10.04)


def test_falling_behind_drops_ticks_instead_of_catching_up():
    clock = FrameClock(60.0, t0=0.0, late_after=0.005)
    clock.poll(0.0)
    tick = clock.poll(0.1 + 0.001)  # 6 periods later
    assert tick.index == 6
    assert tick.skipped == 5
    assert tick.late == pytest.approx(0.001)
    assert clock.poll(0.101) is None  # no burst of the skipped ones
    assert clock.stats() == {"ticks": 2, "skipped": 5, "late": 0, "max_late": pytest.approx(0.001)}
    late = clock.poll(7 / 60 + 0.01)
    assert late.index == 7 and late.skipped == 0
    assert clock.late == 1 and clock.max_late == pytest.approx(0.01)


@pytest.mark.parametrize("fps", [0, -60, math.nan, math.inf, 5000, True, "60"])
def test_bad_frame_rates(fps):
    with pytest.raises(ConfigError):
        FrameClock(fps)


def test_manual_clock_moves_only_when_told():
    clock = ManualClock(5.0)
    assert isinstance(clock, Clock)
    assert clock.now() == 5.0
    clock.advance(0.25)
    clock.set(6.0)
    assert clock.now() == 6.0
    with pytest.raises(ConfigError):
        clock.set(5.0)


def test_manual_clock_sleep_waits_for_advance():
    async def scenario() -> list[str]:
        clock = ManualClock()
        order: list[str] = []

        async def sleeper() -> None:
            await clock.sleep_until(1.0)
            order.append(f"woke at {clock.now()}")

        task = asyncio.create_task(sleeper())
        await asyncio.sleep(0)
        clock.advance(0.5)
        await asyncio.sleep(0)
        order.append("half")
        clock.advance(0.5)
        await asyncio.wait_for(task, 1.0)
        return order

    assert asyncio.run(scenario()) == ["half", "woke at 1.0"]


def test_monotonic_clock():
    clock = MonotonicClock()
    assert isinstance(clock, Clock)

    async def scenario() -> tuple[float, float]:
        start = clock.now()
        await clock.sleep_until(start + 0.01)
        await clock.sleep_until(start - 1.0)  # in the past: returns at once
        return start, clock.now()

    start, end = asyncio.run(scenario())
    assert end >= start + 0.01 - 1e-3
