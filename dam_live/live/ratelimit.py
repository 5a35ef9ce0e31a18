"""The one rate limiter of the live server: a token bucket, time as an argument.

:class:`TokenBucket` holds *burst* tokens, refilled at *rate* per second;
a message (or a batch of phoneme events) takes one token (or one per
event) and is refused when there are not enough. It never reads a clock:
every call takes ``now`` (seconds on the caller's
:class:`~dam_live.live.clock.Clock`), so tests drive it with plain numbers.

Users: the WebSocket transport (inbound messages per client,
:class:`~dam_live.live.websocket.FrameServer`) and the runner (phoneme
events per client, :class:`~dam_live.live.runner.LiveRunner`). Both answer
a refusal with a ``rate_limited`` error at most once per
:data:`RATE_ERROR_INTERVAL` per client (:meth:`TokenBucket.should_report`)
and drop the rest silently.
"""

from __future__ import annotations

import math

from ..errors import ConfigError

__all__ = ["RATE_ERROR_INTERVAL", "TokenBucket"]

#: Seconds between two ``rate_limited`` error replies to one client.
RATE_ERROR_INTERVAL = 1.0


class TokenBucket:
    """*rate* tokens per second, at most *burst* at once.

    Parameters
    ----------
    rate : float
        Tokens added per second (> 0).
    burst : float
        Bucket size (>= 1); the bucket starts full.
    now : float
        Time of creation, seconds.

    Call order: :meth:`take` for each message; when it returns False,
    :meth:`should_report` says whether to answer with an error.
    """

    __slots__ = ("rate", "burst", "tokens", "stamp", "_reported_at")

    def __init__(self, *, rate: float, burst: float, now: float) -> None:
        if not (rate > 0 and burst >= 1):
            raise ConfigError(f"a token bucket needs rate > 0 and burst >= 1, got {rate!r} and {burst!r}")
        self.rate = float(rate)
        self.burst = float(burst)
        self.tokens = self.burst
        self.stamp = float(now)
        self._reported_at = -math.inf

    def take(self, count: float = 1.0, *, now: float) -> bool:
        """Refill up to *now*, then take *count* tokens if there are that
        many (True) or take none (False)."""
        if now > self.stamp:
            self.tokens = min(self.burst, self.tokens + (now - self.stamp) * self.rate)
            self.stamp = now
        if self.tokens >= count:
            self.tokens -= count
            return True
        return False

    def should_report(self, *, now: float) -> bool:
        """True for the first refusal, then at most once per
        :data:`RATE_ERROR_INTERVAL` seconds (the caller sends a
        ``rate_limited`` error); False: drop silently."""
        if now - self._reported_at < RATE_ERROR_INTERVAL:
            return False
        self._reported_at = now
        return True
