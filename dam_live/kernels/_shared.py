"""The ``@njit(inline="always")`` helpers of the kernels.

Inlined into the kernels of :mod:`._streaming`, :mod:`._training` and :mod:`._baselines` at
their compilation (never called from Python): the dominance shape (both
families), the interrupt fade, one instance's animeme accumulation and the
frame's output form (streaming), and the Cohen-Massaro exponent (training).

numba's on-disk cache follows the file of each cached kernel, not the files
of what it inlines: :mod:`dam_live.kernels` deletes the cached kernels that
are older than this file when it is imported, so they are compiled again.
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
def _window_weight(t, mu, dur, lead, window):
    """The windows of an instance at time t, *window* = (anticipation,
    carry-over) limits in seconds (inf: none). Anticipation: 0 until
    window[0] seconds before its start (``mu + lead - dur / 2``), a
    smoothstep to 1 at the start. Carry-over: 1 until its end (``mu + lead
    + dur / 2``), a smoothstep to 0 window[1] seconds after it."""
    before, after = window[0], window[1]
    w = 1.0
    if before != math.inf:
        open_at = mu + lead - 0.5 * dur - before
        if t <= open_at:
            return 0.0
        x = (t - open_at) / before
        if x < 1.0:
            w = x * x * (3.0 - 2.0 * x)
    if after != math.inf:
        close_at = mu + lead + 0.5 * dur + after
        if t >= close_at:
            return 0.0
        x = (close_at - t) / after
        if x < 1.0:
            w *= x * x * (3.0 - 2.0 * x)
    return w


@njit(cache=True, inline="always")
def _plateau_tau(tau, dur, duration_cap, plateau):
    """tau measured from the edges of a long phoneme's held middle stretch
    (``min(dur - cap, plateau)`` seconds around the centre; 0 inside it)."""
    if plateau == 0.0 or dur <= duration_cap:
        return tau
    half = 0.5 * min(dur - duration_cap, plateau)
    if tau > half:
        return tau - half
    if tau < -half:
        return tau + half
    return 0.0


@njit(cache=True, inline="always")
def _animeme_time(dt, dur, min_duration, hold):
    """The animeme's unclamped time u at dt = t - mu and du/dt.

    ``u = dt / max(dur, min_duration)``, except for a class with a *hold*
    (silences): with S > 0 its animeme plays its first half (u from -1/2
    to 0) over the first S seconds after its start and holds A(0) after;
    with S < 0 it holds A(0) until |S| seconds before its end and plays
    its second half (u from 0 to 1/2) over them. Whatever the silence's
    length, the gestures next to speech (the lips settling after it, the
    breath before it) stay next to speech and a long silence rests.
    """
    if hold > 0.0:
        since = dt + 0.5 * dur  # seconds since the start
        if since < hold:
            return 0.5 * since / hold - 0.5, 0.5 / hold
        return 0.0, 0.0
    if hold < 0.0:
        until = 0.5 * dur - dt  # seconds until the end
        if until < -hold:
            return 0.5 + 0.5 * until / hold, -0.5 / hold
        return 0.0, 0.0
    unit = max(dur, min_duration)
    return dt / unit, 1.0 / unit


#: The vectorised path of :func:`_accumulate` serves truncations up to this
#: many spans (:func:`_exp_neg`'s range); longer ones call libm's exp.
_FAST_REACH = 16.0


@njit(cache=True, inline="always")
def _exp_neg(r):
    """exp(-r) for 0 <= r <= 16 by arithmetic alone, so a loop of it vectorises
    (libm's exp is a call, and numba has no vector maths library here):
    exp(-r / 64) by its Taylor series to degree 12 (truncation error below
    1e-17 on [-1/4, 0]), then squared six times; within 2e-14 relative of exp."""
    x = r * (-1.0 / 64.0)
    y = 1.0 / 479001600.0
    y = y * x + 1.0 / 39916800.0
    y = y * x + 1.0 / 3628800.0
    y = y * x + 1.0 / 362880.0
    y = y * x + 1.0 / 40320.0
    y = y * x + 1.0 / 5040.0
    y = y * x + 1.0 / 720.0
    y = y * x + 1.0 / 120.0
    y = y * x + 1.0 / 24.0
    y = y * x + 1.0 / 6.0
    y = y * x + 0.5
    y = y * x + 1.0
    y = y * x + 1.0
    y = y * y
    y = y * y
    y = y * y
    y = y * y
    y = y * y
    return y * y


@njit(cache=True, inline="always")
def _dominance(dt, span, power):
    """Unweighted dominance at dt from the centre, ``exp(-(|dt| / span)**p / p)``:
    the Gaussian (p = 2) and exponential (p = 1) exactly as they always were."""
    if power == 2.0:
        return math.exp(-(dt * dt) / (2.0 * span * span))
    if power == 1.0:
        return math.exp(-abs(dt) / span)
    return math.exp(-((abs(dt) / span) ** power) / power)


@njit(cache=True, inline="always")
def _accumulate(t, k, mu, dur, dspan, g, normalised, coef, span_before, span_after, weight, offset, power, cut, scale,
                truncation, shared_span, clamp, lead, window, min_duration, duration_cap, plateau, hold, acc,
                numerator, denominator):
    """Add one instance's dominance-weighted animeme at time t.

    The dominance of channel c is ``weight * (shape - cut) * scale`` at
    ``tau = t - mu - offset`` (cut = 0 and scale = 1 without a taper),
    times the anticipation window (0 before ``start - window``); the
    interrupt fade g weighs the sum form's numerator, and the normalised
    form's denominator by g and numerator by g**2, so a faded stream goes
    to rest as ``rest + g * mix`` and leaves nothing when g reaches 0; the
    animeme is at u (:func:`_animeme_time`) clamped to [-clamp, clamp].

    *k* is the animeme class (``DamModel.animeme_class``): ``coef`` has a
    row per animeme class (G * K with context animemes), the dominance
    arrays one per class (K), so the dominance is class ``k % K``'s.
    """
    win = _window_weight(t, mu, dur, lead, window)
    if win == 0.0:
        return
    dt = t - mu
    n_coef = coef.shape[1]
    n_channels = coef.shape[2]
    a = k  # the animeme's row
    k = k % power.shape[0]  # the dominance's class
    p = power[k]
    if shared_span:
        # One span (per side) and offset for every channel: test the truncation before any work.
        tau = _plateau_tau(dt - offset[k, 0], dur, duration_cap, plateau)
        span = (span_before[k, 0] if tau <= 0.0 else span_after[k, 0]) * dspan
        if abs(tau) > truncation * span:
            return
    else:
        # Past its truncation in every channel (an instance far from t): nothing
        # to add, so no animeme to evaluate. The scan stops at the first channel
        # it reaches, which for a near instance is the first.
        reached = False
        for c in range(n_channels):
            tau = _plateau_tau(dt - offset[k, c], dur, duration_cap, plateau)
            span = (span_before[k, c] if tau <= 0.0 else span_after[k, c]) * dspan
            if abs(tau) <= truncation * span:
                reached = True
                break
        if not reached:
            return
    u = _animeme_time(dt, dur, min_duration, hold[k])[0]
    u = min(max(u, -clamp), clamp)
    # Horner, vectorised over channels: acc = A_k(u); cubics (the shipped
    # order) in one pass.
    if n_coef == 4:
        for c in range(n_channels):
            acc[c] = ((coef[a, 3, c] * u + coef[a, 2, c]) * u + coef[a, 1, c]) * u + coef[a, 0, c]
    else:
        for c in range(n_channels):
            acc[c] = coef[a, n_coef - 1, c]
        for m in range(n_coef - 2, -1, -1):
            for c in range(n_channels):
                acc[c] = acc[c] * u + coef[a, m, c]
    gn = g * g if normalised else g
    if shared_span:
        e = (_dominance(tau, span, p) - cut[k]) * scale[k] * win
        for c in range(n_channels):
            d = weight[k, c] * e
            numerator[c] += gn * d * acc[c]
            denominator[c] += g * d
    elif p == 1.0 and truncation <= _FAST_REACH:
        # The shipped family (exponential, spans per channel), written without
        # branches or calls so the compiler vectorises it over channels: the
        # plateau as a clamp, each side's span picked, the truncation as a mask.
        half = 0.0
        if plateau != 0.0 and dur > duration_cap:
            half = 0.5 * min(dur - duration_cap, plateau)
        cut_k, scale_k = cut[k], scale[k] * win
        for c in range(n_channels):
            x = dt - offset[k, c]
            tau = x - min(max(x, -half), half)
            # Both loads first: a load under a condition does not vectorise.
            before, after, w = span_before[k, c], span_after[k, c], weight[k, c]
            span = (before if tau <= 0.0 else after) * dspan
            size = abs(tau)
            d = w * ((_exp_neg(min(size / span, _FAST_REACH)) - cut_k) * scale_k)
            d = d if size <= truncation * span else 0.0
            numerator[c] += gn * d * acc[c]
            denominator[c] += g * d
    else:
        for c in range(n_channels):
            tau = _plateau_tau(dt - offset[k, c], dur, duration_cap, plateau)
            if tau <= 0.0:
                span = span_before[k, c] * dspan
            else:
                span = span_after[k, c] * dspan
            if abs(tau) <= truncation * span:
                d = weight[k, c] * ((_dominance(tau, span, p) - cut[k]) * scale[k] * win)
                numerator[c] += gn * d * acc[c]
                denominator[c] += g * d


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
