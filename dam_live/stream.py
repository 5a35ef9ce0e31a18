"""The streaming DAM evaluator: sans-I/O, time is always an argument.

Call order::

    ev = StreamingEvaluator(model)
    ev.push(PhonemeEvent("HH", 0.20, 0.26))     # as events become known
    frames = ev.frames(times)                   # any time, times sorted
    ev.watermark                                # frames before this are final

It keeps a sliding window of the phoneme instances that can still
influence a frame: instances are dropped (in batches, when the window is
half full) once frames have been asked for past their truncated support,
so memory stays bounded over an unbounded stream (``capacity`` instances
at most). Frames before
:attr:`~StreamingEvaluator.watermark` equal the offline evaluation of the
whole sequence (:func:`dam_live.synth.synthesize`); later frames are
provisional, because phonemes still to come reach back by the model's
truncated span. A model with a speed limit (``max_speed``) limits each
frame against the frame asked for before it, so the equality holds for the
same frame times (as a frame clock asks for them); :meth:`reset` starts
the limit afresh, an interrupt does not.

Event policy (as :mod:`dam_live.timeline`, applied incrementally):

- events arrive in time order; an onset-only event (``end=None``) stays
  *open* until the next onset closes it, and meanwhile lasts at least its
  mean duration and at least up to the latest requested frame;
- an event starting before the previous end by more than 1 ms, or an onset
  not after the open event's onset, goes back in time: ``strict=True``
  raises EventError, ``strict=False`` clips it (when it reaches past the
  previous end) or drops it, logged and counted in :attr:`stats`;
- a gap between events is filled with silence, except at the start of an
  utterance (the first event, or the first after :meth:`interrupt`);
- an event that arrives after frames in its reach were already requested
  is used, and counted as ``late`` (those frames cannot be taken back);
- frames requested before the retained window (time going backwards past
  pruned instances) raise EventError when strict, else are counted.

:meth:`interrupt` (barge-in) fades every current animeme to the rest pose
over ``fade_length`` seconds with a smoothstep, then forgets them; the
next event starts a new utterance. :meth:`reset` forgets everything.
"""

from __future__ import annotations

import logging
import math
from typing import Iterable, Literal, Sequence

import numpy as np

from .errors import DamLiveError, EventError
from .events import PhonemeEvent
from .kernels import evaluate_block, evaluate_streams, limit_block, limit_streams
from .model import DamModel
from .phonemes import SILENCE, PhonemeMapper
from .timeline import GAP_TOLERANCE, OVERLAP_TOLERANCE

__all__ = ["StreamingEvaluator", "StreamBank"]

logger = logging.getLogger(__name__)

_COUNTERS = (
    "events",
    "clipped",
    "dropped_backwards",
    "dropped_invalid",
    "dropped_overflow",
    "unknown_phonemes",
    "gaps_filled",
    "late",
    "frames_before_window",
    "interrupts",
)


# Per instance (rows of length capacity) and per stream (length-1 views), so a
# bank can hold many streams in 2-D arrays that one kernel call reads.
_INSTANCE_FIELDS = ("cls", "mu", "dur", "dspan", "fade", "start", "end", "until")
_STREAM_FIELDS = ("count", "open", "latest", "fade_until", "limit_time")
# Per stream, a row of C: the last frame given out (the model's speed limit starts from it).
_FRAME_FIELDS = ("limit_frame",)


def _allocate(n_streams: int, capacity: int, n_channels: int) -> dict:
    arrays = {k: np.zeros((n_streams, capacity)) for k in _INSTANCE_FIELDS}
    arrays["cls"] = np.zeros((n_streams, capacity), np.int32)
    arrays["until"][:] = np.inf  # empty slots never need pruning
    arrays["count"] = np.zeros(n_streams, np.int32)
    arrays["open"] = np.full(n_streams, -1, np.int32)
    arrays["latest"] = np.full(n_streams, -np.inf)
    arrays["fade_until"] = np.full(n_streams, np.inf)
    arrays["limit_time"] = np.full(n_streams, np.nan)  # NaN: no frame given out yet
    arrays["limit_frame"] = np.zeros((n_streams, n_channels))
    return arrays


class _Slots:
    """Instance storage: 1-D arrays of length capacity (views into a bank's rows)."""

    __slots__ = _INSTANCE_FIELDS + _STREAM_FIELDS + _FRAME_FIELDS

    def __init__(self, capacity: int, n_channels: int, arrays: dict | None = None) -> None:
        if arrays is None:
            arrays = _allocate(1, capacity, n_channels)
            arrays = {k: (v[0:1] if k in _STREAM_FIELDS else v[0]) for k, v in arrays.items()}
        for name in self.__slots__:
            setattr(self, name, arrays[name])


class StreamingEvaluator:
    """Incremental DAM evaluation of one stream of timed phonemes.

    Parameters
    ----------
    model : DamModel
    strict : bool, default True
        Raise on events that go back in time and on frame requests before
        the retained window; when False they are clipped, dropped or
        evaluated anyway, logged once per kind and counted in :attr:`stats`.
        Unknown phonemes follow *on_unknown*.
    on_unknown : {"raise", "fallback"}, default "raise"
        An unknown phoneme symbol raises PhonemeError, or becomes silence
        (counted as ``unknown_phonemes``).
    fade_length : float, default 0.15
        Seconds over which :meth:`interrupt` returns to the rest pose.
    capacity : int, default 256
        Most instances held at once. Pushing far ahead of the frames asked
        for fills it: then EventError (strict) or a counted drop.
    """

    def __init__(
        self,
        model: DamModel,
        *,
        strict: bool = True,
        on_unknown: Literal["raise", "fallback"] = "raise",
        fade_length: float = 0.15,
        capacity: int = 256,
        _slots: _Slots | None = None,
    ) -> None:
        if not (isinstance(capacity, int) and capacity >= 4):
            raise DamLiveError(f"capacity must be an integer >= 4, got {capacity!r}")
        if not (math.isfinite(fade_length) and fade_length >= 0):
            raise DamLiveError(f"fade_length must be >= 0 seconds, got {fade_length!r}")
        self.model = model
        self.strict = strict
        self.fade_length = float(fade_length)
        self.capacity = capacity
        self._mapper = PhonemeMapper(on_unknown=on_unknown)
        self._args = model.kernel_args()
        before, after = model.span_arrays()
        # Per class: how far past its centre an instance reaches, in span durations,
        # plus the latest dominance centre offset (seconds).
        self._class_reach = model.truncation * np.maximum(before.max(axis=1), after.max(axis=1))
        self._class_shift = np.maximum(model.offset_array().max(axis=1), 0.0)
        # How far before a future event's onset it can influence frames.
        self._reach_back = model.anticipation()
        # How far after its end an instance can still influence frames (its carry-over window).
        self._carry = math.inf if model.carryover_limit is None else model.carryover_limit
        self._slots = _slots if _slots is not None else _Slots(capacity, model.n_channels)
        self._max_speed = model.max_speed
        self._prune_at = max(2, capacity // 2)
        self._warned: set[str] = set()
        self._one_time = np.empty(1)  # buffers of frame(t), the per-tick hot path
        self._one_frame = np.empty((1, model.n_channels))
        self.stats: dict[str, int] = dict.fromkeys(_COUNTERS, 0)
        self.reset()

    # -- state -------------------------------------------------------------
    def reset(self) -> None:
        """Forget every event and every requested time (counters are kept)."""
        self._slots.count[0] = 0
        self._slots.until[:] = math.inf
        self._open = -1
        self._open_min_end = 0.0
        self._last_end: float | None = None
        self._known_until = -math.inf
        self._fill_gap = False
        self._spoken = False  # a silence is leading until the utterance's first speech
        self._previous = -1  # class of the utterance's latest instance (context animemes), -1: none
        self._horizon = -math.inf
        self._latest = -math.inf
        self._fade_until = math.inf
        self._slots.limit_time[0] = math.nan  # the next frame starts the speed limit afresh

    # Stream scalars live in the slot arrays so that a StreamBank can read
    # and update them for all streams at once.
    @property
    def _open(self) -> int:
        """Slot index of the open (onset-only) event, or -1."""
        return int(self._slots.open[0])

    @_open.setter
    def _open(self, index: int) -> None:
        self._slots.open[0] = index

    @property
    def _latest(self) -> float:
        """Latest frame time asked for."""
        return float(self._slots.latest[0])

    @_latest.setter
    def _latest(self, t: float) -> None:
        self._slots.latest[0] = t

    @property
    def _fade_until(self) -> float:
        """When the current interrupt fade ends (+inf: no fade pending)."""
        return float(self._slots.fade_until[0])

    @_fade_until.setter
    def _fade_until(self, t: float) -> None:
        self._slots.fade_until[0] = t

    @property
    def has_open_event(self) -> bool:
        """An onset-only event is still open (the next onset or an end closes it)."""
        return self._open >= 0

    @property
    def active(self) -> int:
        """Number of instances in the window."""
        return int(self._slots.count[0])

    @property
    def watermark(self) -> float:
        """Frames at times before this can no longer change (seconds; -inf
        before any event). Events still to come start at or after the last
        known time and reach back by the model's truncated span."""
        return self._known_until - self._reach_back

    @property
    def horizon(self) -> float:
        """Earliest time frames can still be evaluated exactly."""
        return self._horizon

    # -- input -------------------------------------------------------------
    def push(self, event: PhonemeEvent) -> bool:
        """Add one event; returns False if it was dropped (non-strict)."""
        if not isinstance(event, PhonemeEvent):
            return self._reject("dropped_invalid", f"expected a PhonemeEvent, got {type(event).__name__}")
        before = self._mapper.unknown_total
        phoneme = self._mapper.canonical(event.phoneme)
        if self._mapper.unknown_total != before:
            self.stats["unknown_phonemes"] += 1
        start, end = event.start, event.end
        slots = self._slots

        if self._open >= 0:
            open_start = slots.start[self._open]
            if not start > open_start + 1e-6:
                return self._reject(
                    "dropped_backwards",
                    f"onset {start!r} s of {phoneme!r} is not after the open event's onset {open_start!r} s",
                )
            self._close_open(start)

        if self._last_end is not None:
            last_end = self._last_end
            if start < last_end - OVERLAP_TOLERANCE:
                if end is not None and end <= last_end + OVERLAP_TOLERANCE:
                    return self._reject(
                        "dropped_backwards",
                        f"event {phoneme!r} [{start!r}, {end!r}] s ends before the previous event ends ({last_end!r} s)",
                    )
                if self.strict:
                    raise EventError(
                        f"event {phoneme!r} starts at {start!r} s, before the previous event ends "
                        f"({last_end!r} s): events must be in time order, not overlapping"
                    )
                self._count("clipped", f"event {phoneme!r} overlapped the previous one: clipped")
                start = last_end
            elif start > last_end + GAP_TOLERANCE:
                if self._fill_gap:
                    if not self._insert(SILENCE, last_end, start, closed=True):
                        return False
                    self.stats["gaps_filled"] += 1
            else:
                start = last_end
            if end is not None and end - start < 1e-6:
                return self._reject("dropped_backwards", f"event {phoneme!r} has no duration left after clipping")

        if start - self._reach_back < self._latest:
            # Normal when the lookahead is shorter than the model's reach:
            # counted, logged at debug level only.
            self.stats["late"] += 1
        if end is None:
            self._open_min_end = start + self.model.mean_duration(phoneme)
            provisional = max(self._open_min_end, self._latest)
            if not self._insert(phoneme, start, provisional, closed=False):
                return False
            self._known_until = start
        else:
            if not self._insert(phoneme, start, end, closed=True):
                return False
            self._last_end = end
            self._known_until = end
        self._fill_gap = True
        self.stats["events"] += 1
        return True

    def push_many(self, events: Iterable[PhonemeEvent]) -> int:
        """Push events in order; returns how many were accepted."""
        return sum(1 for event in events if self.push(event))

    def end_utterance(self, t: float) -> None:
        """Close an open onset-only event at time *t* (the utterance ended)."""
        if self._open >= 0:
            t = float(t)
            if t > self._slots.start[self._open] + 1e-6:
                self._close_open(t)
                self._known_until = t

    def interrupt(self, t: float) -> None:
        """Barge-in at time *t*: fade every current animeme to the rest pose
        over ``fade_length`` seconds, then forget them. The next event starts
        a new utterance and must not start before *t*."""
        t = float(t)
        if not math.isfinite(t):
            raise EventError(f"interrupt time must be finite, got {t!r}")
        slots = self._slots
        n = int(slots.count[0])
        if self._open >= 0:
            # Freeze the open event where it is now.
            self._open = -1
        np.minimum(slots.fade[:n], t, out=slots.fade[:n])
        self._last_end = t
        self._fill_gap = False
        self._spoken = False
        self._previous = -1
        self._known_until = max(self._known_until, t)
        end = t + self.fade_length
        self._fade_until = end if math.isinf(self._fade_until) else max(self._fade_until, end)
        self.stats["interrupts"] += 1

    # -- output ------------------------------------------------------------
    def frames(self, times: Sequence[float] | np.ndarray) -> np.ndarray:
        """Frames [shape=(T, C)] at sorted *times* (seconds)."""
        times = np.ascontiguousarray(times, dtype=np.float64)
        if times.ndim != 1 or times.size == 0:
            raise EventError(f"times must be a non-empty 1-D array, got shape {times.shape}")
        if not np.all(np.isfinite(times)):
            raise EventError("frame times must be finite (got NaN or infinity)")
        if times.size > 1 and np.any(np.diff(times) < 0):
            raise EventError("frame times must be sorted")
        self._advance(float(times[0]), float(times[-1]))
        out = np.empty((times.size, self.model.n_channels))
        self._evaluate(times, out)
        return out

    def frame(self, t: float) -> np.ndarray:
        """The frame [shape=(C,)] at time *t* (seconds)."""
        t = float(t)
        if not math.isfinite(t):
            raise EventError(f"frame time must be finite, got {t!r}")
        self._advance(t, t)
        self._one_time[0] = t
        self._evaluate(self._one_time, self._one_frame)
        return self._one_frame[0].copy()

    # -- internals -----------------------------------------------------------
    def _evaluate(self, times: np.ndarray, out: np.ndarray) -> None:
        s, n = self._slots, int(self._slots.count[0])
        evaluate_block(
            self._args, times, s.cls[:n], s.mu[:n], s.dur[:n], s.dspan[:n], s.fade[:n], self.fade_length, out
        )
        if self._max_speed is not None:
            limit_block(times, out, self._max_speed, s.limit_time, s.limit_frame)

    def _advance(self, first: float, last: float) -> None:
        """Bookkeeping before evaluating frames in [first, last]."""
        if first < self._horizon - 1e-9:
            if self.strict:
                raise EventError(
                    f"frame at {first!r} s is before the retained window (from {self._horizon!r} s): "
                    f"frames cannot be asked for after the animemes they need were dropped"
                )
            self._count("frames_before_window", f"frame at {first!r} s is before the retained window")
        # Prune in batches, when the window is half full or a fade has ended:
        # instances past their support add nothing (the kernels skip them),
        # so keeping a few longer only costs memory, which stays bounded.
        if self._slots.count[0] >= self._prune_at or first >= self._fade_until:
            self._prune(first)
        if last > self._latest:
            self._latest = last
            if self._open >= 0 and last > self._slots.end[self._open]:
                self._set(self._open, self._slots.start[self._open], last)

    def _prune(self, t: float) -> None:
        s = self._slots
        n = int(s.count[0])
        if n == 0:
            return
        dead = s.until[:n] < t
        if t >= self._fade_until:
            dead |= np.isfinite(s.fade[:n])  # faded out: nothing left to add
            self._fade_until = math.inf
        if self._open >= 0:
            dead[self._open] = False
        if not dead.any():
            return
        self._horizon = max(self._horizon, float(np.max(np.where(dead, np.minimum(s.until[:n], t), -np.inf))))
        keep = ~dead
        kept = int(keep.sum())
        if self._open >= 0:
            self._open = int(np.count_nonzero(keep[: self._open]))
        for name in _INSTANCE_FIELDS:
            array = getattr(s, name)
            array[:kept] = array[:n][keep]
        s.until[kept:n] = math.inf
        s.count[0] = kept

    def _set(self, i: int, start: float, end: float) -> None:
        s, model = self._slots, self.model
        s.start[i], s.end[i] = start, end
        duration = end - start
        s.dur[i] = duration
        s.mu[i] = 0.5 * (start + end) - model.lead
        s.dspan[i] = model.span_duration(duration)
        k = s.cls[i] % model.n_classes  # the animeme class's class: its dominance
        # A long phoneme's plateau holds the peak for its middle stretch: the
        # dominance's tail starts that much later (as in the kernels' _plateau_tau).
        held = 0.5 * min(duration - model.duration_cap, model.plateau) if duration > model.duration_cap else 0.0
        s.until[i] = min(s.mu[i] + self._class_shift[k] + self._class_reach[k] * s.dspan[i] + held, end + self._carry)

    def _close_open(self, end: float) -> None:
        i = self._open
        self._open = -1
        self._set(i, self._slots.start[i], end)
        self._last_end = end
        self._known_until = end

    def _insert(self, phoneme: str, start: float, end: float, *, closed: bool) -> bool:
        s = self._slots
        n = int(s.count[0])
        if n >= self.capacity:
            self._prune(self._latest)
            n = int(s.count[0])
            if n >= self.capacity:
                return self._reject(
                    "dropped_overflow",
                    f"window full ({self.capacity} instances): events are pushed far ahead of the frames "
                    f"asked for; raise capacity or ask for frames",
                )
        mu = 0.5 * (start + end) - self.model.lead
        # Keep centres sorted; events come in time order, so mostly at the end.
        i = n if n == 0 or mu >= s.mu[n - 1] else int(np.searchsorted(s.mu[:n], mu, side="right"))
        if i < n:
            for name in _INSTANCE_FIELDS:
                array = getattr(s, name)
                array[i + 1 : n + 1] = array[i:n].copy()
            if self._open >= i:
                self._open += 1
        if phoneme == SILENCE and not self._spoken:
            k = self.model.lead_class  # a silence before any speech of this utterance
        else:
            k = self.model.class_of(phoneme)
            self._spoken = self._spoken or phoneme != SILENCE
        # Events come in time order, so the previous instance is the one pushed before.
        s.cls[i] = self.model.animeme_class(k, self._previous)
        self._previous = k
        s.fade[i] = math.inf
        self._set(i, start, end)
        s.count[0] = n + 1
        if not closed:
            self._open = i
        return True

    def _count(self, counter: str, message: str) -> None:
        self.stats[counter] += 1
        if counter not in self._warned:
            self._warned.add(counter)
            logger.warning("%s (further cases are only counted, in stats[%r])", message, counter)

    def _reject(self, counter: str, message: str) -> bool:
        if self.strict:
            raise EventError(message)
        self._count(counter, message)
        return False


class StreamBank:
    """Many streams sharing one model, evaluated together in one kernel call.

    ``bank[i]`` is the :class:`StreamingEvaluator` of stream *i*: push
    events to it as usual. :meth:`tick` evaluates every stream at once (the
    server case: one frame per stream per clock tick).

    Parameters
    ----------
    model : DamModel
    n_streams : int
    capacity : int, default 64
        Instances per stream.
    **options
        Passed to each StreamingEvaluator (strict, on_unknown, fade_length).
    """

    def __init__(self, model: DamModel, n_streams: int, *, capacity: int = 64, **options) -> None:
        if not (isinstance(n_streams, int) and n_streams >= 1):
            raise DamLiveError(f"n_streams must be a positive integer, got {n_streams!r}")
        self.model = model
        self._arrays = _allocate(n_streams, capacity, model.n_channels)
        self.streams = [
            StreamingEvaluator(
                model,
                capacity=capacity,
                _slots=_Slots(
                    capacity,
                    model.n_channels,
                    {k: (v[i : i + 1] if k in _STREAM_FIELDS else v[i]) for k, v in self._arrays.items()},
                ),
                **options,
            )
            for i in range(n_streams)
        ]
        self._args = model.kernel_args()
        self._prune_at = self.streams[0]._prune_at
        self._out = np.empty((n_streams, model.n_channels))

    def __len__(self) -> int:
        return len(self.streams)

    def __getitem__(self, index: int) -> StreamingEvaluator:
        return self.streams[index]

    def tick(self, times: float | np.ndarray) -> np.ndarray:
        """Evaluate stream i at ``times[i]`` (or every stream at one time).

        Returns a view [shape=(S, C)] that the next tick overwrites.
        """
        times = np.array(np.broadcast_to(np.asarray(times, np.float64), (len(self.streams),)))
        if not np.all(np.isfinite(times)):
            raise EventError("tick times must be finite")
        arrays = self._arrays
        # Python bookkeeping only for the streams that need it this tick:
        # something to prune, an open event to extend, or a fade that ended.
        need = (arrays["count"] >= self._prune_at) | (arrays["open"] >= 0) | (times >= arrays["fade_until"])
        for i in np.flatnonzero(need):
            self.streams[i]._advance(float(times[i]), float(times[i]))
        np.maximum(arrays["latest"], times, out=arrays["latest"])
        evaluate_streams(
            self._args, times, arrays["count"], arrays["cls"], arrays["mu"], arrays["dur"], arrays["dspan"],
            arrays["fade"], self.streams[0].fade_length, self._out,
        )
        if self.model.max_speed is not None:
            limit_streams(times, self._out, self.model.max_speed, arrays["limit_time"], arrays["limit_frame"])
        return self._out
