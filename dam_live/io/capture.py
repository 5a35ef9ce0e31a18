"""One training utterance: time-aligned phonemes plus recorded control signals."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..events import PhonemeEvent

__all__ = ["Utterance"]


@dataclass(frozen=True)
class Utterance:
    """A capture of one utterance.

    Attributes
    ----------
    uid : str
        Identifier (the file stem, e.g. ``"bbaf3s"``).
    events : tuple of PhonemeEvent
        Phones in time order, canonical phonemes, each with a start and an
        end in seconds; silence is ``"sil"``.
    times : np.ndarray [shape=(T,), float64, seconds]
        Frame times of the recorded signals, increasing.
    values : np.ndarray [shape=(T, C), float64]
        Recorded control signals (blend-shape weights in [0, 1]).
    channels : tuple of str
        Channel names of the columns of ``values`` (ARKit PascalCase for
        blend shapes, e.g. ``"JawOpen"``).
    """

    uid: str
    events: tuple[PhonemeEvent, ...]
    times: np.ndarray
    values: np.ndarray
    channels: tuple[str, ...]

    def select(self, channels: "list[str] | tuple[str, ...]") -> "Utterance":
        """The same utterance restricted to *channels*, in that order."""
        index = [self.channels.index(c) for c in channels]
        return Utterance(self.uid, self.events, self.times, self.values[:, index], tuple(channels))
