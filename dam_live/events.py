"""Timed phoneme events, the input of every evaluator.

All times in dam_live are **seconds** (float) on the caller's clock: the
audio position for offline work, the stream clock for live work.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .errors import EventError

__all__ = ["PhonemeEvent"]


@dataclass(frozen=True, slots=True)
class PhonemeEvent:
    """One phoneme instance.

    Parameters
    ----------
    phoneme : str
        A canonical phoneme (see :mod:`dam_live.phonemes`), e.g. ``"AA"`` or
        ``"sil"``. Sources that speak IPA or visemes convert first.
    start : float
        Onset in seconds.
    end : float or None
        Offset in seconds, or ``None`` for an onset-only event (Azure,
        Polly): its end is the next event's onset.
    """

    phoneme: str
    start: float
    end: float | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.phoneme, str) or not self.phoneme:
            raise EventError(f"phoneme must be a non-empty string, got {self.phoneme!r}")
        start = _as_time("start", self.start)
        object.__setattr__(self, "start", start)
        if self.end is not None:
            end = _as_time("end", self.end)
            if not end > start:
                raise EventError(
                    f"event {self.phoneme!r}: end ({end!r}) must be after start ({start!r})"
                )
            object.__setattr__(self, "end", end)

    @property
    def duration(self) -> float | None:
        """``end - start`` in seconds, or ``None`` for an onset-only event."""
        return None if self.end is None else self.end - self.start


def _as_time(field: str, value: object) -> float:
    if isinstance(value, bool):
        raise EventError(f"{field} must be a number of seconds, got {value!r}")
    try:
        seconds = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise EventError(f"{field} must be a number of seconds, got {value!r}") from None
    if not math.isfinite(seconds):
        raise EventError(f"{field} must be finite, got {value!r}")
    return seconds
