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

from ._shared import _dominance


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
                            d = weight[k, g] * _dominance(dt, span, 1.0 if laplace else 2.0)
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
                            last_d = _dominance(dt, span, 1.0 if laplace else 2.0)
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
