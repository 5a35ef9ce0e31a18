"""The evaluation kernels: per-frame, explicit signatures, ``cache=True``.

Private: :mod:`dam_live.kernels.streaming` validates their arguments.
Explicit signatures compile them when this module is imported (or load
them from the on-disk cache), never during a frame. The two evaluation
kernels may fuse a multiply and an add (``fastmath={"contract"}``: 15 %
faster, results within a rounding of the separate operations); no other
fast-math liberty, since infinities mean "no window" and "no fade". The argument
convention is in the docstring of :mod:`dam_live.kernels`.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ._shared import _accumulate, _fade_weight, _finish

#: The model's part of both signatures, in the order of
#: :class:`dam_live.model.KernelArgs`: coef, span_before, span_after,
#: weight, offset, power, cut, scale, truncation, epsilon, reach,
#: normalised, shared_span, clamp, lead, window, min_duration, duration_cap,
#: plateau, hold, rest.
_MODEL_TYPES = (
    "float64[:, :, ::1], float64[:, ::1], float64[:, ::1], float64[:, ::1], float64[:, ::1], float64[::1], "
    "float64[::1], float64[::1], float64, float64, float64, boolean, boolean, float64, float64, float64[::1], "
    "float64, float64, float64, float64[::1], float64[::1]"
)
_BLOCK_SIGNATURE = (
    "void(float64[::1], int32[::1], float64[::1], float64[::1], float64[::1], float64[::1], "
    f"float64, {_MODEL_TYPES}, float64[:, ::1])"
)
_STREAMS_SIGNATURE = (
    "void(float64[::1], int32[::1], int32[:, ::1], float64[:, ::1], float64[:, ::1], "
    f"float64[:, ::1], float64[:, ::1], float64, {_MODEL_TYPES}, float64[:, ::1])"
)


@njit(_BLOCK_SIGNATURE, cache=True, error_model="numpy", fastmath={"contract"})
def _evaluate_block(times, cls, mu, dur, dspan, fade, fade_length, coef, span_before, span_after, weight,
                    offset, power, cut, scale, truncation, epsilon, reach, normalised, shared_span, clamp, lead,
                    window, min_duration, duration_cap, plateau, hold, rest, out):
    """Frames at sorted *times* of one stream into out (T, C).

    Instances are sorted by centre; a moving lower pointer skips the ones
    more than *reach* before the frame.
    """
    n_channels = coef.shape[2]
    n = mu.shape[0]
    acc = np.empty(n_channels)
    numerator = np.empty(n_channels)
    denominator = np.empty(n_channels)
    lo = 0
    for i in range(times.shape[0]):
        t = times[i]
        while lo < n and mu[lo] < t - reach:
            lo += 1
        numerator[:] = 0.0
        denominator[:] = 0.0
        j = lo
        while j < n and mu[j] <= t + reach:
            edge = mu[j] + lead
            half = 0.5 * dur[j]
            if t >= edge + half + window[1] or t <= edge - half - window[0]:
                j += 1  # outside its windows: as in _evaluate_streams
                continue
            g = _fade_weight(t, fade[j], fade_length)
            _accumulate(t, cls[j], mu[j], dur[j], dspan[j], g, normalised, coef, span_before, span_after, weight, offset,
                        power, cut, scale, truncation, shared_span, clamp, lead, window, min_duration,
                        duration_cap, plateau, hold, acc, numerator, denominator)
            j += 1
        _finish(rest, numerator, denominator, epsilon, normalised, out[i])


@njit(_STREAMS_SIGNATURE, cache=True, error_model="numpy", fastmath={"contract"})
def _evaluate_streams(times, counts, cls, mu, dur, dspan, fade, fade_length, coef, span_before,
                      span_after, weight, offset, power, cut, scale, truncation, epsilon, reach, normalised,
                      shared_span, clamp, lead, window, min_duration, duration_cap, plateau, hold, rest, out):
    """One tick of many streams sharing one model: stream s at times[s] from
    its counts[s] instances (sorted by centre) in row s of the instance
    arrays, into out (S, C)."""
    n_channels = coef.shape[2]
    acc = np.empty(n_channels)
    numerator = np.empty(n_channels)
    denominator = np.empty(n_channels)
    for s in range(times.shape[0]):
        t = times[s]
        numerator[:] = 0.0
        denominator[:] = 0.0
        for j in range(counts[s]):
            if mu[s, j] < t - reach:
                continue
            if mu[s, j] > t + reach:
                break  # sorted by centre: the rest are further ahead
            edge = mu[s, j] + lead
            half = 0.5 * dur[s, j]
            if t >= edge + half + window[1] or t <= edge - half - window[0]:
                # Outside its windows (closed, or not yet open): _accumulate would
                # add nothing, but a server's window holds many such instances
                # (they stay until a batch prune) and skipping them here, before
                # the inlined call, makes a tick 3 times faster.
                continue
            g = _fade_weight(t, fade[s, j], fade_length)
            _accumulate(t, cls[s, j], mu[s, j], dur[s, j], dspan[s, j], g, normalised, coef, span_before,
                        span_after, weight, offset, power, cut, scale, truncation, shared_span, clamp, lead,
                        window, min_duration, duration_cap, plateau, hold, acc, numerator, denominator)
        _finish(rest, numerator, denominator, epsilon, normalised, out[s])


@njit(cache=True, inline="always")
def _limit_row(t, row, max_speed, last_time, last_frame):
    """Move *row* (the raw frame at t) at most ``max_speed * |t - last_time|``
    from *last_frame* per channel, then make it the last frame. A NaN
    *last_time* (no frame yet) leaves the row as it is. Returns the new last time."""
    if last_time == last_time:
        step = max_speed * abs(t - last_time)
        for c in range(row.shape[0]):
            d = row[c] - last_frame[c]
            if d > step:
                row[c] = last_frame[c] + step
            elif d < -step:
                row[c] = last_frame[c] - step
    for c in range(row.shape[0]):
        last_frame[c] = row[c]
    return t


@njit("void(float64[::1], float64[:, ::1], float64, float64[::1], float64[::1])", cache=True)
def _limit_block(times, out, max_speed, last_time, last_frame):
    """The speed limit over one stream's frames, in order: row i of *out*
    moves at most ``max_speed * |times[i] - times[i-1]|`` from row i - 1,
    the first from the stream's previous frame (last_time[0], last_frame)."""
    t = last_time[0]
    for i in range(times.shape[0]):
        t = _limit_row(times[i], out[i], max_speed, t, last_frame)
    last_time[0] = t


@njit("void(float64[::1], float64[:, ::1], float64, float64[::1], float64[:, ::1])", cache=True)
def _limit_streams(times, out, max_speed, last_time, last_frame):
    """The speed limit of one tick of many streams: row s of *out* (stream s
    at times[s]) from that stream's previous frame (last_time[s], last_frame[s])."""
    for s in range(times.shape[0]):
        last_time[s] = _limit_row(times[s], out[s], max_speed, last_time[s], last_frame[s])
