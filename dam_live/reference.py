"""Plain NumPy DAM evaluator: the oracle the numba kernels are tested against.

Slow and simple on purpose: every frame against every instance, no
sliding window, no early exits. Use :func:`dam_live.synth.synthesize` for
real work.
"""

from __future__ import annotations

import numpy as np

from .model import DamModel
from .timeline import Instances

__all__ = ["evaluate_reference", "fade_weight", "limit_speed_reference"]


def fade_weight(t: np.ndarray, fade_start: np.ndarray, fade_length: float) -> np.ndarray:
    """Interrupt fade of an animeme: 1 before *fade_start*, a smoothstep to 0
    over *fade_length* seconds, 0 after. Broadcasts."""
    if fade_length <= 0:
        return np.where(t <= fade_start, 1.0, 0.0)
    with np.errstate(invalid="ignore"):
        x = np.clip((t - fade_start) / fade_length, 0.0, 1.0)
    x = np.where(np.isfinite(fade_start), x, 0.0)
    return 1.0 - x * x * (3.0 - 2.0 * x)


def animeme_time(model: DamModel, dt: np.ndarray, dur: np.ndarray, cls: np.ndarray) -> np.ndarray:
    """The animeme's unclamped normalised time at ``dt = t - mu`` [shape=(T, N)]
    of instances of durations *dur* and classes *cls* [shape=(N,)]:
    ``dt / max(dur, min_duration)``, or, for a class with a hold S
    (``silence_hold``), ``(t - start) / (2 S) - 1/2`` up to 0, then 0
    (S > 0), or 0, then ``1/2 - (end - t) / (2 |S|)`` from |S| before the end (S < 0)."""
    u = dt / np.maximum(dur, model.min_duration)[None, :]
    hold = model.hold_array()[cls][None, :]
    since = dt + 0.5 * dur[None, :]
    until = 0.5 * dur[None, :] - dt
    with np.errstate(divide="ignore", invalid="ignore"):
        settle = np.minimum(since / (2.0 * hold) - 0.5, 0.0)
        prepare = np.maximum(0.5 - until / (2.0 * np.abs(hold)), 0.0)
    return np.where(hold > 0, settle, np.where(hold < 0, prepare, u))


def evaluate_reference(
    model: DamModel, instances: Instances, times: np.ndarray, *, fade_length: float = 0.0
) -> np.ndarray:
    """Evaluate the model at *times*.

    Parameters
    ----------
    model : DamModel
    instances : Instances
        Phoneme instances (class, centre, duration, span duration, fade start).
    times : np.ndarray [shape=(T,), seconds]
    fade_length : float
        Seconds of the interrupt fade (only matters for faded instances).

    Returns
    -------
    np.ndarray [shape=(T, C)]
    """
    t = np.asarray(times, dtype=np.float64)[:, None, None]  # (T, 1, 1)
    animeme_class = instances.cls  # k + K * context group
    cls = animeme_class % model.n_classes  # the class: its dominance
    mu = instances.mu[None, :, None]  # (1, N, 1)
    dt = t - mu  # (T, N, 1)
    tau = dt - model.offset_array()[cls][None]  # (T, N, C): the dominance's own centre
    if model.plateau:
        half = 0.5 * np.clip(instances.dur - model.duration_cap, 0.0, model.plateau)[None, :, None]
        tau = np.sign(tau) * np.maximum(np.abs(tau) - half, 0.0)
    before, after = model.span_arrays()  # (K, C)
    span = np.where(tau <= 0, before[cls][None], after[cls][None]) * instances.dspan[None, :, None]
    x = np.abs(tau) / span
    power = model.power_array()[cls][None, :, None]  # (1, N, 1)
    shape = np.exp(-(x**power) / power)
    if model.taper:
        cut = np.exp(-(model.truncation**power) / power)
        shape = (shape - cut) / (1.0 - cut)
        inside = x < model.truncation
    else:
        inside = x <= model.truncation
    weight = model.weight_array()[cls][None]  # (1, N, C)
    dominance = np.where(inside, weight * shape, 0.0)  # (T, N, C)
    if model.anticipation_limit is not None:
        limit = model.anticipation_limit
        opens = instances.mu + model.lead - 0.5 * instances.dur - limit  # window opens L before the start
        x = np.clip((t - opens[None, :, None]) / limit, 0.0, 1.0)
        dominance = dominance * (x * x * (3.0 - 2.0 * x))
    if model.carryover_limit is not None:
        limit = model.carryover_limit
        closes = instances.mu + model.lead + 0.5 * instances.dur + limit  # window closes R after the end
        x = np.clip((closes[None, :, None] - t) / limit, 0.0, 1.0)
        dominance = dominance * (x * x * (3.0 - 2.0 * x))
    u = np.clip(animeme_time(model, dt[..., 0], instances.dur, cls)[..., None], -model.clamp, model.clamp)
    if model.context_coefficients is None:
        coefficients = model.coefficients[cls]  # (N, M+1, C)
    else:  # the animeme of the class after the group of the class before
        group = animeme_class // model.n_classes
        coefficients = model.context_coefficients[group, cls]
    powers = u[..., None] ** np.arange(model.order + 1)  # (T, N, 1, M+1)
    animeme = np.einsum("tnxm,nmc->tnc", powers, coefficients)
    fade = fade_weight(t, instances.fade[None, :, None], fade_length)
    if model.output_form == "normalised":
        # faded out of the denominator too, so a faded stream is rest + fade * mix
        numerator = (fade * fade * dominance * animeme).sum(axis=1)
        return model.rest_pose + numerator / (model.epsilon + (fade * dominance).sum(axis=1))
    return model.rest_pose + (fade * dominance * animeme).sum(axis=1)


def limit_speed_reference(times: np.ndarray, frames: np.ndarray, max_speed: float) -> np.ndarray:
    """The model's speed limit over *frames* [shape=(T, C)] at *times*, in
    order, from no previous frame: frame i moves at most
    ``max_speed * |times[i] - times[i-1]|`` per channel from limited frame i - 1."""
    out = np.array(frames, dtype=np.float64)
    for i in range(1, len(out)):
        step = max_speed * abs(times[i] - times[i - 1])
        out[i] = out[i - 1] + np.clip(out[i] - out[i - 1], -step, step)
    return out
