"""Public wrappers of the baselines' training kernels (Cohen-Massaro, MMM).

As :mod:`.training` does for DAM: each function checks and converts its
inputs, allocates the outputs and runs the private kernel of
:mod:`._baselines`, serially on small inputs and in a fixed number of
parallel chunks (or channels) on large ones. :func:`train_cm_channel`
computes one channel without holding the GIL, for a caller's threads. Bad
inputs and singular systems raise :class:`~dam_live.errors.TrainingError`.
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import TrainingError
from ._baselines import (
    CM_SKIP,
    _cm_channel,
    _cm_column,
    _cm_loss,
    _cm_loss_chunk,
    _cm_projected,
    _mmm_loss,
    _mmm_loss_chunk,
)
from .training import _check_packed, _f64, _i32, _i64, _n_chunks, _serial

__all__ = ["CM_SKIP", "train_cm_channel", "train_cm_loss", "train_cm_projected", "train_mmm_loss"]


def train_cm_loss(times, frame_offsets, cls, mu, instance_offsets, alpha, theta_back, theta_fwd, offset,
                  target, *, power, targets, want_grad=True):
    """Cohen-Massaro squared error, prediction and gradients (see :func:`._baselines._cm_loss`).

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


def _skip_log(skip):
    skip = float(skip)
    if not 0.0 <= skip < 1.0:
        raise TrainingError(f"skip must be in [0, 1) (0: no skipping), got {skip!r}")
    return math.inf if skip == 0.0 else -math.log(skip)


def train_cm_projected(times, frame_offsets, cls, mu, instance_offsets, alpha, theta_back, theta_fwd,
                       offset, *, power, ridge, targets, channel=None, skip=CM_SKIP):
    """The Cohen-Massaro projected objective (see :func:`._baselines._cm_projected`).

    With *channel* = c only that channel is computed: the loss is channel
    c's and only column c of the outputs is filled (channels are independent).
    *skip* (default :data:`CM_SKIP`, 1e-12; 0: none) leaves a segment out at
    the frames where its dominance is below that fraction of the frame's largest.

    Returns (loss, pred (T, C), target (K, C), grad_log_alpha,
    grad_log_theta_back, grad_log_theta_fwd, grad_offset), gradients (K, C).
    Raises TrainingError when the targets' system is singular (ridge 0 and
    a class no frame sees).
    """
    times, targets, alpha = _f64(times, 1), _f64(targets, 2), _f64(alpha, 2)
    frame_offsets, instance_offsets = _i64(frame_offsets), _i64(instance_offsets)
    mu = _f64(mu, 1)
    _check_packed(times, frame_offsets, instance_offsets, mu.shape[0])
    pred = np.empty_like(targets)
    target = np.empty_like(alpha)
    grads = [np.zeros_like(alpha) for _ in range(4)]
    args = (times, frame_offsets, _i32(cls), mu, instance_offsets, alpha, _f64(theta_back, 2),
            _f64(theta_fwd, 2), _f64(offset, 2), float(power), float(ridge), _skip_log(skip), targets, pred,
            target, *grads)
    if channel is not None and not 0 <= channel < alpha.shape[1]:
        raise TrainingError(f"channel {channel!r} out of range")
    try:  # the targets' Cholesky solve raises ValueError inside the kernel
        if channel is not None:
            return (_cm_channel(int(channel), *args), pred, target, *grads)
        if _serial(*targets.shape):
            loss = sum(_cm_channel(c, *args) for c in range(alpha.shape[1]))
        else:
            loss = _cm_projected(*args)
    except ValueError as error:
        raise TrainingError(f"Cohen-Massaro targets: {error} (use a ridge > 0)") from None
    return (loss, pred, target, *grads)


def train_cm_channel(times, frame_offsets, cls, mu, instance_offsets, alpha, theta_back, theta_fwd, offset,
                     *, power, ridge, targets, skip=CM_SKIP):
    """One channel's Cohen-Massaro projected objective (see :func:`._baselines._cm_column`).

    The same numbers as :func:`train_cm_projected` for that channel, from
    that channel's parameters alone: alpha, theta_back, theta_fwd (1/s),
    offset (s) [shape=(K,)] and targets [shape=(T,)]. The kernel releases
    the GIL: calls for different channels may run in threads at once.

    Returns (loss, pred (T,), target (K,), grad_log_alpha,
    grad_log_theta_back, grad_log_theta_fwd, grad_offset), gradients (K,).
    Raises TrainingError on mismatched shapes or a singular targets' system.
    """
    times, targets, alpha = _f64(times, 1), _f64(targets, 1), _f64(alpha, 1)
    frame_offsets, instance_offsets = _i64(frame_offsets), _i64(instance_offsets)
    mu, cls = _f64(mu, 1), _i32(cls)
    theta_back, theta_fwd, offset = _f64(theta_back, 1), _f64(theta_fwd, 1), _f64(offset, 1)
    _check_packed(times, frame_offsets, instance_offsets, mu.shape[0])
    if targets.shape != times.shape:
        raise TrainingError(f"targets {targets.shape} must hold one value per frame {times.shape}: pass one channel's column")
    if not alpha.shape == theta_back.shape == theta_fwd.shape == offset.shape:
        raise TrainingError("alpha, theta_back, theta_fwd and offset must all be (K,): one channel's column of each")
    if cls.shape != mu.shape or (cls.size and not 0 <= cls.min() <= cls.max() < alpha.shape[0]):
        raise TrainingError(f"cls must give each of the {mu.shape[0]} segments a class in 0 .. {alpha.shape[0] - 1}")
    pred = np.empty_like(targets)
    target = np.empty_like(alpha)
    grad = np.empty((4, alpha.shape[0]))
    try:
        loss = _cm_column(times, frame_offsets, cls, mu, instance_offsets, alpha, theta_back, theta_fwd, offset,
                          float(power), float(ridge), _skip_log(skip), targets, pred, target, grad)
    except ValueError as error:
        raise TrainingError(f"Cohen-Massaro targets: {error} (use a ridge > 0)") from None
    return (loss, pred, target, *grad)


def train_mmm_loss(frame_offsets, labels, weights, means, precision, *, smoothing, order, targets,
                   want_grad=True):
    """MMM trajectories, squared error and gradients (see :func:`._baselines._mmm_loss`).

    smoothing is lambda, one value or one per channel (C,).

    Returns (loss, pred (T, C), grad_means (K, C), grad_log_precision (K, C)).
    """
    if order not in (1, 2):
        raise TrainingError(f"difference order must be 1 or 2, got {order!r}")
    frame_offsets = _i64(frame_offsets)
    targets, means = _f64(targets, 2), _f64(means, 2)
    smoothing = np.array(np.broadcast_to(np.asarray(smoothing, np.float64), (means.shape[1],)))
    if frame_offsets[0] != 0 or frame_offsets[-1] != targets.shape[0] or np.any(np.diff(frame_offsets) < 0):
        raise TrainingError("frame_offsets must rise from 0 to the number of frames")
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
