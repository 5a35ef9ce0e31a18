"""Offline synthesis: a whole timed phoneme sequence to frames.

The text front end of ``dam-live synth --text`` (words to timed phonemes)
is :mod:`dam_live.sources.text`.
"""

from __future__ import annotations

import logging
from typing import Sequence

import numpy as np

from .errors import DamLiveError, EventError
from .events import PhonemeEvent
from .kernels import evaluate_block, limit_block
from .model import DamModel
from .timeline import Instances, instances_from_events

__all__ = [
    "synthesize",
    "evaluate_instances",
    "frame_times",
]

logger = logging.getLogger(__name__)


def frame_times(duration: float, fps: float, *, start: float = 0.0) -> np.ndarray:
    """Frame times ``start, start + 1/fps, ...`` up to and including *duration*.

    Times are computed as ``start + i / fps`` (no accumulated rounding).
    """
    if not fps > 0:
        raise DamLiveError(f"fps must be > 0, got {fps!r}")
    count = int(np.floor((duration - start) * fps + 1e-9)) + 1
    return start + np.arange(max(count, 0), dtype=np.float64) / fps


def evaluate_instances(
    model: DamModel, instances: Instances, times: np.ndarray, *, fade_length: float = 0.0
) -> np.ndarray:
    """Frames [shape=(T, C)] at sorted *times* from explicit instances (numba),
    speed-limited in time order when the model has a ``max_speed``."""
    times = np.ascontiguousarray(times, dtype=np.float64)
    if times.ndim != 1:
        raise EventError(f"times must be one-dimensional, got shape {times.shape}")
    if times.size > 1 and np.any(np.diff(times) < 0):
        raise EventError("times must be sorted (non-decreasing)")
    if not np.all(np.isfinite(times)):
        raise EventError("times must be finite")
    out = np.empty((times.size, model.n_channels))
    evaluate_block(
        model.kernel_args(), times, np.ascontiguousarray(instances.cls, np.int32),
        np.ascontiguousarray(instances.mu), np.ascontiguousarray(instances.dur),
        np.ascontiguousarray(instances.dspan), np.ascontiguousarray(instances.fade), float(fade_length), out,
    )
    if model.max_speed is not None and times.size:
        limit_block(times, out, model.max_speed, np.full(1, np.nan), np.zeros(model.n_channels))
    return out


def synthesize(
    model: DamModel, events: Sequence[PhonemeEvent], times: np.ndarray, *, strict: bool = True
) -> np.ndarray:
    """Evaluate *model* on a whole event sequence at *times*.

    Parameters
    ----------
    model : DamModel
    events : sequence of PhonemeEvent
        In time order; the policy of :mod:`dam_live.timeline` applies
        (gaps filled with silence, onset-only events closed by the next onset).
    times : np.ndarray [shape=(T,), seconds, sorted]
    strict : bool
        Raise EventError on overlapping events (else clip or drop them).

    Returns
    -------
    np.ndarray [shape=(T, C)] control signals, columns in ``model.channels`` order.
    """
    return evaluate_instances(model, instances_from_events(model, events, strict=strict), times)
