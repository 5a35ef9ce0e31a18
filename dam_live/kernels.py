"""All numba kernels of dam_live.

The kernels take only arrays and scalars (structure of arrays, outputs
preallocated by the caller) and do no validation: their public wrappers in
:mod:`dam_live.synth` and :mod:`dam_live.stream` check shapes first. Each
is checked against :func:`dam_live.reference.evaluate_reference` in
``tests/test_kernels.py``.

Shared argument convention (N instances, K classes, M+1 coefficients, C
channels):

- ``cls`` int32 (N,), ``mu``/``dur``/``dspan``/``fade`` float64 (N,),
  instances sorted by ``mu``;
- ``coef`` float64 (K, M+1, C); ``span_before``/``span_after`` float64 (K, C);
- ``truncation``, ``epsilon``, ``reach`` (= truncation * max span *
  duration cap, seconds) and ``fade_length`` scalars;
- ``normalised``: output form; ``shared_span``: every channel of a class
  has the same symmetric span, so one exp per instance serves all channels.

Hot kernels carry explicit signatures, so they compile once at import (and
come from the on-disk cache after the first run); :func:`warm_up` touches
them all, for servers to call before opening sockets.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["evaluate_block", "evaluate_streams", "warm_up"]

_BLOCK_SIGNATURE = (
    "void(float64[::1], int32[::1], float64[::1], float64[::1], float64[::1], float64[::1], "
    "float64, float64[:, :, ::1], float64[:, ::1], float64[:, ::1], float64, float64, float64, "
    "boolean, boolean, float64[::1], float64[:, ::1])"
)
_STREAMS_SIGNATURE = (
    "void(float64[::1], int32[::1], int32[:, ::1], float64[:, ::1], float64[:, ::1], "
    "float64[:, ::1], float64[:, ::1], float64, float64[:, :, ::1], float64[:, ::1], "
    "float64[:, ::1], float64, float64, boolean, boolean, float64[::1], float64[:, ::1])"
)


@njit(cache=True, inline="always")
def _fade_weight(t, fade_start, fade_length):
    if t <= fade_start:
        return 1.0
    if fade_length <= 0.0:
        return 0.0
    x = (t - fade_start) / fade_length
    if x >= 1.0:
        return 0.0
    return 1.0 - x * x * (3.0 - 2.0 * x)


@njit(cache=True, inline="always")
def _accumulate(t, k, mu, dur, dspan, g, coef, span_before, span_after, truncation,
                shared_span, acc, numerator, denominator):
    """Add one instance's dominance-weighted animeme at time t."""
    dt = t - mu
    n_coef = coef.shape[1]
    n_channels = coef.shape[2]
    u = dt / dur
    # Horner, vectorised over channels: acc = A_k(u).
    for c in range(n_channels):
        acc[c] = coef[k, n_coef - 1, c]
    for m in range(n_coef - 2, -1, -1):
        for c in range(n_channels):
            acc[c] = acc[c] * u + coef[k, m, c]
    if shared_span:
        span = span_before[k, 0] * dspan
        if abs(dt) > truncation * span:
            return
        d = math.exp(-(dt * dt) / (2.0 * span * span))
        gd = g * d
        for c in range(n_channels):
            numerator[c] += gd * acc[c]
            denominator[c] += d
    else:
        for c in range(n_channels):
            if dt <= 0.0:
                span = span_before[k, c] * dspan
            else:
                span = span_after[k, c] * dspan
            if abs(dt) <= truncation * span:
                d = math.exp(-(dt * dt) / (2.0 * span * span))
                numerator[c] += g * d * acc[c]
                denominator[c] += d


@njit(cache=True, inline="always")
def _finish(rest, numerator, denominator, epsilon, normalised, out_row):
    for c in range(rest.shape[0]):
        if normalised:
            out_row[c] = rest[c] + numerator[c] / (epsilon + denominator[c])
        else:
            out_row[c] = rest[c] + numerator[c]


@njit(_BLOCK_SIGNATURE, cache=True)
def evaluate_block(times, cls, mu, dur, dspan, fade, fade_length, coef, span_before, span_after,
                   truncation, epsilon, reach, normalised, shared_span, rest, out):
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
            g = _fade_weight(t, fade[j], fade_length)
            _accumulate(t, cls[j], mu[j], dur[j], dspan[j], g, coef, span_before, span_after,
                        truncation, shared_span, acc, numerator, denominator)
            j += 1
        _finish(rest, numerator, denominator, epsilon, normalised, out[i])


@njit(_STREAMS_SIGNATURE, cache=True)
def evaluate_streams(times, counts, cls, mu, dur, dspan, fade, fade_length, coef, span_before,
                     span_after, truncation, epsilon, normalised, shared_span, rest, out):
    """One tick of many streams sharing one model: stream s at times[s] from
    its counts[s] instances in row s of the instance arrays, into out (S, C)."""
    n_channels = coef.shape[2]
    acc = np.empty(n_channels)
    numerator = np.empty(n_channels)
    denominator = np.empty(n_channels)
    for s in range(times.shape[0]):
        t = times[s]
        numerator[:] = 0.0
        denominator[:] = 0.0
        for j in range(counts[s]):
            g = _fade_weight(t, fade[s, j], fade_length)
            _accumulate(t, cls[s, j], mu[s, j], dur[s, j], dspan[s, j], g, coef, span_before,
                        span_after, truncation, shared_span, acc, numerator, denominator)
        _finish(rest, numerator, denominator, epsilon, normalised, out[s])


def warm_up() -> None:
    """Run every kernel once on tiny inputs (compiles or loads the cache)."""
    one = np.ones(1)
    cls = np.zeros(1, np.int32)
    coef = np.zeros((1, 1, 1))
    span = np.ones((1, 1))
    out = np.empty((1, 1))
    evaluate_block(one, cls, one, one, one, one, 0.1, coef, span, span, 3.0, 1e-4, 1.0,
                   False, True, np.zeros(1), out)
    evaluate_streams(one, np.ones(1, np.int32), cls.reshape(1, 1), one.reshape(1, 1),
                     one.reshape(1, 1), one.reshape(1, 1), one.reshape(1, 1), 0.1, coef, span,
                     span, 3.0, 1e-4, True, False, np.zeros(1), out)
