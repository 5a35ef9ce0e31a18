"""The training kernels of the paper's baselines: Cohen-Massaro and MMM.

Losses, gradients and Cohen-Massaro's projected objective (targets solved
exactly), for :mod:`dam_live.train.baselines`; MMM's trajectories by a
banded Cholesky solve. Private: :mod:`dam_live.kernels.baselines` validates
their arguments. Compiled lazily, parallel in a fixed number of chunks (or
per channel), in the packed layout of :mod:`._training`. The per-channel
Cohen-Massaro kernel (:func:`_cm_column`) releases the GIL, so a fit runs
its channels' searches in threads. Checked against NumPy references and
finite differences in ``tests/test_kernels_baselines.py``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from ._shared import _cm_exponent
from ._training import _cholesky_solve, _chunks, _max_instances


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
                    e, de = _cm_exponent(tau, theta_back[k, c] if tau < 0.0 else theta_fwd[k, c], power)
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


#: A segment whose dominance at a frame is below this fraction of the frame's
#: largest is skipped there: each skipped one moves the frame's normalised
#: weights by less than this. The kernels take it as a log (-log CM_SKIP).
CM_SKIP = 1e-12
#: Below this log dominance (of a frame's largest) plain exp(-theta |tau|)
#: nears underflow: such utterances are scaled per frame (one exp per pair).
_CM_LOG_FLOOR = -600.0
#: The geometric recurrence of evenly spaced frames restarts from an exp every
#: _CM_RUN frames and is used only where theta * drift (the exponent's error
#: from the frames' rounding off an even grid) is at most _CM_DRIFT: its
#: weights agree with one exp per frame to ~1e-12 relative (GRID's 25 fps
#: frames: drift 9e-16 s, so every theta up to 1000/s).
_CM_RUN = 32
_CM_DRIFT = 1e-12


@njit(cache=True, inline="always")
def _dot(x, y, r0, r1):
    """sum x[r] y[r] over r0 <= r < r1, in four running sums (a fixed order
    the compiler can vectorise without reassociating)."""
    s0, s1, s2, s3 = 0.0, 0.0, 0.0, 0.0
    r = r0
    while r + 4 <= r1:
        s0 += x[r] * y[r]
        s1 += x[r + 1] * y[r + 1]
        s2 += x[r + 2] * y[r + 2]
        s3 += x[r + 3] * y[r + 3]
        r += 4
    while r < r1:
        s0 += x[r] * y[r]
        r += 1
    return (s0 + s1) + (s2 + s3)


@njit(cache=True, nogil=True, error_model="numpy")
def _cm_weights(times, centre, log_alpha, theta_back, theta_fwd, power, skip_log, w, lo, hi, peak):
    """Normalised dominances of one utterance in one channel.

    times (T_q,) of the utterance's frames; per segment a (n_q,) its centre
    (s, offset included), log alpha and rates (1/s). Writes lo[a], hi[a]
    (frames 0 .. T_q) and, for frames r in [lo[a], hi[a]), the weight
    w[a, r] = D_a(t_r) / sum_b D_b(t_r). Outside that range segment a's
    dominance is below exp(-skip_log) of the frame's largest and counts as
    zero (skip_log = inf: every frame counts). peak (T_q,) is scratch.
    """
    n, m = centre.shape[0], times.shape[0]
    for r in range(m):
        peak[r] = -np.inf
    # Log dominances and each frame's largest; frames before the centre
    # (tau < 0) take theta_back, the rest theta_fwd.
    for a in range(n):
        split = np.searchsorted(times, centre[a])
        row = w[a]
        la, tb, tf, c = log_alpha[a], theta_back[a], theta_fwd[a], centre[a]
        if power == 1.0:
            for r in range(split):
                row[r] = la - tb * (c - times[r])
                peak[r] = max(peak[r], row[r])
            for r in range(split, m):
                row[r] = la - tf * (times[r] - c)
                peak[r] = max(peak[r], row[r])
        else:
            for r in range(split):
                row[r] = la - tb * (c - times[r]) ** power
                peak[r] = max(peak[r], row[r])
            for r in range(split, m):
                row[r] = la - tf * (times[r] - c) ** power
                peak[r] = max(peak[r], row[r])
    lowest = np.inf
    for r in range(m):
        lowest = min(lowest, peak[r])
    # Evenly spaced frames (power 1): drift bounds |t_r - t_s - (r - s) step|.
    step = (times[m - 1] - times[0]) / (m - 1) if m > 1 else 0.0
    drift = 0.0
    for r in range(m):
        drift = max(drift, abs(times[r] - times[0] - r * step))
    drift *= 2.0
    even = power == 1.0 and step > 0.0
    # Each segment's frames within skip_log of the frame's largest: scanned
    # from both ends, so only the skipped frames are visited twice.
    for a in range(n):
        row = w[a]
        first = 0
        while first < m and row[first] < peak[first] - skip_log:
            first += 1
        last = m
        while last > first and row[last - 1] < peak[last - 1] - skip_log:
            last -= 1
        lo[a], hi[a] = first, last
        if lowest < _CM_LOG_FLOOR:  # some frame near underflow: scaled by the frame's largest
            for r in range(first, last):
                row[r] = math.exp(row[r] - peak[r])
        elif even and max(theta_back[a], theta_fwd[a]) * drift <= _CM_DRIFT:
            # Each side of the centre a geometric sequence: one exp per run of
            # _CM_RUN frames, a product per frame (exp dominates otherwise).
            split = min(max(np.searchsorted(times, centre[a]), first), last)
            ratio = math.exp(-theta_fwd[a] * step)
            for r0 in range(split, last, _CM_RUN):
                e = math.exp(row[r0])
                for r in range(r0, min(r0 + _CM_RUN, last)):
                    row[r] = e
                    e *= ratio
            ratio = math.exp(-theta_back[a] * step)
            for r1 in range(split, first, -_CM_RUN):
                e = math.exp(row[r1 - 1])
                for r in range(r1 - 1, max(r1 - 1 - _CM_RUN, first - 1), -1):
                    row[r] = e
                    e *= ratio
        else:
            for r in range(first, last):
                row[r] = math.exp(row[r])
    for r in range(m):
        peak[r] = 0.0
    for a in range(n):
        row = w[a]
        for r in range(lo[a], hi[a]):
            peak[r] += row[r]
    for r in range(m):
        peak[r] = 1.0 / peak[r] if peak[r] > 0.0 else 0.0
    for a in range(n):
        row = w[a]
        for r in range(lo[a], hi[a]):
            row[r] *= peak[r]


@njit(cache=True, nogil=True, error_model="numpy")
def _cm_column(times, frame_offsets, cls, mu, instance_offsets, alpha, theta_back, theta_fwd, offset, power,
               ridge, skip_log, targets, pred, target, grad):
    """The projected objective of one channel (see :func:`_cm_projected`).

    Parameters are that channel's, by class: alpha, theta_back, theta_fwd,
    offset (K,); targets and pred (T,). Writes pred, target (K,) and grad
    (4, K): dE/dlog(alpha), dE/dlog(theta_back), dE/dlog(theta_fwd),
    dE/d(offset). Returns the error. Touches nothing shared with another
    channel's call and holds no GIL: channels can run in threads.

    The weights are computed once per call and kept (one row of T_q per
    segment, n_q T_q per utterance: ~6 MB on 500 GRID utterances) for the
    second pass, which needs the solved targets.
    """
    n_classes = alpha.shape[0]
    n_utt = frame_offsets.shape[0] - 1
    n_inst = mu.shape[0]
    # Row a of utterance q starts at base[q] + (a - j0) * T_q.
    base = np.empty(n_utt + 1, np.int64)
    base[0] = 0
    for q in range(n_utt):
        base[q + 1] = base[q] + (instance_offsets[q + 1] - instance_offsets[q]) * (frame_offsets[q + 1] - frame_offsets[q])
    weights = np.empty(base[n_utt])
    lo = np.empty(n_inst, np.int64)
    hi = np.empty(n_inst, np.int64)
    peak = np.empty(times.shape[0])
    centre = np.empty(n_inst)
    log_alpha = np.empty(n_inst)
    tb = np.empty(n_inst)
    tf = np.empty(n_inst)
    for j in range(n_inst):
        k = cls[j]
        centre[j] = mu[j] + offset[k]
        log_alpha[j] = math.log(alpha[k])
        tb[j] = theta_back[k]
        tf[j] = theta_fwd[k]
    gram = np.zeros((n_classes, n_classes))
    rhs = np.zeros((n_classes, 1))
    for q in range(n_utt):
        j0, j1 = instance_offsets[q], instance_offsets[q + 1]
        f0, f1 = frame_offsets[q], frame_offsets[q + 1]
        n, m = j1 - j0, f1 - f0
        w = weights[base[q]:base[q + 1]].reshape((n, m))
        _cm_weights(times[f0:f1], centre[j0:j1], log_alpha[j0:j1], tb[j0:j1], tf[j0:j1], power, skip_log, w,
                    lo[j0:j1], hi[j0:j1], peak[f0:f1])
        # Phi^T Phi and Phi^T y by pairs of segments over the frames both reach.
        y = targets[f0:f1]
        for a in range(n):
            ka, la, ha = cls[j0 + a], lo[j0 + a], hi[j0 + a]
            row = w[a]
            rhs[ka, 0] += _dot(row, y, la, ha)
            for b in range(a, n):
                r0, r1 = max(la, lo[j0 + b]), min(ha, hi[j0 + b])
                if r0 >= r1:
                    continue
                s = _dot(row, w[b], r0, r1)
                kb = cls[j0 + b]
                gram[ka, kb] += s
                if b != a:
                    gram[kb, ka] += s
    for k in range(n_classes):
        gram[k, k] += ridge
    _cholesky_solve(gram, rhs)
    loss = 0.0
    for k in range(n_classes):
        target[k] = rhs[k, 0]
        loss += ridge * rhs[k, 0] * rhs[k, 0]
    grad[:, :] = 0.0
    for q in range(n_utt):
        j0, j1 = instance_offsets[q], instance_offsets[q + 1]
        f0, f1 = frame_offsets[q], frame_offsets[q + 1]
        n, m = j1 - j0, f1 - f0
        w = weights[base[q]:base[q + 1]].reshape((n, m))
        f = pred[f0:f1]
        t = times[f0:f1]
        f[:] = 0.0
        for a in range(n):
            tk = target[cls[j0 + a]]
            row = w[a]
            for r in range(lo[j0 + a], hi[j0 + a]):
                f[r] += row[r] * tk
        # peak becomes 2 (F - y): dE/dw_a = 2 (F - y) (T_a - F) at each frame.
        u = peak[f0:f1]
        for r in range(m):
            res = f[r] - targets[f0 + r]
            loss += res * res
            u[r] = 2.0 * res
        # Per segment, sums over its frames on each side of its centre; its
        # rates multiply them once.
        for a in range(n):
            j = j0 + a
            k = cls[j]
            tk, c = target[k], centre[j]
            row = w[a]
            r0, r1 = lo[j], hi[j]
            split = min(max(np.searchsorted(t, c), r0), r1)
            s_back, x_back, d_back = 0.0, 0.0, 0.0
            for r in range(r0, split):  # tau < 0
                g = u[r] * (tk - f[r]) * row[r]
                s_back += g
                if power == 1.0:
                    x_back += g * (c - t[r])
                else:
                    x = (c - t[r]) ** power
                    x_back += g * x
                    d_back += g * x / (c - t[r])
            s_fwd, x_fwd, d_fwd = 0.0, 0.0, 0.0
            for r in range(split, r1):  # tau >= 0
                g = u[r] * (tk - f[r]) * row[r]
                s_fwd += g
                if t[r] > c:  # d|tau|/d(offset) is 0 at tau = 0
                    if power == 1.0:
                        x_fwd += g * (t[r] - c)
                        d_fwd += g
                    else:
                        x = (t[r] - c) ** power
                        x_fwd += g * x
                        d_fwd += g * x / (t[r] - c)
            grad[0, k] += s_back + s_fwd
            grad[1, k] -= theta_back[k] * x_back
            grad[2, k] -= theta_fwd[k] * x_fwd
            # d(theta |tau|**p)/d(offset) = theta p |tau|**p / |tau| before the centre, minus that after.
            if power == 1.0:
                grad[3, k] -= theta_back[k] * s_back - theta_fwd[k] * d_fwd
            else:
                grad[3, k] -= power * (theta_back[k] * d_back - theta_fwd[k] * d_fwd)
    return loss


@njit(cache=True)
def _cm_channel(c, times, frame_offsets, cls, mu, instance_offsets, alpha, theta_back, theta_fwd,
                offset, power, ridge, skip_log, targets, pred, target, grad_alpha, grad_back, grad_fwd,
                grad_offset):
    """Channel c of :func:`_cm_projected` through :func:`_cm_column`; writes
    only column c of the (T, C) and (K, C) outputs."""
    n_classes = alpha.shape[0]
    pred_c = np.empty(targets.shape[0])
    target_c = np.empty(n_classes)
    grad = np.empty((4, n_classes))
    loss = _cm_column(times, frame_offsets, cls, mu, instance_offsets, np.ascontiguousarray(alpha[:, c]),
                      np.ascontiguousarray(theta_back[:, c]), np.ascontiguousarray(theta_fwd[:, c]),
                      np.ascontiguousarray(offset[:, c]), power, ridge, skip_log,
                      np.ascontiguousarray(targets[:, c]), pred_c, target_c, grad)
    pred[:, c] = pred_c
    for k in range(n_classes):
        target[k, c] = target_c[k]
        grad_alpha[k, c] += grad[0, k]
        grad_back[k, c] += grad[1, k]
        grad_fwd[k, c] += grad[2, k]
        grad_offset[k, c] += grad[3, k]
    return loss


@njit(cache=True, parallel=True)
def _cm_projected(times, frame_offsets, cls, mu, instance_offsets, alpha, theta_back, theta_fwd,
                  offset, power, ridge, skip_log, targets, pred, target, grad_alpha, grad_back, grad_fwd,
                  grad_offset):
    """Cohen-Massaro with its targets solved: the projected objective.

    Per channel (in parallel), with the dominances fixed, the targets solve
    the ridge least squares ``(Phi^T Phi + ridge I) T = Phi^T y`` (Phi[i, k]
    = sum_{s: k(s)=k} D_s / sum_s D_s); then the error ``sum (F - y)**2 + ridge ||T||**2`` and its
    gradients by log(alpha), log(theta_back), log(theta_fwd) and the offset
    are added (T held at its optimum: by the envelope theorem these are the
    gradients of the projected objective). A segment is left out at the
    frames where its dominance is below exp(-skip_log) of the frame's largest
    (see :data:`CM_SKIP`). Writes pred (T, C) and target (K, C); returns the
    error (summed over channels in channel order).
    """
    n_channels = alpha.shape[1]
    losses = np.zeros(n_channels)
    for c in prange(n_channels):
        losses[c] = _cm_channel(c, times, frame_offsets, cls, mu, instance_offsets, alpha, theta_back,
                                theta_fwd, offset, power, ridge, skip_log, targets, pred, target, grad_alpha,
                                grad_back, grad_fwd, grad_offset)
    loss = 0.0
    for c in range(n_channels):
        loss += losses[c]
    return loss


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
