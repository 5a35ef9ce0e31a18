"""The ``@njit(inline="always")`` helpers of the kernels.

Inlined into the kernels of :mod:`._streaming`, :mod:`._training` and :mod:`._baselines` at
their compilation (never called from Python): the dominance shape (both
families), the interrupt fade, one instance's animeme accumulation and the
frame's output form (streaming), and the Cohen-Massaro exponent (training).

numba's on-disk cache follows the file of each cached kernel, not the files
of what it inlines: after editing this module, touch ``_streaming.py`` and
``_training.py`` and ``_baselines.py`` (or delete their ``__pycache__``) so the cached kernels
are compiled again.
"""

from __future__ import annotations

import math

from numba import njit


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
def _dominance(dt, span, laplace):
    """Unweighted dominance at dt from the centre: Gaussian, or exponential (Laplace)."""
    if laplace:
        return math.exp(-abs(dt) / span)
    return math.exp(-(dt * dt) / (2.0 * span * span))


@njit(cache=True, inline="always")
def _accumulate(t, k, mu, dur, dspan, g, coef, span_before, span_after, weight, truncation,
                shared_span, hold_ends, laplace, acc, numerator, denominator):
    """Add one instance's dominance-weighted animeme at time t."""
    dt = t - mu
    n_coef = coef.shape[1]
    n_channels = coef.shape[2]
    if shared_span:
        # One span (per side) for every channel: test the truncation before any work.
        span = (span_before[k, 0] if dt <= 0.0 else span_after[k, 0]) * dspan
        if abs(dt) > truncation * span:
            return
    u = dt / dur
    if hold_ends:
        u = min(max(u, -0.5), 0.5)
    # Horner, vectorised over channels: acc = A_k(u).
    for c in range(n_channels):
        acc[c] = coef[k, n_coef - 1, c]
    for m in range(n_coef - 2, -1, -1):
        for c in range(n_channels):
            acc[c] = acc[c] * u + coef[k, m, c]
    if shared_span:
        e = _dominance(dt, span, laplace)
        for c in range(n_channels):
            d = weight[k, c] * e
            numerator[c] += g * d * acc[c]
            denominator[c] += d
    else:
        for c in range(n_channels):
            if dt <= 0.0:
                span = span_before[k, c] * dspan
            else:
                span = span_after[k, c] * dspan
            if abs(dt) <= truncation * span:
                d = weight[k, c] * _dominance(dt, span, laplace)
                numerator[c] += g * d * acc[c]
                denominator[c] += d


@njit(cache=True, inline="always")
def _finish(rest, numerator, denominator, epsilon, normalised, out_row):
    for c in range(rest.shape[0]):
        if normalised:
            out_row[c] = rest[c] + numerator[c] / (epsilon + denominator[c])
        else:
            out_row[c] = rest[c] + numerator[c]


@njit(cache=True, inline="always")
def _cm_exponent(tau, theta, power):
    """Cohen-Massaro exponent at tau = t - mu - offset: ``(e, de)`` with
    e = theta |tau|**power and de = d(e)/d(offset)."""
    x = abs(tau)
    if power == 1.0:
        e = theta * x
        de = -theta if tau > 0.0 else (theta if tau < 0.0 else 0.0)
    else:
        xp = x**power
        e = theta * xp
        de = 0.0 if x == 0.0 else -theta * power * xp / tau
    return e, de
