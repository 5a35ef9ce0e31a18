"""The DAM training kernels: lazily compiled, parallel in a fixed number of chunks.

Design matrices, losses and gradients of DAM, plus the helpers every
training kernel shares (chunking, window reach, a small dense Cholesky
solver), for :mod:`dam_live.train`; the baselines' kernels are in
:mod:`._baselines`. Private: :mod:`dam_live.kernels.training` validates
their arguments and allocates their outputs. Checked against NumPy
references and finite differences in ``tests/test_kernels_train.py``.

They compile lazily on first use (no explicit signatures), so that
importing the streaming kernels neither compiles nor loads them.

Many utterances are packed one after another: the frames of utterance q
are rows frame_offsets[q]:frame_offsets[q + 1] of times/targets, its
instances (sorted by centre) instance_offsets[q]:instance_offsets[q + 1];
an instance only reaches the frames of its own utterance. Offsets are
int64 (Q + 1,). The parallel kernels run a fixed number of chunks of
utterances, each chunk accumulating into its own buffer, summed in order
afterwards: results do not depend on thread timing or thread count.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from ._shared import _animeme_time, _dominance, _plateau_tau, _window_weight


@njit(cache=True)
def _chunks(n_items, n_chunks):
    """Boundaries (n_chunks + 1,) splitting range(n_items) into near-equal runs."""
    bounds = np.empty(n_chunks + 1, np.int64)
    for c in range(n_chunks + 1):
        bounds[c] = (n_items * c) // n_chunks
    return bounds


@njit(cache=True)
def _max_instances(instance_offsets):
    most = 0
    for q in range(instance_offsets.shape[0] - 1):
        most = max(most, instance_offsets[q + 1] - instance_offsets[q])
    return most


@njit(cache=True)
def _class_support(span_before, span_after, offset, truncation):
    """Per class: the largest truncated span over channels and sides (in span
    durations), and the largest |offset| over channels (seconds)."""
    n_classes, n_channels = span_before.shape
    support = np.zeros(n_classes)
    shift = np.zeros(n_classes)
    for k in range(n_classes):
        for c in range(n_channels):
            support[k] = max(support[k], span_before[k, c], span_after[k, c])
            shift[k] = max(shift[k], abs(offset[k, c]))
        support[k] *= truncation
    return support, shift


@njit(cache=True, inline="always")
def _held_half(dur, duration_cap, plateau):
    """Half the held middle stretch of an instance (see _shared._plateau_tau)."""
    if plateau == 0.0 or dur <= duration_cap:
        return 0.0
    return 0.5 * min(dur - duration_cap, plateau)


@njit(cache=True)
def _window_reach(dspan, dur, j0, j1, support, shift, duration_cap, plateau):
    """Seconds around a frame that can hold an instance reaching it (one utterance)."""
    reach = 0.0
    held = 0.0
    for j in range(j0, j1):
        reach = max(reach, dspan[j])
        held = max(held, _held_half(dur[j], duration_cap, plateau))
    return reach * support.max() + shift.max() + held


@njit(cache=True, inline="always")
def _unit_dominance(tau, span, power, cut, scale, dcut, want_power):
    """One instance's dominance per unit weight at tau = t - mu - offset, and
    its derivatives: ``(E, dE/dlog(span), dE/d(offset), dE/d(power))`` with
    E = (g - cut) * scale, g = exp(-x**p / p), x = |tau| / span (the
    truncation is the caller's test). dE/dpower only when *want_power*."""
    g = _dominance(tau, span, power)
    x = abs(tau) / span
    if power == 2.0:
        xp = x * x
    elif power == 1.0:
        xp = x
    else:
        xp = x**power
    e = (g - cut) * scale
    d_log_span = scale * g * xp  # dg/dlog(span) = g x^p
    d_offset = 0.0 if tau == 0.0 else d_log_span / tau  # -dg/dtau = g x^(p-1) sign(tau) / span
    d_power = 0.0
    if want_power:
        dg = 0.0 if x == 0.0 else g * (xp / power) * (1.0 / power - math.log(x))
        # cut and scale = 1 / (1 - cut) move with p too (the taper's g(truncation))
        d_power = scale * scale * dcut * (g - cut) + scale * (dg - dcut)
    return e, d_log_span, d_offset, d_power


@njit(cache=True)
def _cholesky_solve(a, b):
    """Solve a x = b in place for a symmetric positive definite a (n, n):
    a is overwritten by its Cholesky factor, b (n, r) by x. Raises
    ValueError when a is not positive definite (a kernel raises builtin
    exceptions only; the wrappers turn it into TrainingError). Plain loops: for the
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
                    span_after, weight, offset, power, cut, scale, order, truncation, epsilon, normalised,
                    clamp, lead, window, min_duration, duration_cap, plateau, hold, targets, gram, rhs, support, shift):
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
        reach = _window_reach(dspan, dur, j0, j1, support, shift, duration_cap, plateau)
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
                    win = _window_weight(t, mu[j], dur[j], lead, window)
                    if win > 0.0 and abs(dt) <= support[k] * dspan[j] + shift[k] + _held_half(dur[j], duration_cap, plateau):
                        tau = _plateau_tau(dt - offset[k, g], dur[j], duration_cap, plateau)
                        if tau <= 0.0:
                            span = span_before[k, g] * dspan[j]
                        else:
                            span = span_after[k, g] * dspan[j]
                        if abs(tau) <= truncation * span:
                            d = weight[k, g] * ((_dominance(tau, span, power[k]) - cut[k]) * scale[k] * win)
                            dom[na] = d
                            uu[na] = min(max(_animeme_time(dt, dur[j], min_duration, hold[k])[0], -clamp), clamp)
                            kk[na] = k
                            total += d
                            na += 1
                    j += 1
                norm = 1.0 / (epsilon + total) if normalised else 1.0
                cols[0] = 0
                vals[0] = 1.0
                n = 1
                for a in range(na):
                    x = dom[a] * norm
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
              weight, offset, power, cut, scale, order, truncation, epsilon, normalised, clamp, lead, window,
              min_duration, duration_cap, plateau, hold, targets, gram, rhs, n_chunks):
    """Add the DAM animeme-step normal equations to gram and rhs.

    Column 0 of the design is the rest pose (an intercept of ones); column
    1 + k * (order + 1) + m holds sum_{j: k(j)=k} Dhat_j(t) u_j**m. gram has
    shape (G, P, P): G = 1 when every channel shares the spans, weights and
    offsets (column 0 of span_before/after/weight/offset is used), else G =
    C and gram[c] uses channel c's. rhs (P, C) += Phi_c^T y_c.
    """
    support, shift = _class_support(span_before, span_after, offset, truncation)
    n_utt = frame_offsets.shape[0] - 1
    bounds = _chunks(n_utt, n_chunks)
    grams = np.zeros((n_chunks,) + gram.shape)
    rhss = np.zeros((n_chunks,) + rhs.shape)
    for c in prange(n_chunks):
        _dam_gram_chunk(bounds[c], bounds[c + 1], times, frame_offsets, cls, mu, dur, dspan,
                        instance_offsets, span_before, span_after, weight, offset, power, cut, scale, order,
                        truncation, epsilon, normalised, clamp, lead, window, min_duration, duration_cap, plateau,
                        hold, targets, grams[c], rhss[c], support, shift)
    for c in range(n_chunks):
        gram += grams[c]
        rhs += rhss[c]


@njit(cache=True)
def _dam_loss_chunk(q0, q1, times, frame_offsets, cls, mu, dur, dspan, instance_offsets, coef,
                    span_before, span_after, weight, offset, power, cut, scale, dcut, rest, truncation,
                    epsilon, normalised, clamp, lead, window, min_duration, duration_cap, plateau, hold, want_lead,
                    want_power, targets, pred, grad_before,
                    grad_after, grad_weight, grad_offset, grad_power, support, shift):
    n_coef = coef.shape[1]
    n_channels = coef.shape[2]
    most = _max_instances(instance_offsets)
    dom = np.zeros((most, n_channels))  # D
    d_span = np.zeros((most, n_channels))  # dD/dlog(sigma) of the side in use
    d_off = np.zeros((most, n_channels))  # dD/d(offset)
    d_pow = np.zeros((most, n_channels))  # dD/d(power)
    before_side = np.zeros((most, n_channels), np.bool_)
    amp = np.empty((most, n_channels))
    slope = np.zeros((most, n_channels))
    kk = np.empty(most, np.int64)
    loss = 0.0
    lead_grad = 0.0  # dE/dlead (the parameter lead is the lead in mu)
    for q in range(q0, q1):
        j0, j1 = instance_offsets[q], instance_offsets[q + 1]
        reach = _window_reach(dspan, dur, j0, j1, support, shift, duration_cap, plateau)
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
                win = _window_weight(t, mu[j], dur[j], lead, window)  # fixed: it follows the start
                if win == 0.0 or abs(dt) > support[k] * dspan[j] + shift[k] + _held_half(dur[j], duration_cap, plateau):
                    j += 1
                    continue
                p = power[k]
                last_span = -1.0
                last_tau = math.nan
                e = ds = do = dp = 0.0
                any_inside = False
                for c in range(n_channels):
                    tau = _plateau_tau(dt - offset[k, c], dur[j], duration_cap, plateau)
                    before = tau <= 0.0
                    span = (span_before[k, c] if before else span_after[k, c]) * dspan[j]
                    if span != last_span or tau != last_tau:  # channels sharing both share the exp
                        last_span, last_tau = span, tau
                        if abs(tau) <= truncation * span:
                            e, ds, do, dp = _unit_dominance(tau, span, p, cut[k], scale[k], dcut[k], want_power)
                        else:
                            e = ds = do = dp = 0.0
                    w = weight[k, c] * win
                    dom[na, c] = w * e
                    d_span[na, c] = w * ds
                    d_off[na, c] = w * do
                    d_pow[na, c] = w * dp
                    before_side[na, c] = before
                    any_inside = any_inside or e > 0.0
                if any_inside:
                    u, du_dt = _animeme_time(dt, dur[j], min_duration, hold[k])
                    held = u < -clamp or u > clamp
                    if held:
                        u = -clamp if u < 0.0 else clamp
                    if want_lead:
                        for c in range(n_channels):
                            a_val = coef[k, n_coef - 1, c]
                            a_slope = 0.0
                            for m in range(n_coef - 2, -1, -1):
                                a_slope = a_slope * u + a_val
                                a_val = a_val * u + coef[k, m, c]
                            amp[na, c] = a_val
                            slope[na, c] = 0.0 if held else a_slope * du_dt
                    else:
                        for c in range(n_channels):
                            amp[na, c] = coef[k, n_coef - 1, c]
                        for m in range(n_coef - 2, -1, -1):
                            for c in range(n_channels):
                                amp[na, c] = amp[na, c] * u + coef[k, m, c]
                    kk[na] = k
                    na += 1
                j += 1
            for c in range(n_channels):
                numerator = 0.0
                denominator = epsilon
                for a in range(na):
                    numerator += dom[a, c] * amp[a, c]
                    denominator += dom[a, c]
                mix = numerator / denominator if normalised else numerator
                value = rest[c] + mix
                pred[i, c] = value
                r = value - targets[i, c]
                loss += r * r
                gw = 2.0 * r
                if gw == 0.0:
                    continue
                inv = 1.0 / denominator if normalised else 1.0
                for a in range(na):
                    d = dom[a, c]
                    if d == 0.0:
                        continue
                    ka = kk[a]
                    dedd = gw * ((amp[a, c] - mix) * inv if normalised else amp[a, c])  # dE/dD
                    grad_weight[ka, c] += dedd * d  # dD/dlog(weight) = D
                    if before_side[a, c]:
                        grad_before[ka, c] += dedd * d_span[a, c]
                    else:
                        grad_after[ka, c] += dedd * d_span[a, c]
                    grad_offset[ka, c] += dedd * d_off[a, c]
                    if want_power:
                        grad_power[ka] += dedd * d_pow[a, c]
                    if want_lead:
                        # the lead moves the centre earlier: dtau/dlead = 1 = -dtau/doffset,
                        # and the animeme's u by du/dt (unless held)
                        lead_grad += -dedd * d_off[a, c] + gw * d * slope[a, c] * inv
    return loss, lead_grad


@njit(cache=True, parallel=True)
def _dam_loss(times, frame_offsets, cls, mu, dur, dspan, instance_offsets, coef, span_before,
              span_after, weight, offset, power, cut, scale, dcut, rest, truncation, epsilon, normalised, clamp,
              lead, window, min_duration, duration_cap, plateau, hold, want_lead, want_power, targets, pred,
              grad_before, grad_after, grad_weight, grad_offset, grad_power, grad_lead, n_chunks):
    """Squared error of DAM against targets, its prediction and gradients.

    Returns sum (w - y)**2 and writes pred (T, C); adds dE/dlog(sigma) to
    grad_before/grad_after (K, C) (the span used at tau <= 0 / tau > 0),
    dE/dlog(weight) to grad_weight (K, C), dE/d(offset) to grad_offset
    (K, C), when want_power dE/d(power) to grad_power (K,) and, when
    want_lead, dE/dlead to grad_lead[0] (lead shifts every centre earlier).
    Without a taper the truncation edge is held fixed (its jump is not
    differentiated); with one the dominance is continuous there.
    """
    support, shift = _class_support(span_before, span_after, offset, truncation)
    n_utt = frame_offsets.shape[0] - 1
    bounds = _chunks(n_utt, n_chunks)
    befores = np.zeros((n_chunks,) + grad_before.shape)
    afters = np.zeros((n_chunks,) + grad_after.shape)
    weights = np.zeros((n_chunks,) + grad_weight.shape)
    offsets = np.zeros((n_chunks,) + grad_offset.shape)
    powers = np.zeros((n_chunks,) + grad_power.shape)
    losses = np.zeros(n_chunks)
    leads = np.zeros(n_chunks)
    for c in prange(n_chunks):
        losses[c], leads[c] = _dam_loss_chunk(
            bounds[c], bounds[c + 1], times, frame_offsets, cls, mu, dur, dspan, instance_offsets,
            coef, span_before, span_after, weight, offset, power, cut, scale, dcut, rest, truncation, epsilon,
            normalised, clamp, lead, window, min_duration, duration_cap, plateau, hold, want_lead, want_power,
            targets, pred, befores[c], afters[c],
            weights[c], offsets[c], powers[c], support, shift)
    loss = 0.0
    for c in range(n_chunks):
        grad_before += befores[c]
        grad_after += afters[c]
        grad_weight += weights[c]
        grad_offset += offsets[c]
        grad_power += powers[c]
        grad_lead[0] += leads[c]
        loss += losses[c]
    return loss
