"""Public wrappers of the DAM training kernels: validation and output allocation.

The baselines' wrappers (Cohen-Massaro, MMM) are in :mod:`.baselines`.

Each function checks and converts its inputs (float64 / int32 / int64,
C-contiguous, writable), allocates the outputs and runs the private kernel
of :mod:`._training`, serially on small inputs and in a fixed number of
parallel chunks on large ones (bit-identical either way up to summation
order; see ``tests/test_kernels_train.py``). Bad inputs and singular
systems raise :class:`~dam_live.errors.TrainingError`.

The packed layout of utterances (``frame_offsets``, ``instance_offsets``)
is described in :mod:`._training`.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from ..errors import TrainingError
from ._training import _cholesky_solve, _class_support, _dam_gram, _dam_gram_chunk, _dam_loss, _dam_loss_chunk

__all__ = [
    "DamLoss",
    "cholesky_solve",
    "train_dam_gram",
    "train_dam_loss",
]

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


def _f64(a, ndim):
    a = np.ascontiguousarray(a, dtype=np.float64)
    if a.ndim != ndim:
        raise TrainingError(f"expected a {ndim}-D array, got shape {a.shape}")
    if not a.flags.writeable:  # numba takes mutable arrays (model arrays are read-only)
        a = a.copy()
    return a


def _i64(a):
    return np.ascontiguousarray(a, dtype=np.int64)


def _i32(a):
    return np.ascontiguousarray(a, dtype=np.int32)


def _check_packed(times, frame_offsets, instance_offsets, n_instances):
    if frame_offsets.shape != instance_offsets.shape or frame_offsets.ndim != 1:
        raise TrainingError("frame_offsets and instance_offsets must be 1-D of equal length (Q + 1)")
    if frame_offsets[0] != 0 or frame_offsets[-1] != times.shape[0] or np.any(np.diff(frame_offsets) < 0):
        raise TrainingError("frame_offsets must rise from 0 to the number of frames")
    if instance_offsets[0] != 0 or instance_offsets[-1] != n_instances or np.any(np.diff(instance_offsets) < 0):
        raise TrainingError("instance_offsets must rise from 0 to the number of instances")


def cholesky_solve(a, b):
    """x [shape=(n,) or (n, r)] solving a x = b for a symmetric positive
    definite a (n, n). Raises TrainingError if a is not positive definite."""
    a = np.array(a, dtype=np.float64, order="C")
    b = np.asarray(b, dtype=np.float64)
    vector = b.ndim == 1
    x = np.array(b.reshape(b.shape[0], -1), dtype=np.float64, order="C")
    if a.ndim != 2 or a.shape[0] != a.shape[1] or x.shape[0] != a.shape[0]:
        raise TrainingError(f"shapes do not match: a {a.shape}, b {b.shape}")
    try:
        _cholesky_solve(a, x)
    except ValueError as error:  # raised inside the kernel
        raise TrainingError(str(error)) from None
    return x[:, 0] if vector else x


def _dominance_params(span_before, weight, offset, power, taper, truncation):
    """The general dominance's arrays as the kernels take them: weight and
    offset (K, C) (ones / zeros when None), power (K,) (2: the Gaussian), and
    the taper's cut = g(truncation), scale = 1 / (1 - cut) and dcut/dpower (K,)
    (0, 1, 0 without a taper)."""
    K = span_before.shape[0]
    weight = np.ones_like(span_before) if weight is None else _f64(weight, 2)
    offset = np.zeros_like(span_before) if offset is None else _f64(offset, 2)
    power = np.full(K, 2.0) if power is None else np.array(np.broadcast_to(np.asarray(power, np.float64), (K,)))
    if weight.shape != span_before.shape or offset.shape != span_before.shape:
        raise TrainingError(f"weight and offset must have the spans' shape {span_before.shape}")
    if not np.all((power >= 0.5) & (power <= 4.0)):
        raise TrainingError(f"dominance powers must be in [0.5, 4], got {power.tolist()}")
    if taper:
        tp = float(truncation) ** power
        cut = np.exp(-tp / power)
        dcut = cut * (tp / power) * (1.0 / power - np.log(float(truncation)))
        scale = 1.0 / (1.0 - cut)
    else:
        cut, scale, dcut = np.zeros(K), np.ones(K), np.zeros(K)
    return weight, offset, power, cut, scale, dcut


def _holds(hold, K: int) -> np.ndarray:
    """The per-class holds (:func:`._shared._animeme_time`), zeros by default."""
    if hold is None:
        return np.zeros(K)
    hold = np.ascontiguousarray(hold, np.float64)
    if hold.shape != (K,) or not np.all(np.isfinite(hold)):
        raise TrainingError(f"hold must be {K} finite numbers of seconds, got {hold.tolist()}")
    return hold


def _windows(window) -> np.ndarray:
    """The kernels' (anticipation, carry-over) limits [shape=(2,)] from a number
    (the anticipation limit alone) or a pair; inf: no limit."""
    pair = np.array([window, math.inf] if np.ndim(window) == 0 else window, dtype=np.float64)
    if pair.shape != (2,) or not np.all(pair > 0):  # NaN fails the test too
        raise TrainingError(f"window must be seconds > 0 (or inf): a number or an (anticipation, carry-over) pair, got {window!r}")
    return pair


def train_dam_gram(times, frame_offsets, cls, mu, dur, dspan, instance_offsets, span_before, span_after,
                   *, order, truncation, epsilon, normalised, targets, channel_shared, weight=None, offset=None,
                   power=None, taper=False, clamp=math.inf, window=math.inf, lead=0.0, min_duration=0.0,
                   duration_cap=0.3, plateau=0.0, hold=None):
    """Normal equations of the DAM animeme step (see :func:`._training._dam_gram`).

    The dominance is the model's general one (:mod:`dam_live.model`):
    *weight* and *offset* (seconds) [shape=(K, C)] (default ones, zeros),
    *power* the shape exponent per class (a number or (K,); default 2, the
    Gaussian), *taper* (to zero at the truncation), *clamp* the bound of
    the animeme's normalised time (inf: none; 1/2 holds its end values), and
    *window* the anticipation limit (seconds before an instance's start,
    ``mu + lead - dur / 2``, that it first counts; inf: none; *lead* is the
    lead already subtracted from *mu*, so the window follows the start), or
    a pair of it and the carry-over limit (seconds after the end, ``mu +
    lead + dur / 2``, that it last counts), and
    *min_duration* the floor of the duration in the normalised time, and
    *plateau* the most seconds of an instance's length beyond *duration_cap*
    held at its dominance's peak, and *hold* [shape=(K,)] the seconds after
    its start over which a class plays its animeme's first half, holding
    A(0) after (silence; default 0: normalised time).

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
    weight, offset, power, cut, scale, _ = _dominance_params(span_before, weight, offset, power, taper, truncation)
    n_params = 1 + span_before.shape[0] * (order + 1)
    groups = 1 if channel_shared else targets.shape[1]
    gram = np.zeros((groups, n_params, n_params))
    rhs = np.zeros((n_params, targets.shape[1]))
    args = (times, frame_offsets, _i32(cls), mu, _f64(dur, 1), _f64(dspan, 1), instance_offsets,
            span_before, span_after, weight, offset, power, cut, scale, int(order), float(truncation),
            float(epsilon), bool(normalised), float(clamp), float(lead), _windows(window), float(min_duration),
            float(duration_cap), float(plateau), _holds(hold, span_before.shape[0]), targets, gram, rhs)
    if _serial(*targets.shape):
        _dam_gram_chunk(0, frame_offsets.shape[0] - 1, *args,
                        *_class_support(span_before, span_after, offset, float(truncation)))
    else:
        _dam_gram(*args, _n_chunks(frame_offsets.shape[0] - 1))
    return gram, rhs


class DamLoss(NamedTuple):
    """What :func:`train_dam_loss` returns (gradients of the squared error E)."""

    loss: float
    pred: np.ndarray  # [shape=(T, C)]
    grad_before: np.ndarray  # [shape=(K, C)], dE/dlog(sigma) where tau <= 0
    grad_after: np.ndarray  # [shape=(K, C)], dE/dlog(sigma_after) where tau > 0
    grad_lead: float  # dE/dlead, per second (0 unless want_lead)
    grad_weight: np.ndarray  # [shape=(K, C)], dE/dlog(weight)
    grad_offset: np.ndarray  # [shape=(K, C)], dE/d(offset), per second
    grad_power: np.ndarray  # [shape=(K,)], dE/d(power) (zeros unless want_power)


def train_dam_loss(times, frame_offsets, cls, mu, dur, dspan, instance_offsets, coef, span_before,
                   span_after, rest, *, truncation, epsilon, normalised, targets, want_lead=True,
                   weight=None, offset=None, power=None, taper=False, clamp=math.inf, window=math.inf,
                   lead=0.0, min_duration=0.0, duration_cap=0.3, plateau=0.0, hold=None,
                   want_power=False) -> DamLoss:
    """DAM squared error, prediction and gradients (see :func:`._training._dam_loss`),
    with the general dominance of :func:`train_dam_gram`."""
    times, targets, coef = _f64(times, 1), _f64(targets, 2), _f64(coef, 3)
    frame_offsets, instance_offsets = _i64(frame_offsets), _i64(instance_offsets)
    mu = _f64(mu, 1)
    _check_packed(times, frame_offsets, instance_offsets, mu.shape[0])
    pred = np.empty_like(targets)
    span_before, span_after = _f64(span_before, 2), _f64(span_after, 2)
    weight, offset, power, cut, scale, dcut = _dominance_params(
        span_before, weight, offset, power, taper, truncation
    )
    grads = [np.zeros((coef.shape[0], coef.shape[2])) for _ in range(4)]  # before, after, weight, offset
    grad_power = np.zeros(coef.shape[0])
    args = (times, frame_offsets, _i32(cls), mu, _f64(dur, 1), _f64(dspan, 1), instance_offsets, coef,
            span_before, span_after, weight, offset, power, cut, scale, dcut, _f64(rest, 1), float(truncation),
            float(epsilon), bool(normalised), float(clamp), float(lead), _windows(window), float(min_duration),
            float(duration_cap), float(plateau), _holds(hold, coef.shape[0]), bool(want_lead),
            bool(want_power), targets, pred,
            *grads, grad_power)
    if _serial(*targets.shape):
        loss, lead = _dam_loss_chunk(0, frame_offsets.shape[0] - 1, *args,
                                     *_class_support(span_before, span_after, offset, float(truncation)))
    else:
        grad_lead = np.zeros(1)
        loss = _dam_loss(*args, grad_lead, _n_chunks(frame_offsets.shape[0] - 1))
        lead = grad_lead[0]
    before, after, weight_grad, offset_grad = grads
    return DamLoss(float(loss), pred, before, after, float(lead), weight_grad, offset_grad, grad_power)
