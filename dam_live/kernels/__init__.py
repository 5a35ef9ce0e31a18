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
- ``coef`` float64 (K, M+1, C); ``span_before``/``span_after`` and the
  dominance ``weight`` float64 (K, C);
- ``truncation``, ``epsilon``, ``reach`` (= truncation * max span *
  duration cap, seconds) and ``fade_length`` scalars;
- ``normalised``: output form; ``shared_span``: every channel of a class
  has the same span (on each side), so one exp per instance serves all
  channels;
  ``hold_ends``: the animeme's normalised time is clamped to [-1/2, 1/2]
  (it holds its end values outside the phoneme); ``laplace``: the
  dominance is ``exp(-|dt| / span)`` instead of the Gaussian.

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
    "float64, float64[:, :, ::1], float64[:, ::1], float64[:, ::1], float64[:, ::1], float64, float64, "
    "float64, boolean, boolean, boolean, boolean, float64[::1], float64[:, ::1])"
)
_STREAMS_SIGNATURE = (
    "void(float64[::1], int32[::1], int32[:, ::1], float64[:, ::1], float64[:, ::1], "
    "float64[:, ::1], float64[:, ::1], float64, float64[:, :, ::1], float64[:, ::1], "
    "float64[:, ::1], float64[:, ::1], float64, float64, float64, boolean, boolean, boolean, boolean, "
    "float64[::1], float64[:, ::1])"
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


@njit(_BLOCK_SIGNATURE, cache=True)
def evaluate_block(times, cls, mu, dur, dspan, fade, fade_length, coef, span_before, span_after, weight,
                   truncation, epsilon, reach, normalised, shared_span, hold_ends, laplace, rest, out):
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
                        weight, truncation, shared_span, hold_ends, laplace, acc, numerator, denominator)
            j += 1
        _finish(rest, numerator, denominator, epsilon, normalised, out[i])


@njit(_STREAMS_SIGNATURE, cache=True)
def evaluate_streams(times, counts, cls, mu, dur, dspan, fade, fade_length, coef, span_before,
                     span_after, weight, truncation, epsilon, reach, normalised, shared_span, hold_ends,
                     laplace, rest, out):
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
            g = _fade_weight(t, fade[s, j], fade_length)
            _accumulate(t, cls[s, j], mu[s, j], dur[s, j], dspan[s, j], g, coef, span_before,
                        span_after, weight, truncation, shared_span, hold_ends, laplace, acc, numerator,
                        denominator)
        _finish(rest, numerator, denominator, epsilon, normalised, out[s])


def warm_up() -> None:
    """Run every kernel once on tiny inputs (compiles or loads the cache)."""
    one = np.ones(1)
    cls = np.zeros(1, np.int32)
    coef = np.zeros((1, 1, 1))
    span = np.ones((1, 1))
    out = np.empty((1, 1))
    evaluate_block(one, cls, one, one, one, one, 0.1, coef, span, span, span, 3.0, 1e-4, 1.0,
                   False, True, False, False, np.zeros(1), out)
    evaluate_streams(one, np.ones(1, np.int32), cls.reshape(1, 1), one.reshape(1, 1),
                     one.reshape(1, 1), one.reshape(1, 1), one.reshape(1, 1), 0.1, coef, span,
                     span, span, 3.0, 1e-4, 1.0, True, False, False, False, np.zeros(1), out)


# ---------------------------------------------------------------------------
# Training kernels (dam_live.train): design matrices, losses and gradients of
# DAM and of the two baselines of the paper (Cohen-Massaro, MMM), plus a
# small dense Cholesky solver. Checked against NumPy references in
# tests/test_kernels_train.py.
#
# They compile lazily on first use (no explicit signatures), so that
# importing this module for streaming does not compile or load them.
#
# Many utterances are packed one after another: the frames of utterance q
# are rows frame_offsets[q]:frame_offsets[q + 1] of times/targets, its
# instances (sorted by centre) instance_offsets[q]:instance_offsets[q + 1];
# an instance only reaches the frames of its own utterance. Offsets are
# int64 (Q + 1,). The kernels run a fixed number of chunks of utterances in
# parallel, each chunk accumulating into its own buffer, summed in order
# afterwards: results do not depend on thread timing or thread count.
# ---------------------------------------------------------------------------

from numba import prange  # noqa: E402



@njit(cache=True)
def _chunks(n_items, n_chunks):
    """Boundaries (n_chunks + 1,) splitting range(n_items) into near-equal runs."""
    bounds = np.empty(n_chunks + 1, np.int64)
    for c in range(n_chunks + 1):
        bounds[c] = (n_items * c) // n_chunks
    return bounds


#: Utterance chunks of the parallel training kernels. Fixed (not the thread
#: count) so that results are bit-identical on any machine.
_TRAIN_CHUNKS = 8


#: Below this many frame-channel values a training kernel runs serially:
#: waking threads costs more than it saves on small inputs (tests, eval).
_PARALLEL_MIN_WORK = 250_000


def _n_chunks(n_items):
    return int(max(1, min(n_items, _TRAIN_CHUNKS)))


def _serial(n_frames, n_channels):
    return n_frames * n_channels < _PARALLEL_MIN_WORK


@njit(cache=True)
def _max_instances(instance_offsets):
    most = 0
    for q in range(instance_offsets.shape[0] - 1):
        most = max(most, instance_offsets[q + 1] - instance_offsets[q])
    return most


@njit(cache=True)
def _class_support(span_before, span_after, truncation):
    """Per class: the largest truncated span over channels and sides (in capped durations)."""
    n_classes, n_channels = span_before.shape
    support = np.zeros(n_classes)
    for k in range(n_classes):
        for c in range(n_channels):
            support[k] = max(support[k], span_before[k, c], span_after[k, c])
        support[k] *= truncation
    return support


@njit(cache=True)
def _window_reach(dspan, j0, j1, support):
    """Seconds around a frame that can hold an instance reaching it (one utterance)."""
    reach = 0.0
    for j in range(j0, j1):
        reach = max(reach, dspan[j])
    return reach * support.max()


@njit(cache=True)
def _cholesky_solve(a, b):
    """Solve a x = b in place for a symmetric positive definite a (n, n):
    a is overwritten by its Cholesky factor, b (n, r) by x. Raises
    ValueError when a is not positive definite. Plain loops: for the
    training's small systems this beats a threaded LAPACK on busy cores."""
    n = a.shape[0]
    for j in range(n):
        s = a[j, j]
        for k in range(j):
            s -= a[j, k] * a[j, k]
        if not s > 0.0:
            raise ValueError("matrix is not positive definite")
        d = math.sqrt(s)
        a[j, j] = d
        for i in range(j + 1, n):
            s = a[i, j]
            for k in range(j):
                s -= a[i, k] * a[j, k]
            a[i, j] = s / d
    for r in range(b.shape[1]):
        for i in range(n):
            s = b[i, r]
            for k in range(i):
                s -= a[i, k] * b[k, r]
            b[i, r] = s / a[i, i]
        for i in range(n - 1, -1, -1):
            s = b[i, r]
            for k in range(i + 1, n):
                s -= a[k, i] * b[k, r]
            b[i, r] = s / a[i, i]


@njit(cache=True)
def _dam_gram_chunk(q0, q1, times, frame_offsets, cls, mu, dur, dspan, instance_offsets, span_before,
                    span_after, weight, order, truncation, epsilon, normalised, hold_ends, laplace, targets,
                    gram, rhs, support):
    n_coef = order + 1
    n_channels = targets.shape[1]
    n_groups = gram.shape[0]
    most = _max_instances(instance_offsets)
    cols = np.empty(most * n_coef + 1, np.int64)
    vals = np.empty(most * n_coef + 1)
    dom = np.empty(most)
    uu = np.empty(most)
    kk = np.empty(most, np.int64)
    for q in range(q0, q1):
        j0, j1 = instance_offsets[q], instance_offsets[q + 1]
        reach = _window_reach(dspan, j0, j1, support)
        lo = j0
        for i in range(frame_offsets[q], frame_offsets[q + 1]):
            t = times[i]
            while lo < j1 and mu[lo] < t - reach:
                lo += 1
            for g in range(n_groups):
                na = 0
                total = 0.0
                j = lo
                while j < j1 and mu[j] <= t + reach:
                    dt = t - mu[j]
                    k = cls[j]
                    if abs(dt) <= support[k] * dspan[j]:
                        if dt <= 0.0:
                            span = span_before[k, g] * dspan[j]
                        else:
                            span = span_after[k, g] * dspan[j]
                        if abs(dt) <= truncation * span:
                            d = weight[k, g] * _dominance(dt, span, laplace)
                            dom[na] = d
                            uu[na] = min(max(dt / dur[j], -0.5), 0.5) if hold_ends else dt / dur[j]
                            kk[na] = k
                            total += d
                            na += 1
                    j += 1
                scale = 1.0 / (epsilon + total) if normalised else 1.0
                cols[0] = 0
                vals[0] = 1.0
                n = 1
                for a in range(na):
                    x = dom[a] * scale
                    base = 1 + kk[a] * n_coef
                    for m in range(n_coef):
                        cols[n] = base + m
                        vals[n] = x
                        n += 1
                        x *= uu[a]
                for a in range(n):
                    ca = cols[a]
                    va = vals[a]
                    for b in range(n):
                        gram[g, ca, cols[b]] += va * vals[b]
                    if n_groups == 1:
                        for c in range(n_channels):
                            rhs[ca, c] += va * targets[i, c]
                    else:
                        rhs[ca, g] += va * targets[i, g]


@njit(cache=True, parallel=True)
def _dam_gram(times, frame_offsets, cls, mu, dur, dspan, instance_offsets, span_before, span_after,
              weight, order, truncation, epsilon, normalised, hold_ends, laplace, targets, gram, rhs,
              n_chunks):
    """Add the DAM animeme-step normal equations to gram and rhs.

    Column 0 of the design is the rest pose (an intercept of ones); column
    1 + k * (order + 1) + m holds sum_{j: k(j)=k} Dhat_j(t) u_j**m. gram has
    shape (G, P, P): G = 1 when every channel shares the spans and weights
    (column 0 of span_before/after/weight is used), else G = C and gram[c] uses channel c's
    spans. rhs (P, C) += Phi_c^T y_c.
    """
    support = _class_support(span_before, span_after, truncation)
    n_utt = frame_offsets.shape[0] - 1
    bounds = _chunks(n_utt, n_chunks)
    grams = np.zeros((n_chunks,) + gram.shape)
    rhss = np.zeros((n_chunks,) + rhs.shape)
    for c in prange(n_chunks):
        _dam_gram_chunk(bounds[c], bounds[c + 1], times, frame_offsets, cls, mu, dur, dspan,
                        instance_offsets, span_before, span_after, weight, order, truncation, epsilon,
                        normalised, hold_ends, laplace, targets, grams[c], rhss[c], support)
    for c in range(n_chunks):
        gram += grams[c]
        rhs += rhss[c]


@njit(cache=True)
def _dam_loss_chunk(q0, q1, times, frame_offsets, cls, mu, dur, dspan, instance_offsets, coef,
                    span_before, span_after, weight, rest, truncation, epsilon, normalised, hold_ends,
                    laplace, want_lead, targets, pred, grad_before, grad_after, grad_weight, support):
    n_coef = coef.shape[1]
    n_channels = coef.shape[2]
    most = _max_instances(instance_offsets)
    dom = np.zeros((most, n_channels))
    amp = np.empty((most, n_channels))
    slope = np.zeros((most, n_channels))
    ratio = np.empty((most, n_channels))  # dt**2 / span**2
    dts = np.empty(most)
    kk = np.empty(most, np.int64)
    loss = 0.0
    lead = 0.0
    for q in range(q0, q1):
        j0, j1 = instance_offsets[q], instance_offsets[q + 1]
        reach = _window_reach(dspan, j0, j1, support)
        lo = j0
        for i in range(frame_offsets[q], frame_offsets[q + 1]):
            t = times[i]
            while lo < j1 and mu[lo] < t - reach:
                lo += 1
            na = 0
            j = lo
            while j < j1 and mu[j] <= t + reach:
                dt = t - mu[j]
                k = cls[j]
                if abs(dt) > support[k] * dspan[j]:
                    j += 1
                    continue
                last_span = -1.0
                last_d = 0.0
                any_inside = False
                for c in range(n_channels):
                    if dt <= 0.0:
                        span = span_before[k, c] * dspan[j]
                    else:
                        span = span_after[k, c] * dspan[j]
                    if span != last_span:
                        last_span = span
                        if abs(dt) <= truncation * span:
                            last_d = _dominance(dt, span, laplace)
                        else:
                            last_d = 0.0
                    dom[na, c] = weight[k, c] * last_d
                    # dlog(D)/dlog(sigma): dt^2 / span^2 (Gaussian), |dt| / span (Laplace)
                    ratio[na, c] = abs(dt) / span if laplace else (dt * dt) / (span * span)
                    any_inside = any_inside or last_d > 0.0
                if any_inside:
                    u = dt / dur[j]
                    held = hold_ends and (u < -0.5 or u > 0.5)
                    if held:
                        u = -0.5 if u < 0.0 else 0.5
                    if want_lead:
                        for c in range(n_channels):
                            p = coef[k, n_coef - 1, c]
                            dp = 0.0
                            for m in range(n_coef - 2, -1, -1):
                                dp = dp * u + p
                                p = p * u + coef[k, m, c]
                            amp[na, c] = p
                            slope[na, c] = 0.0 if held else dp / dur[j]
                    else:
                        for c in range(n_channels):
                            amp[na, c] = coef[k, n_coef - 1, c]
                        for m in range(n_coef - 2, -1, -1):
                            for c in range(n_channels):
                                amp[na, c] = amp[na, c] * u + coef[k, m, c]
                    dts[na] = dt
                    kk[na] = k
                    na += 1
                j += 1
            for c in range(n_channels):
                numerator = 0.0
                denominator = epsilon
                for a in range(na):
                    numerator += dom[a, c] * amp[a, c]
                    denominator += dom[a, c]
                offset = numerator / denominator if normalised else numerator
                w = rest[c] + offset
                pred[i, c] = w
                r = w - targets[i, c]
                loss += r * r
                gw = 2.0 * r
                if gw == 0.0:
                    continue
                inv = 1.0 / denominator if normalised else 1.0
                for a in range(na):
                    d = dom[a, c]
                    if d == 0.0:
                        continue
                    if normalised:
                        dwdd = (amp[a, c] - offset) * inv
                    else:
                        dwdd = amp[a, c]
                    gd = gw * dwdd * d  # dD/dlog(weight) = D
                    grad_weight[kk[a], c] += gd
                    g = gd * ratio[a, c]  # dD/dlog(sigma) = D dt^2 / span^2
                    if dts[a] <= 0.0:
                        grad_before[kk[a], c] += g
                    else:
                        grad_after[kk[a], c] += g
                    if want_lead:
                        # d(dt)/d(lead) = 1, dD/d(dt) = -D dt / span^2, dA/d(dt) = A'(u) / dur
                        if dts[a] != 0.0:
                            lead -= g / dts[a]
                        lead += gw * d * slope[a, c] * inv
    return loss, lead


@njit(cache=True, parallel=True)
def _dam_loss(times, frame_offsets, cls, mu, dur, dspan, instance_offsets, coef, span_before,
              span_after, weight, rest, truncation, epsilon, normalised, hold_ends, laplace, want_lead,
              targets, pred, grad_before, grad_after, grad_weight, grad_lead, n_chunks):
    """Squared error of DAM against targets, its prediction and gradients.

    Returns sum (w - y)**2 and writes pred (T, C); adds dE/dlog(sigma) to
    grad_before/grad_after (K, C) (the span used at dt <= 0 / dt > 0),
    dE/dlog(weight) to grad_weight (K, C) and,
    when want_lead, dE/dlead to grad_lead[0] (lead shifts every centre
    earlier). The truncation edge is held fixed (its jump is not
    differentiated).
    """
    support = _class_support(span_before, span_after, truncation)
    n_utt = frame_offsets.shape[0] - 1
    bounds = _chunks(n_utt, n_chunks)
    befores = np.zeros((n_chunks,) + grad_before.shape)
    afters = np.zeros((n_chunks,) + grad_after.shape)
    weights = np.zeros((n_chunks,) + grad_weight.shape)
    losses = np.zeros(n_chunks)
    leads = np.zeros(n_chunks)
    for c in prange(n_chunks):
        losses[c], leads[c] = _dam_loss_chunk(
            bounds[c], bounds[c + 1], times, frame_offsets, cls, mu, dur, dspan, instance_offsets,
            coef, span_before, span_after, weight, rest, truncation, epsilon, normalised, hold_ends,
            laplace, want_lead, targets, pred, befores[c], afters[c], weights[c], support)
    loss = 0.0
    for c in range(n_chunks):
        grad_before += befores[c]
        grad_after += afters[c]
        grad_weight += weights[c]
        grad_lead[0] += leads[c]
        loss += losses[c]
    return loss


@njit(cache=True)
def _cm_loss_chunk(q0, q1, times, frame_offsets, cls, mu, instance_offsets, alpha, theta_back,
                   theta_fwd, offset, target, power, targets, pred, want_grad, grad_alpha, grad_back,
                   grad_fwd, grad_offset):
    n_channels = alpha.shape[1]
    most = _max_instances(instance_offsets)
    dom = np.empty((most, n_channels))
    expo = np.empty((most, n_channels))  # theta |tau|**power
    dexp = np.empty((most, n_channels))  # d(theta |tau|**power)/d(offset)
    loss = 0.0
    for q in range(q0, q1):
        j0, j1 = instance_offsets[q], instance_offsets[q + 1]
        n = j1 - j0
        for i in range(frame_offsets[q], frame_offsets[q + 1]):
            t = times[i]
            for a in range(n):
                j = j0 + a
                k = cls[j]
                for c in range(n_channels):
                    tau = t - mu[j] - offset[k, c]
                    theta = theta_back[k, c] if tau < 0.0 else theta_fwd[k, c]
                    x = abs(tau)
                    if power == 1.0:
                        e = theta * x
                        de = -theta if tau > 0.0 else (theta if tau < 0.0 else 0.0)
                    else:
                        xp = x**power
                        e = theta * xp
                        de = 0.0 if x == 0.0 else -theta * power * xp / tau
                    expo[a, c] = e
                    dexp[a, c] = de
                    dom[a, c] = alpha[k, c] * math.exp(-e)
            for c in range(n_channels):
                numerator = 0.0
                denominator = 1e-300
                for a in range(n):
                    numerator += dom[a, c] * target[cls[j0 + a], c]
                    denominator += dom[a, c]
                f = numerator / denominator
                pred[i, c] = f
                r = f - targets[i, c]
                loss += r * r
                if want_grad and r != 0.0:
                    for a in range(n):
                        k = cls[j0 + a]
                        g = 2.0 * r * (target[k, c] - f) / denominator * dom[a, c]
                        grad_alpha[k, c] += g
                        if t - mu[j0 + a] - offset[k, c] < 0.0:
                            grad_back[k, c] -= g * expo[a, c]
                        else:
                            grad_fwd[k, c] -= g * expo[a, c]
                        grad_offset[k, c] -= g * dexp[a, c]
    return loss


@njit(cache=True, parallel=True)
def _cm_loss(times, frame_offsets, cls, mu, instance_offsets, alpha, theta_back, theta_fwd, offset,
             target, power, targets, pred, want_grad, grad_alpha, grad_back, grad_fwd, grad_offset,
             n_chunks):
    """Cohen-Massaro: F(t) = sum_s D_s T_s / sum_s D_s per channel.

    D_s,c(t) = alpha[k,c] exp(-theta[k,c] |tau|**power), tau = t - mu_s -
    offset[k,c], theta_back for tau < 0 and theta_fwd for tau >= 0; every
    segment of an utterance reaches all its frames (no truncation). Returns
    sum (F - y)**2 and writes pred; with want_grad adds dE/dlog(alpha),
    dE/dlog(theta_back), dE/dlog(theta_fwd) and dE/d(offset) (K, C).
    """
    n_utt = frame_offsets.shape[0] - 1
    bounds = _chunks(n_utt, n_chunks)
    shape = (n_chunks,) + alpha.shape
    ga, gb, gf, go = np.zeros(shape), np.zeros(shape), np.zeros(shape), np.zeros(shape)
    losses = np.zeros(n_chunks)
    for c in prange(n_chunks):
        losses[c] = _cm_loss_chunk(bounds[c], bounds[c + 1], times, frame_offsets, cls, mu,
                                   instance_offsets, alpha, theta_back, theta_fwd, offset, target,
                                   power, targets, pred, want_grad, ga[c], gb[c], gf[c], go[c])
    loss = 0.0
    for c in range(n_chunks):
        grad_alpha += ga[c]
        grad_back += gb[c]
        grad_fwd += gf[c]
        grad_offset += go[c]
        loss += losses[c]
    return loss


@njit(cache=True)
def _cm_dominances(q, c, times, frame_offsets, cls, mu, instance_offsets, alpha, theta_back, theta_fwd,
                   offset, power, dom, expo, dexp, total):
    """Dominances of utterance q in channel c into rows 0..T_q of the buffers:
    dom (D), expo (theta |tau|**power), dexp (its derivative by the offset),
    total (sum of D per frame)."""
    j0, j1 = instance_offsets[q], instance_offsets[q + 1]
    f0, f1 = frame_offsets[q], frame_offsets[q + 1]
    # Evenly spaced frames and c = 1: along each side of a segment the
    # dominance is a geometric sequence, one exp per side instead of per frame.
    step = times[f0 + 1] - times[f0] if f1 - f0 > 1 else 0.0
    even = power == 1.0 and step > 0.0
    for i in range(f0 + 1, f1):
        if abs(times[i] - times[i - 1] - step) > 1e-9 * step:
            even = False
    for a in range(j1 - j0):
        k = cls[j0 + a]
        centre = mu[j0 + a] + offset[k, c]
        if even:
            first = f0 + int(math.ceil((centre - times[f0]) / step))  # first frame with tau >= 0
            first = min(max(first, f0), f1)
            while first > f0 and times[first - 1] - centre >= 0.0:
                first -= 1
            while first < f1 and times[first] - centre < 0.0:
                first += 1
            if first < f1:
                ratio = math.exp(-theta_fwd[k, c] * step)
                e = math.exp(-theta_fwd[k, c] * (times[first] - centre))
                for i in range(first, f1):
                    dom[i - f0, a] = alpha[k, c] * e
                    e *= ratio
            if first > f0:
                ratio = math.exp(-theta_back[k, c] * step)
                e = math.exp(-theta_back[k, c] * (centre - times[first - 1]))
                for i in range(first - 1, f0 - 1, -1):
                    dom[i - f0, a] = alpha[k, c] * e
                    e *= ratio
        for i in range(f0, f1):
            tau = times[i] - centre
            theta = theta_back[k, c] if tau < 0.0 else theta_fwd[k, c]
            x = abs(tau)
            if power == 1.0:
                e = theta * x
                de = -theta if tau > 0.0 else (theta if tau < 0.0 else 0.0)
            else:
                xp = x**power
                e = theta * xp
                de = 0.0 if x == 0.0 else -theta * power * xp / tau
            if not even:
                dom[i - f0, a] = alpha[k, c] * math.exp(-e)
            expo[i - f0, a] = e
            dexp[i - f0, a] = de
    for r in range(f1 - f0):
        s = 1e-300
        for a in range(j1 - j0):
            s += dom[r, a]
        total[r] = s


#: Normalised Cohen-Massaro weights below this are left out of the targets'
#: normal equations (exponential tails make every segment of an utterance
#: "present" otherwise, at ~19^2 pairs per frame and channel).
_CM_WEIGHT_CUT = 1e-7


@njit(cache=True)
def _cm_channel(c, times, frame_offsets, cls, mu, instance_offsets, alpha, theta_back, theta_fwd,
                offset, power, ridge, targets, pred, target, grad_alpha, grad_back, grad_fwd,
                grad_offset):
    """One channel of :func:`_cm_projected`; writes only column c of the outputs."""
    n_classes = alpha.shape[0]
    most = _max_instances(instance_offsets)
    longest = 0
    for q in range(frame_offsets.shape[0] - 1):
        longest = max(longest, frame_offsets[q + 1] - frame_offsets[q])
    dom = np.zeros((longest, most))
    expo = np.zeros((longest, most))
    dexp = np.zeros((longest, most))
    total = np.zeros(longest)
    gram = np.zeros((n_classes, n_classes))
    rhs = np.zeros((n_classes, 1))
    vals = np.empty(most)
    ks = np.empty(most, np.int64)
    n_utt = frame_offsets.shape[0] - 1
    for q in range(n_utt):
        _cm_dominances(q, c, times, frame_offsets, cls, mu, instance_offsets, alpha, theta_back,
                       theta_fwd, offset, power, dom, expo, dexp, total)
        j0, j1 = instance_offsets[q], instance_offsets[q + 1]
        f0 = frame_offsets[q]
        for r in range(frame_offsets[q + 1] - f0):
            # Only the weights that matter enter the pairs (a few per frame).
            na = 0
            for a in range(j1 - j0):
                v = dom[r, a] / total[r]
                if v >= _CM_WEIGHT_CUT:
                    vals[na] = v
                    ks[na] = cls[j0 + a]
                    na += 1
            for a in range(na):
                rhs[ks[a], 0] += vals[a] * targets[f0 + r, c]
                for b in range(na):
                    gram[ks[a], ks[b]] += vals[a] * vals[b]
    for k in range(n_classes):
        gram[k, k] += ridge
    _cholesky_solve(gram, rhs)
    loss = 0.0
    for k in range(n_classes):
        target[k, c] = rhs[k, 0]
        loss += ridge * rhs[k, 0] * rhs[k, 0]
    for q in range(n_utt):
        _cm_dominances(q, c, times, frame_offsets, cls, mu, instance_offsets, alpha, theta_back,
                       theta_fwd, offset, power, dom, expo, dexp, total)
        j0, j1 = instance_offsets[q], instance_offsets[q + 1]
        f0 = frame_offsets[q]
        for r in range(frame_offsets[q + 1] - f0):
            i = f0 + r
            numerator = 0.0
            for a in range(j1 - j0):
                numerator += dom[r, a] * rhs[cls[j0 + a], 0]
            f = numerator / total[r]
            pred[i, c] = f
            res = f - targets[i, c]
            loss += res * res
            if res == 0.0:
                continue
            for a in range(j1 - j0):
                k = cls[j0 + a]
                g = 2.0 * res * (rhs[k, 0] - f) / total[r] * dom[r, a]
                grad_alpha[k, c] += g
                if times[i] - mu[j0 + a] - offset[k, c] < 0.0:
                    grad_back[k, c] -= g * expo[r, a]
                else:
                    grad_fwd[k, c] -= g * expo[r, a]
                grad_offset[k, c] -= g * dexp[r, a]
    return loss


@njit(cache=True, parallel=True)
def _cm_projected(times, frame_offsets, cls, mu, instance_offsets, alpha, theta_back, theta_fwd,
                  offset, power, ridge, targets, pred, target, grad_alpha, grad_back, grad_fwd,
                  grad_offset):
    """Cohen-Massaro with its targets solved: the projected objective.

    Per channel (in parallel), with the dominances fixed, the targets solve
    the ridge least squares ``(Phi^T Phi + ridge I) T = Phi^T y`` (Phi[i, k]
    = sum_{s: k(s)=k} D_s / sum_s D_s; normalised weights below
    _CM_WEIGHT_CUT = 1e-7 are left out of Phi^T Phi, a change below what the
    fit resolves); then the
    error ``sum (F - y)**2 + ridge ||T||**2`` and its gradients by
    log(alpha), log(theta_back), log(theta_fwd) and the offset are added
    (T held at its optimum: by the envelope theorem these are the gradients
    of the projected objective). Writes pred (T, C) and target (K, C);
    returns the error.
    """
    n_channels = alpha.shape[1]
    losses = np.zeros(n_channels)
    for c in prange(n_channels):
        losses[c] = _cm_channel(c, times, frame_offsets, cls, mu, instance_offsets, alpha, theta_back,
                                theta_fwd, offset, power, ridge, targets, pred, target, grad_alpha,
                                grad_back, grad_fwd, grad_offset)
    return losses.sum()


@njit(cache=True)
def _banded_cholesky(band, order):
    """In place: the lower band (order+1, T) of an SPD matrix (band[d, i] =
    A[i, i - d]) becomes its Cholesky factor L in the same layout."""
    n = band.shape[1]
    for i in range(n):
        for d in range(min(order, i), 0, -1):
            # L[i, i-d] = (A[i, i-d] - sum_{e>d} L[i, i-e] L[i-d, i-e]) / L[i-d, i-d]
            s = band[d, i]
            for e in range(d + 1, min(order, i) + 1):
                s -= band[e, i] * band[e - d, i - d]
            band[d, i] = s / band[0, i - d]
        s = band[0, i]
        for e in range(1, min(order, i) + 1):
            s -= band[e, i] * band[e, i]
        band[0, i] = math.sqrt(s)


@njit(cache=True)
def _banded_cholesky_solve(band, order, x):
    """Solve L L^T x = b in place (x holds b) with the factor of _banded_cholesky."""
    n = band.shape[1]
    for i in range(n):
        s = x[i]
        for e in range(1, min(order, i) + 1):
            s -= band[e, i] * x[i - e]
        x[i] = s / band[0, i]
    for i in range(n - 1, -1, -1):
        s = x[i]
        for e in range(1, min(order, n - 1 - i) + 1):
            s -= band[e, i + e] * x[i + e]
        x[i] = s / band[0, i]


@njit(cache=True)
def _mmm_loss_chunk(q0, q1, frame_offsets, labels, weights, means, precision, smoothing, order,
                    targets, pred, want_grad, grad_means, grad_log_precision):
    n_channels = means.shape[1]
    longest = 0
    for q in range(q0, q1):
        longest = max(longest, frame_offsets[q + 1] - frame_offsets[q])
    # Coefficients of the difference operator: order 1 -> (-1, 1), 2 -> (1, -2, 1).
    stencil = np.zeros(order + 1)
    stencil[0] = 1.0
    for p in range(1, order + 1):  # convolve with (-1, 1) order times
        for e in range(p, 0, -1):
            stencil[e] = stencil[e - 1] - stencil[e]
        stencil[0] = -stencil[0]
    band = np.empty((order + 1, longest))
    x = np.empty(longest)
    g = np.empty(longest)
    loss = 0.0
    for q in range(q0, q1):
        f0 = frame_offsets[q]
        n = frame_offsets[q + 1] - f0
        if n == 0:
            continue
        bnd = band[:, :n]
        for c in range(n_channels):
            bnd[:, :] = 0.0
            # lambda W^T W: row r of W touches frames r .. r + order.
            for r in range(n - order):
                for a in range(order + 1):
                    for b in range(a + 1):
                        bnd[a - b, r + a] += smoothing[c] * stencil[a] * stencil[b]
            for i in range(n):
                k = labels[f0 + i]
                wsq = weights[f0 + i] * weights[f0 + i] * precision[k, c]
                bnd[0, i] += wsq
                x[i] = wsq * means[k, c]
            _banded_cholesky(bnd, order)
            _banded_cholesky_solve(bnd, order, x[:n])
            for i in range(n):
                pred[f0 + i, c] = x[i]
                r = x[i] - targets[f0 + i, c]
                loss += r * r
                g[i] = 2.0 * r
            if want_grad:
                # y = A^-1 B m, A = B + lambda W^T W, B = D S D:
                # dE/dm_k = sum_{i: k} (A^-1 g)_i B_ii, dE/ds_k = sum_{i: k} (A^-1 g)_i D_ii^2 (m_k - y_i)
                _banded_cholesky_solve(bnd, order, g[:n])
                for i in range(n):
                    k = labels[f0 + i]
                    w2 = weights[f0 + i] * weights[f0 + i]
                    grad_means[k, c] += g[i] * w2 * precision[k, c]
                    grad_log_precision[k, c] += g[i] * w2 * (means[k, c] - x[i]) * precision[k, c]
    return loss


@njit(cache=True, parallel=True)
def _mmm_loss(frame_offsets, labels, weights, means, precision, smoothing, order, targets, pred,
              want_grad, grad_means, grad_log_precision, n_chunks):
    """MMM trajectories (Ezzat et al. 2002), per utterance and channel:
    (D S D + lambda W^T W) y = D S D m, W the difference operator of the
    given order (1 or 2), D = diag(weights), S = diag(precision[label]),
    m = means[label], lambda = smoothing[c], solved by a banded Cholesky
    factorisation in O(T).
    Writes pred (T, C), returns sum (y - z)**2 against targets z; with
    want_grad adds dE/dmeans and dE/dlog(precision) (K, C).
    """
    n_utt = frame_offsets.shape[0] - 1
    bounds = _chunks(n_utt, n_chunks)
    gm = np.zeros((n_chunks,) + means.shape)
    gp = np.zeros((n_chunks,) + means.shape)
    losses = np.zeros(n_chunks)
    for c in prange(n_chunks):
        losses[c] = _mmm_loss_chunk(bounds[c], bounds[c + 1], frame_offsets, labels, weights, means,
                                    precision, smoothing, order, targets, pred, want_grad, gm[c], gp[c])
    loss = 0.0
    for c in range(n_chunks):
        grad_means += gm[c]
        grad_log_precision += gp[c]
        loss += losses[c]
    return loss


# -- public wrappers: shape checks and output allocation ---------------------


def _f64(a, ndim):
    a = np.ascontiguousarray(a, dtype=np.float64)
    if a.ndim != ndim:
        raise ValueError(f"expected a {ndim}-D array, got shape {a.shape}")
    if not a.flags.writeable:  # the signatures take mutable arrays (model arrays are read-only)
        a = a.copy()
    return a


def _i64(a):
    return np.ascontiguousarray(a, dtype=np.int64)


def _i32(a):
    return np.ascontiguousarray(a, dtype=np.int32)


def _check_packed(times, frame_offsets, instance_offsets, n_instances):
    if frame_offsets.shape != instance_offsets.shape or frame_offsets.ndim != 1:
        raise ValueError("frame_offsets and instance_offsets must be 1-D of equal length (Q + 1)")
    if frame_offsets[0] != 0 or frame_offsets[-1] != times.shape[0] or np.any(np.diff(frame_offsets) < 0):
        raise ValueError("frame_offsets must rise from 0 to the number of frames")
    if instance_offsets[0] != 0 or instance_offsets[-1] != n_instances or np.any(np.diff(instance_offsets) < 0):
        raise ValueError("instance_offsets must rise from 0 to the number of instances")


def cholesky_solve(a, b):
    """x [shape=(n,) or (n, r)] solving a x = b for a symmetric positive
    definite a (n, n). Raises ValueError if a is not positive definite."""
    a = np.array(a, dtype=np.float64, order="C")
    b = np.asarray(b, dtype=np.float64)
    vector = b.ndim == 1
    x = np.array(b.reshape(b.shape[0], -1), dtype=np.float64, order="C")
    if a.ndim != 2 or a.shape[0] != a.shape[1] or x.shape[0] != a.shape[0]:
        raise ValueError(f"shapes do not match: a {a.shape}, b {b.shape}")
    _cholesky_solve(a, x)
    return x[:, 0] if vector else x


def train_dam_gram(times, frame_offsets, cls, mu, dur, dspan, instance_offsets, span_before, span_after,
                   *, order, truncation, epsilon, normalised, targets, channel_shared, weight=None,
                   hold_ends=False, laplace=False):
    """Normal equations of the DAM animeme step (see :func:`_dam_gram`);
    *weight* (K, C) are the dominance weights (default ones), *hold_ends*
    clamps the normalised time to [-1/2, 1/2], *laplace* makes the
    dominance exponential.

    Returns
    -------
    gram : np.ndarray [shape=(G, P, P)], G = 1 if channel_shared else C, P = 1 + K (order + 1)
    rhs : np.ndarray [shape=(P, C)]
    """
    times, targets = _f64(times, 1), _f64(targets, 2)
    frame_offsets, instance_offsets = _i64(frame_offsets), _i64(instance_offsets)
    mu = _f64(mu, 1)
    _check_packed(times, frame_offsets, instance_offsets, mu.shape[0])
    span_before, span_after = _f64(span_before, 2), _f64(span_after, 2)
    weight = np.ones_like(span_before) if weight is None else _f64(weight, 2)
    n_params = 1 + span_before.shape[0] * (order + 1)
    groups = 1 if channel_shared else targets.shape[1]
    gram = np.zeros((groups, n_params, n_params))
    rhs = np.zeros((n_params, targets.shape[1]))
    args = (times, frame_offsets, _i32(cls), mu, _f64(dur, 1), _f64(dspan, 1), instance_offsets,
            span_before, span_after, weight, int(order), float(truncation), float(epsilon),
            bool(normalised), bool(hold_ends), bool(laplace), targets, gram, rhs)
    if _serial(*targets.shape):
        _dam_gram_chunk(0, frame_offsets.shape[0] - 1, *args,
                        _class_support(span_before, span_after, float(truncation)))
    else:
        _dam_gram(*args, _n_chunks(frame_offsets.shape[0] - 1))
    return gram, rhs


def train_dam_loss(times, frame_offsets, cls, mu, dur, dspan, instance_offsets, coef, span_before,
                   span_after, rest, *, truncation, epsilon, normalised, targets, want_lead=True,
                   weight=None, want_weight=False, hold_ends=False, laplace=False):
    """DAM squared error, prediction and gradients (see :func:`_dam_loss`);
    *weight* (K, C) are the dominance weights (default ones), *hold_ends*
    clamps the normalised time to [-1/2, 1/2], *laplace* makes the
    dominance exponential.

    Returns
    -------
    loss : float
    pred : np.ndarray [shape=(T, C)]
    grad_before, grad_after : np.ndarray [shape=(K, C)], dE/dlog(sigma)
    grad_lead : float, dE/dlead (per second; 0 unless want_lead)
    grad_weight : np.ndarray [shape=(K, C)], dE/dlog(weight); only returned,
        as a sixth item, when want_weight
    """
    times, targets, coef = _f64(times, 1), _f64(targets, 2), _f64(coef, 3)
    frame_offsets, instance_offsets = _i64(frame_offsets), _i64(instance_offsets)
    mu = _f64(mu, 1)
    _check_packed(times, frame_offsets, instance_offsets, mu.shape[0])
    pred = np.empty_like(targets)
    grad_before = np.zeros((coef.shape[0], coef.shape[2]))
    grad_after = np.zeros_like(grad_before)
    span_before, span_after = _f64(span_before, 2), _f64(span_after, 2)
    weight = np.ones_like(span_before) if weight is None else _f64(weight, 2)
    grad_weight = np.zeros_like(grad_before)
    args = (times, frame_offsets, _i32(cls), mu, _f64(dur, 1), _f64(dspan, 1), instance_offsets, coef,
            span_before, span_after, weight, _f64(rest, 1), float(truncation), float(epsilon),
            bool(normalised), bool(hold_ends), bool(laplace), bool(want_lead), targets, pred, grad_before,
            grad_after, grad_weight)
    if _serial(*targets.shape):
        loss, lead = _dam_loss_chunk(0, frame_offsets.shape[0] - 1, *args,
                                     _class_support(span_before, span_after, float(truncation)))
    else:
        grad_lead = np.zeros(1)
        loss = _dam_loss(*args, grad_lead, _n_chunks(frame_offsets.shape[0] - 1))
        lead = grad_lead[0]
    result = (loss, pred, grad_before, grad_after, float(lead))
    return result + (grad_weight,) if want_weight else result


def train_cm_loss(times, frame_offsets, cls, mu, instance_offsets, alpha, theta_back, theta_fwd, offset,
                  target, *, power, targets, want_grad=True):
    """Cohen-Massaro squared error, prediction and gradients (see :func:`_cm_loss`).

    Returns (loss, pred (T, C), grad_log_alpha, grad_log_theta_back,
    grad_log_theta_fwd, grad_offset), the gradients (K, C).
    """
    times, targets, alpha = _f64(times, 1), _f64(targets, 2), _f64(alpha, 2)
    frame_offsets, instance_offsets = _i64(frame_offsets), _i64(instance_offsets)
    mu = _f64(mu, 1)
    _check_packed(times, frame_offsets, instance_offsets, mu.shape[0])
    pred = np.empty_like(targets)
    grads = [np.zeros_like(alpha) for _ in range(4)]
    args = (times, frame_offsets, _i32(cls), mu, instance_offsets, alpha, _f64(theta_back, 2),
            _f64(theta_fwd, 2), _f64(offset, 2), _f64(target, 2), float(power), targets, pred,
            bool(want_grad), *grads)
    if _serial(*targets.shape):
        loss = _cm_loss_chunk(0, frame_offsets.shape[0] - 1, *args)
    else:
        loss = _cm_loss(*args, _n_chunks(frame_offsets.shape[0] - 1))
    return (loss, pred, *grads)


def train_cm_projected(times, frame_offsets, cls, mu, instance_offsets, alpha, theta_back, theta_fwd,
                       offset, *, power, ridge, targets, channel=None):
    """The Cohen-Massaro projected objective (see :func:`_cm_projected`).

    With *channel* = c only that channel is computed: the loss is channel
    c's and only column c of the outputs is filled (channels are independent).

    Returns (loss, pred (T, C), target (K, C), grad_log_alpha,
    grad_log_theta_back, grad_log_theta_fwd, grad_offset), gradients (K, C).
    """
    times, targets, alpha = _f64(times, 1), _f64(targets, 2), _f64(alpha, 2)
    frame_offsets, instance_offsets = _i64(frame_offsets), _i64(instance_offsets)
    mu = _f64(mu, 1)
    _check_packed(times, frame_offsets, instance_offsets, mu.shape[0])
    pred = np.empty_like(targets)
    target = np.empty_like(alpha)
    grads = [np.zeros_like(alpha) for _ in range(4)]
    args = (times, frame_offsets, _i32(cls), mu, instance_offsets, alpha, _f64(theta_back, 2),
            _f64(theta_fwd, 2), _f64(offset, 2), float(power), float(ridge), targets, pred, target, *grads)
    if channel is not None:
        if not 0 <= channel < alpha.shape[1]:
            raise ValueError(f"channel {channel!r} out of range")
        return (_cm_channel(int(channel), *args), pred, target, *grads)
    if _serial(*targets.shape):
        loss = sum(_cm_channel(c, *args) for c in range(alpha.shape[1]))
    else:
        loss = _cm_projected(*args)
    return (loss, pred, target, *grads)


def train_mmm_loss(frame_offsets, labels, weights, means, precision, *, smoothing, order, targets,
                   want_grad=True):
    """MMM trajectories, squared error and gradients (see :func:`_mmm_loss`).

    smoothing is lambda, one value or one per channel (C,).

    Returns (loss, pred (T, C), grad_means (K, C), grad_log_precision (K, C)).
    """
    if order not in (1, 2):
        raise ValueError(f"difference order must be 1 or 2, got {order!r}")
    frame_offsets = _i64(frame_offsets)
    targets, means = _f64(targets, 2), _f64(means, 2)
    smoothing = np.array(np.broadcast_to(np.asarray(smoothing, np.float64), (means.shape[1],)))
    if frame_offsets[0] != 0 or frame_offsets[-1] != targets.shape[0] or np.any(np.diff(frame_offsets) < 0):
        raise ValueError("frame_offsets must rise from 0 to the number of frames")
    pred = np.empty_like(targets)
    grad_means = np.zeros_like(means)
    grad_log_precision = np.zeros_like(means)
    args = (frame_offsets, _i32(labels), _f64(weights, 1), means, _f64(precision, 2), smoothing, int(order),
            targets, pred, bool(want_grad), grad_means, grad_log_precision)
    if _serial(*targets.shape):
        loss = _mmm_loss_chunk(0, frame_offsets.shape[0] - 1, *args)
    else:
        loss = _mmm_loss(*args, _n_chunks(frame_offsets.shape[0] - 1))
    return loss, pred, grad_means, grad_log_precision


__all__ += [
    "cholesky_solve", "train_dam_gram", "train_dam_loss", "train_cm_loss", "train_cm_projected",
    "train_mmm_loss",
]
