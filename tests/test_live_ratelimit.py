"""The token bucket: time is an argument, so every case is exact."""

from __future__ import annotations

import pytest

from dam_live.errors import ConfigError
from dam_live.live.ratelimit import RATE_ERROR_INTERVAL, TokenBucket


def test_burst_then_the_sustained_rate():
    bucket = TokenBucket(rate=10.0, burst=5.0, now=0.0)
    assert [bucket.take(now=0.0) for _ in range(6)] == [True] * 5 + [False]
    assert not bucket.take(now=0.05)  # half a token
    assert bucket.take(now=0.1) and not bucket.take(now=0.1)
    assert bucket.take(5.0, now=100.0)  # refilled to the burst, not beyond
    assert not bucket.take(now=100.0)


def test_a_batch_takes_all_its_tokens_or_none():
    bucket = TokenBucket(rate=1.0, burst=10.0, now=0.0)
    assert bucket.take(7, now=0.0)
    assert not bucket.take(4, now=0.0)
    assert bucket.tokens == 3.0  # a refused batch takes nothing
    assert bucket.take(3, now=0.0)


def test_time_going_back_neither_refills_nor_drains():
    bucket = TokenBucket(rate=10.0, burst=2.0, now=5.0)
    assert bucket.take(2, now=5.0)
    assert not bucket.take(now=4.0)
    assert bucket.tokens == 0.0 and bucket.stamp == 5.0


def test_errors_are_reported_at_most_once_per_interval():
    bucket = TokenBucket(rate=1.0, burst=1.0, now=0.0)
    assert bucket.should_report(now=0.0)
    assert not bucket.should_report(now=RATE_ERROR_INTERVAL * 0.99)
    assert bucket.should_report(now=RATE_ERROR_INTERVAL)
    assert not bucket.should_report(now=RATE_ERROR_INTERVAL + 0.5)


@pytest.mark.parametrize("rate, burst", [(0, 1), (-1, 5), (1, 0.5)])
def test_bad_settings(rate, burst):
    with pytest.raises(ConfigError):
        TokenBucket(rate=rate, burst=burst, now=0.0)
