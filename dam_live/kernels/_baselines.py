"""The training kernels of the paper's baselines: Cohen-Massaro and MMM.

Losses, gradients and Cohen-Massaro's projected objective (targets solved
exactly), for :mod:`dam_live.train.baselines`; MMM's trajectories by a
banded Cholesky solve. Private: :mod:`dam_live.kernels.training` validates
their arguments. Compiled lazily, parallel in a fixed number of chunks, in
the packed layout of :mod:`._training`. Checked against NumPy references
and finite differences in ``tests/test_kernels_train.py``.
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
            e, de = _cm_exponent(tau, theta_back[k, c] if tau < 0.0 else theta_fwd[k, c], power)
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
