"""From timed phoneme events to the phoneme instances the evaluators use.

This is where the event policy lives, shared by the offline path
(:func:`instances_from_events`) and the streaming evaluator:

- Events are in time order and do not overlap. An event that starts less
  than :data:`OVERLAP_TOLERANCE` before the previous end is clipped to it;
  anything earlier is an :class:`~dam_live.errors.EventError` (strict) or a
  counted drop.
- A gap longer than :data:`GAP_TOLERANCE` between two events of one
  utterance is filled with a silence instance, as an aligner would write it.
- An onset-only event (``end=None``) ends at the next event's onset; the last
  one ends after the model's mean duration of its phoneme.
- An instance's centre is shifted earlier by the model's ``lead``; its span
  duration is :meth:`DamModel.span_duration` of its duration
  (``min(duration, model.duration_cap)`` unless the model says otherwise).
- The silences before an utterance's first speech (:func:`leading_silences`)
  take the model's leading-silence class; the streaming evaluator applies
  the same rule as events arrive.
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import numpy as np

from .errors import EventError
from .events import PhonemeEvent
from .model import DamModel
from .phonemes import SILENCE, canonical

__all__ = ["Instances", "instances_from_events", "leading_silences", "GAP_TOLERANCE", "OVERLAP_TOLERANCE"]

#: Gaps up to this many seconds between events are closed, not filled.
GAP_TOLERANCE = 1e-3
#: Overlaps up to this many seconds are clipped silently (rounding in sources).
OVERLAP_TOLERANCE = 1e-3


class Instances(NamedTuple):
    """Phoneme instances as a structure of arrays, all [shape=(N,)].

    cls : int32, animeme class: index into model.classes plus K times the
        context group (DamModel.animeme_class; the class itself without context)
    mu : float64, centre in seconds (lead applied)
    dur : float64, duration in seconds (for the normalised time u)
    dspan : float64, span duration in seconds (the capped duration; see DamModel.span_duration)
    fade : float64, time the interrupt fade starts (+inf: never)
    """

    cls: np.ndarray
    mu: np.ndarray
    dur: np.ndarray
    dspan: np.ndarray
    fade: np.ndarray

    @staticmethod
    def empty() -> "Instances":
        f = np.empty(0, np.float64)
        return Instances(np.empty(0, np.int32), f, f.copy(), f.copy(), f.copy())


def resolve_segments(
    model: DamModel, events: Sequence[PhonemeEvent], *, strict: bool = True
) -> tuple[list[tuple[str, float, float]], dict[str, int]]:
    """Apply the event policy: (phoneme, start, end) segments plus counters."""
    counters = {"clipped": 0, "dropped_overlap": 0, "gaps_filled": 0}
    segments: list[tuple[str, float, float]] = []
    pending: list[PhonemeEvent] = list(events)
    for i, event in enumerate(pending):
        phoneme = canonical(event.phoneme)
        start, end = event.start, event.end
        if end is None:
            end = pending[i + 1].start if i + 1 < len(pending) else start + model.mean_duration(phoneme)
            if not end > start:
                if strict:
                    raise EventError(f"event {i} ({phoneme!r} at {start!r} s): the next onset is not later")
                counters["dropped_overlap"] += 1
                continue
        if segments:
            last_end = segments[-1][2]
            if start < last_end - OVERLAP_TOLERANCE:
                if strict:
                    raise EventError(
                        f"event {i} ({phoneme!r} at {start!r} s) starts before the previous "
                        f"event ends ({last_end!r} s): events must be in time order, not overlapping"
                    )
                if end <= last_end + OVERLAP_TOLERANCE:
                    counters["dropped_overlap"] += 1
                    continue
                counters["clipped"] += 1
                start = last_end
            elif start < last_end:
                start = last_end
            elif start > last_end + GAP_TOLERANCE:
                segments.append((SILENCE, last_end, start))
                counters["gaps_filled"] += 1
            else:
                start = last_end
            if end - start < 1e-6:
                counters["dropped_overlap"] += 1
                continue
        segments.append((phoneme, start, end))
    return segments, counters


def leading_silences(segments: Sequence[tuple[str, float, float]]) -> np.ndarray:
    """bool [shape=(N,)]: the segments before the first speech (all silences)."""
    speech = next((i for i, (phoneme, _, _) in enumerate(segments) if phoneme != SILENCE), len(segments))
    return np.arange(len(segments)) < speech


def instances_from_segments(model: DamModel, segments: Sequence[tuple[str, float, float]]) -> Instances:
    """Instance arrays for resolved (phoneme, start, end) segments.

    Silences before the first speech segment take the model's leading
    silence class (:attr:`DamModel.lead_class`); ``cls`` is the animeme
    class, which with context animemes depends on the segment before
    (:meth:`DamModel.animeme_class`)."""
    n = len(segments)
    cls = np.empty(n, np.int32)
    start = np.empty(n)
    end = np.empty(n)
    leading = leading_silences(segments)
    previous = -1
    for i, (phoneme, s, e) in enumerate(segments):
        k = model.lead_class if leading[i] else model.class_of(phoneme)
        cls[i] = model.animeme_class(k, previous)
        previous = k
        start[i], end[i] = s, e
    dur = end - start
    mu = 0.5 * (start + end) - model.lead
    dspan = np.asarray(model.span_duration(dur), np.float64)
    return Instances(cls, mu, dur, dspan, np.full(n, np.inf))


def instances_from_events(
    model: DamModel, events: Sequence[PhonemeEvent], *, strict: bool = True
) -> Instances:
    """Offline: all instances of a whole event sequence (see the module policy)."""
    segments, _ = resolve_segments(model, events, strict=strict)
    return instances_from_segments(model, segments)
