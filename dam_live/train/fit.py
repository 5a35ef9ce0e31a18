"""Fitting a DAM model to recorded captures: the paper's EM-style optimisation.

The objective (``../shared/reference/models.md``) over the animeme
coefficients a, the rest pose r and the spans sigma (and, as options, the
carry-over spans and a lead time) is::

    E = sum_i || y_i - w(t_i) ||^2 + ridge * ||a||^2

summed over every frame of every training utterance (the rest pose is not
penalised). It alternates two steps until E falls by less than
``tolerance`` (relative) in a round:

1. **Animeme step** (spans fixed): w is linear in (r, a). The design matrix
   has an intercept column (the rest pose) and one column per class and
   power, ``sum_{j: k(j)=k} Dhat_j(t_i) u_ij**m`` (Dhat = D in the sum form,
   D / (epsilon + sum D) in the normalised form). The ridge system
   ``(Phi^T Phi + ridge I') x = Phi^T Y`` is solved exactly; all channels
   share one factorisation (with per-channel spans each channel has its own).
   The first round starts from sigma = ``sigma_init`` with this exact step,
   which subsumes the per-class polynomial initialisation of models.md.
2. **Dominance step** (coefficients fixed): the log spans (and the lead)
   move by a bounded quasi-Newton search (scipy L-BFGS-B, bounds
   ``sigma_bounds``, at most ``dominance_iterations`` iterations) with the
   analytic gradient ``dD/dsigma = D (t - mu)^2 / (sigma^3 dspan^2)``.

Classes: every canonical phoneme with at least ``min_frames`` frames in the
data gets one; the others (unseen, or too rare) fall back through
:func:`dam_live.model.default_fallbacks`, and the model's metadata says
which and why. Mean durations are the data's mean segment duration per
phoneme. The fit is deterministic: no random initialisation, fixed
iteration counts, and the data's order does not matter beyond rounding.
"""

from __future__ import annotations

import datetime as _datetime
import math
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Mapping, NamedTuple, Sequence

import numpy as np

from .. import __version__
from ..errors import TrainingError
from ..io.capture import Utterance
from ..kernels.training import cholesky_solve, train_dam_gram, train_dam_loss
from ..model import OUTPUT_FORMS, DamModel, default_fallbacks
from ..phonemes import PHONEMES
from ..timeline import instances_from_segments, resolve_segments
from .channels import resolve_channels

# scipy and tqdm (the optional "train" extra) are imported where they are
# used: packing and choose_classes run without them (dam-live preview --compare).

__all__ = [
    "DEFAULT_RIDGE",
    "FIT_DEFAULTS",
    "Packed",
    "FitResult",
    "common_channels",
    "pack_utterances",
    "fit_dam",
    "fit_settings",
    "round_significant",
]

#: Default ridge strength (units of the summed squared error, signals in [0, 1]).
DEFAULT_RIDGE = 1.0

#: The keyword settings of :func:`fit_dam` and their defaults (recorded in
#: every trained model's metadata, so a model can be re-fitted as it was).
FIT_DEFAULTS: dict[str, Any] = {
    "order": 3,
    "output_form": "normalised",
    "ridge": DEFAULT_RIDGE,
    "truncation": 3.0,
    "duration_cap": 0.3,
    "epsilon": 1e-4,
    "sigma_init": 0.5,
    "sigma_bounds": (0.05, 3.0),
    "per_channel_spans": False,
    "separate_spans": True,
    "learn_lead": False,
    "learn_weights": False,
    "per_channel_weights": False,
    "weight_bounds": (0.01, 100.0),
    "hold_ends": False,
    "dominance": "gaussian",
    "fix_rest": False,
    "lead": 0.0,
    "lead_bounds": (-0.2, 0.2),
    "min_frames": 25,
    "max_rounds": 30,
    "tolerance": 1e-5,
    "dominance_iterations": 20,
    "significant_digits": 7,
    "method": "projected",
}

_PHONEME_INDEX = {p: i for i, p in enumerate(PHONEMES)}


class Packed(NamedTuple):
    """Utterances packed one after another as the training kernels take them.

    Frames of utterance q are rows ``frame_offsets[q]:frame_offsets[q+1]``,
    its instances ``instance_offsets[q]:instance_offsets[q+1]`` (sorted by
    centre). Phonemes are indices into :data:`dam_live.phonemes.PHONEMES`.

    uids : tuple of str, Q utterance ids
    channels : tuple of str, C channel names
    times : float64 [shape=(T,), seconds, per utterance]
    targets : float64 [shape=(T, C)], recorded signals
    frame_offsets, instance_offsets : int64 [shape=(Q+1,)]
    phoneme : int32 [shape=(N,)], phoneme of each instance
    centre : float64 [shape=(N,), seconds], segment centre (no lead)
    dur, dspan : float64 [shape=(N,), seconds], duration and capped duration
    frame_phoneme : int32 [shape=(T,)], phoneme of the segment holding each frame
    frame_duration : float64 [shape=(T,), seconds], that segment's duration
    """

    uids: tuple[str, ...]
    channels: tuple[str, ...]
    times: np.ndarray
    targets: np.ndarray
    frame_offsets: np.ndarray
    instance_offsets: np.ndarray
    phoneme: np.ndarray
    centre: np.ndarray
    dur: np.ndarray
    dspan: np.ndarray
    frame_phoneme: np.ndarray
    frame_duration: np.ndarray

    @property
    def n_frames(self) -> int:
        return int(self.times.shape[0])

    def phoneme_frames(self) -> np.ndarray:
        """int64 [shape=(len(PHONEMES),)]: frames per phoneme."""
        return np.bincount(self.frame_phoneme, minlength=len(PHONEMES))


@dataclass(frozen=True)
class FitResult:
    """What :func:`fit_dam` returns.

    model : DamModel, the fitted model (coefficients rounded as saved)
    history : list of float, E after each round
    rounds : int
    converged : bool, the search ended on the tolerance (or L-BFGS-B's own
        convergence test); ``info["stop_reason"]`` says why it stopped
    train_rmse : float, RMSE per frame and channel on the training frames
    seconds : float, wall time of the fit (without loading)
    """

    model: DamModel
    history: list[float]
    rounds: int
    converged: bool
    train_rmse: float
    seconds: float
    info: dict = field(default_factory=dict)


def common_channels(utterances: Sequence[Utterance]) -> tuple[str, ...]:
    """Channels every utterance has, in the first utterance's order."""
    if not utterances:
        return ()
    shared = set(utterances[0].channels)
    for utterance in utterances[1:]:
        shared &= set(utterance.channels)
    return tuple(c for c in utterances[0].channels if c in shared)


def _identity_model(duration_cap: float) -> DamModel:
    # One class per canonical phoneme: class index == phoneme index.
    return DamModel(
        channels=("x",), classes=PHONEMES, order=0, coefficients=np.zeros((len(PHONEMES), 1, 1)),
        sigma=np.ones(len(PHONEMES)), duration_cap=duration_cap,
    )


def pack_utterances(
    utterances: Sequence[Utterance], channels: Sequence[str], *, duration_cap: float = 0.3
) -> Packed:
    """Pack utterances for the training kernels, with the evaluator's event policy.

    Segments come from :func:`dam_live.timeline.resolve_segments` (gaps
    filled with silence, overlaps clipped), so training sees the instances
    synthesis will use.

    Raises
    ------
    TrainingError
        An utterance lacks a channel, has no events, non-finite values, or
        its times are not increasing.
    """
    identity = _identity_model(duration_cap)
    times, targets, frame_counts = [], [], [0]
    phoneme, centre, dur, dspan, counts = [], [], [], [], [0]
    frame_phoneme, frame_duration = [], []
    channels = tuple(channels)
    for utterance in utterances:
        missing = [c for c in channels if c not in utterance.channels]
        if missing:
            raise TrainingError(f"utterance {utterance.uid!r} has no channel {missing[0]!r}")
        values = utterance.select(channels).values
        t = np.asarray(utterance.times, np.float64)
        if t.ndim != 1 or t.size != values.shape[0] or t.size == 0:
            raise TrainingError(f"utterance {utterance.uid!r}: times and values do not match")
        if np.any(np.diff(t) <= 0) or not np.all(np.isfinite(t)):
            raise TrainingError(f"utterance {utterance.uid!r}: frame times must increase")
        if not np.all(np.isfinite(values)):
            raise TrainingError(f"utterance {utterance.uid!r}: values contain NaN or infinity")
        if not utterance.events:
            raise TrainingError(f"utterance {utterance.uid!r} has no phoneme events")
        try:
            segments, _ = resolve_segments(identity, utterance.events, strict=False)
        except Exception as error:  # PhonemeError from an unknown label
            raise TrainingError(f"utterance {utterance.uid!r}: {error}") from None
        instances = instances_from_segments(identity, segments)
        order = np.argsort(instances.mu, kind="stable")
        starts = np.array([s for _, s, _ in segments])
        ends = np.array([e for _, _, e in segments])
        # The segment holding each frame (frames outside take the nearest one).
        index = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, len(segments) - 1)
        times.append(t)
        targets.append(values)
        frame_counts.append(t.size)
        phoneme.append(instances.cls[order])
        centre.append(instances.mu[order])
        dur.append(instances.dur[order])
        dspan.append(instances.dspan[order])
        counts.append(len(segments))
        frame_phoneme.append(instances.cls[index])
        frame_duration.append((ends - starts)[index])
    if not times:
        raise TrainingError("no utterances to train on")
    return Packed(
        uids=tuple(u.uid for u in utterances),
        channels=channels,
        times=np.concatenate(times),
        targets=np.ascontiguousarray(np.concatenate(targets), np.float64),
        frame_offsets=np.cumsum(frame_counts).astype(np.int64),
        instance_offsets=np.cumsum(counts).astype(np.int64),
        phoneme=np.concatenate(phoneme).astype(np.int32),
        centre=np.concatenate(centre),
        dur=np.concatenate(dur),
        dspan=np.concatenate(dspan),
        frame_phoneme=np.concatenate(frame_phoneme).astype(np.int32),
        frame_duration=np.concatenate(frame_duration),
    )


def choose_classes(packed: Packed, *, min_frames: int) -> tuple[tuple[str, ...], dict[str, str], dict[str, str]]:
    """Classes with at least *min_frames* frames, their fallbacks and why.

    Returns
    -------
    classes : tuple of str, in :data:`PHONEMES` order
    fallbacks : dict, phoneme -> class (from :func:`default_fallbacks`)
    reasons : dict, phoneme -> "unseen" or "only N frames"
    """
    frames = packed.phoneme_frames()
    classes = tuple(p for i, p in enumerate(PHONEMES) if frames[i] >= min_frames)
    if not classes:
        raise TrainingError(
            f"no phoneme has {min_frames} frames in the data ({packed.n_frames} frames in all): "
            f"give more data or lower min_frames"
        )
    fallbacks = default_fallbacks(classes)
    reasons = {
        p: ("unseen" if frames[_PHONEME_INDEX[p]] == 0 else f"only {int(frames[_PHONEME_INDEX[p]])} frames")
        for p in fallbacks
    }
    return classes, fallbacks, reasons


def class_table(classes: Sequence[str], fallbacks: Mapping[str, str]) -> np.ndarray:
    """int32 [shape=(len(PHONEMES),)]: class index of every canonical phoneme."""
    index = {c: i for i, c in enumerate(classes)}
    return np.array([index[p] if p in index else index[fallbacks[p]] for p in PHONEMES], np.int32)


def round_significant(values: np.ndarray, digits: int | None) -> np.ndarray:
    """*values* rounded to *digits* significant digits (None: unchanged).

    Rounding goes through the decimal text, so the result is exactly the
    float that JSON will write and read back."""
    values = np.asarray(values, np.float64)
    if digits is None:
        return values.copy()
    flat = [float(f"{v:.{digits}g}") for v in values.ravel().tolist()]
    return np.array(flat, np.float64).reshape(values.shape)


def mean_durations(packed: Packed) -> dict[str, float]:
    """Mean segment duration per phoneme seen (seconds, rounded to 0.1 ms)."""
    sums = np.bincount(packed.phoneme, weights=packed.dur, minlength=len(PHONEMES))
    counts = np.bincount(packed.phoneme, minlength=len(PHONEMES))
    return {
        p: round(float(sums[i] / counts[i]), 4) for i, p in enumerate(PHONEMES) if counts[i] > 0
    }


def fit_settings(model: DamModel) -> dict[str, Any]:
    """The :func:`fit_dam` keyword settings a model was trained with.

    A hand-set model (no training metadata) gives the defaults with its own
    order, output form, truncation, duration cap and epsilon.
    """
    training = model.metadata.get("training") if isinstance(model.metadata, Mapping) else None
    recorded = training.get("settings") if isinstance(training, Mapping) else None
    settings = dict(FIT_DEFAULTS)
    if isinstance(recorded, Mapping):
        settings.update({k: v for k, v in recorded.items() if k in FIT_DEFAULTS})
    else:
        settings.update(
            order=model.order, output_form=model.output_form, truncation=model.truncation,
            duration_cap=model.duration_cap, epsilon=model.epsilon, hold_ends=model.hold_ends,
            dominance=model.dominance,
        )
    for key in ("sigma_bounds", "lead_bounds", "weight_bounds"):
        settings[key] = tuple(settings[key])
    return settings


def _check_settings(s: Mapping[str, Any]) -> None:
    def bad(name: str, why: str) -> TrainingError:
        return TrainingError(f"{name}: {why}, got {s[name]!r}")

    if not (isinstance(s["order"], int) and 0 <= s["order"] <= 12):
        raise bad("order", "expected an integer 0-12")
    if s["output_form"] not in OUTPUT_FORMS:
        raise bad("output_form", f"expected one of {OUTPUT_FORMS}")
    if s["dominance"] not in ("gaussian", "exponential"):
        raise bad("dominance", "expected 'gaussian' or 'exponential'")
    for name in ("truncation", "duration_cap", "epsilon", "sigma_init", "tolerance"):
        if not (isinstance(s[name], (int, float)) and math.isfinite(s[name]) and s[name] > 0):
            raise bad(name, "expected a finite number > 0")
    if not (isinstance(s["ridge"], (int, float)) and math.isfinite(s["ridge"]) and s["ridge"] >= 0):
        raise bad("ridge", "expected a finite number >= 0")
    low, high = s["sigma_bounds"]
    if not (0 < low <= s["sigma_init"] <= high):
        raise bad("sigma_bounds", f"expected 0 < low <= sigma_init ({s['sigma_init']}) <= high")
    low, high = s["weight_bounds"]
    if not (0 < low <= 1.0 <= high):
        raise bad("weight_bounds", "expected 0 < low <= 1 <= high")
    if (s["learn_weights"] or s["per_channel_weights"]) and s["output_form"] != "normalised":
        raise bad("output_form", "dominance weights only matter in the normalised form (in the sum "
                  "form they are a scale of the animeme): use output_form='normalised'")
    low, high = s["lead_bounds"]
    if not (-0.5 <= low <= s["lead"] <= high <= 0.5):
        raise bad("lead_bounds", f"expected -0.5 <= low <= lead ({s['lead']}) <= high <= 0.5")
    for name in ("min_frames", "max_rounds", "dominance_iterations"):
        if not (isinstance(s[name], int) and s[name] >= 1):
            raise bad(name, "expected an integer >= 1")
    digits = s["significant_digits"]
    if digits is not None and not (isinstance(digits, int) and 3 <= digits <= 17):
        raise bad("significant_digits", "expected None or an integer 3-17")


class _Problem:
    """The packed data plus the fixed settings of one fit."""

    def __init__(self, packed: Packed, cls: np.ndarray, n_classes: int, s: Mapping[str, Any]) -> None:
        self.p = packed
        self.cls = np.ascontiguousarray(cls, np.int32)
        self.K = n_classes
        self.C = len(packed.channels)
        self.M = s["order"]
        self.s = s
        self.normalised = s["output_form"] == "normalised"
        hold = s["hold_ends"]
        self.clamp = math.inf if hold is False else (0.5 if hold is True else float(hold))
        self.power = 1.0 if s["dominance"] == "exponential" else 2.0
        self.penalty = np.full(1 + self.K * (self.M + 1), float(s["ridge"]))
        self.penalty[0] = 0.0  # the rest pose is not penalised
        self.fixed_rest = None
        if s["fix_rest"]:
            # In the normalised form the rest pose only shows where every
            # dominance has faded, which long-reaching dominances make rare in
            # the data: fix it to the recorded face in silence instead.
            silent = packed.frame_phoneme == _PHONEME_INDEX["sil"]
            if not np.any(silent):
                raise TrainingError("fix_rest needs frames labelled silence (sil) in the data")
            self.fixed_rest = packed.targets[silent].mean(axis=0)

    # spans: (K, C) arrays before/after, lead: seconds
    def animeme_step(
        self, before: np.ndarray, after: np.ndarray, lead: float, weight: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        p = self.p
        shared = bool(
            np.all(before == before[:, :1]) and np.all(after == after[:, :1]) and np.all(weight == weight[:, :1])
        )
        gram, rhs = train_dam_gram(
            p.times, p.frame_offsets, self.cls, p.centre - lead, p.dur, p.dspan, p.instance_offsets,
            before, after, order=self.M, truncation=self.s["truncation"], epsilon=self.s["epsilon"],
            normalised=self.normalised, targets=p.targets, channel_shared=shared, weight=weight,
            clamp=self.clamp, power=self.power,
        )
        solution = np.empty_like(rhs)
        for g in range(gram.shape[0]):
            system = gram[g] + np.diag(self.penalty)
            # Classes no frame reaches have empty rows: the ridge (or this floor) keeps them at 0.
            empty = np.diag(system) == 0.0
            system[empty, empty] = 1.0
            columns = slice(None) if gram.shape[0] == 1 else slice(g, g + 1)
            try:
                # The system is symmetric positive definite; the numba Cholesky stays
                # fast where a threaded LAPACK stalls on busy cores.
                if self.fixed_rest is None:
                    solution[:, columns] = cholesky_solve(system, rhs[:, columns])
                else:
                    # Column 0 of the design is ones: Phi^T (y - r) = rhs - G[:, 0] r.
                    rest = self.fixed_rest[columns]
                    shifted = rhs[1:, columns] - np.outer(gram[g][1:, 0], rest)
                    solution[0, columns] = rest
                    solution[1:, columns] = cholesky_solve(
                        np.ascontiguousarray(system[1:, 1:]), np.ascontiguousarray(shifted)
                    )
            except TrainingError:  # not positive definite
                raise TrainingError(
                    "the animeme system is singular: use a ridge > 0 or more data"
                ) from None
        rest = solution[0].copy()
        coef = np.ascontiguousarray(solution[1:].reshape(self.K, self.M + 1, self.C))
        return coef, rest

    def loss(self, coef, rest, before, after, lead, weight):
        p = self.p
        return train_dam_loss(
            p.times, p.frame_offsets, self.cls, p.centre - lead, p.dur, p.dspan, p.instance_offsets,
            coef, before, after, rest, truncation=self.s["truncation"], epsilon=self.s["epsilon"],
            normalised=self.normalised, targets=p.targets, want_lead=bool(self.s["learn_lead"]),
            weight=weight, clamp=self.clamp, power=self.power,
        )

    def ridge_term(self, coef: np.ndarray) -> float:
        return float(self.s["ridge"]) * float(np.sum(coef * coef))


def _limits(spans: "_Spans") -> tuple[np.ndarray, np.ndarray]:
    return np.array([b[0] for b in spans.bounds]), np.array([b[1] for b in spans.bounds])


#: The lead is searched in units of 0.1 s, a scale like that of log sigma.
_LEAD_UNIT = 0.1
#: Iterations over which the relative decrease must stay below the tolerance.
_PATIENCE = 3


class _Spans:
    """The free dominance parameters as one vector: log sigma (and log
    sigma_after when separate), optional log weights, optional lead."""

    def __init__(self, K: int, C: int, s: Mapping[str, Any]) -> None:
        self.K, self.C = K, C
        self.shape = (K, C) if s["per_channel_spans"] else (K,)
        self.size = int(np.prod(self.shape))
        self.separate = bool(s["separate_spans"])
        self.learn_lead = bool(s["learn_lead"])
        learn_weights = bool(s["learn_weights"] or s["per_channel_weights"])
        self.weight_shape = ((K, C) if s["per_channel_weights"] else (K,)) if learn_weights else None
        self.weight_size = int(np.prod(self.weight_shape)) if learn_weights else 0
        self.n_spans = self.size * (2 if self.separate else 1)
        low, high = (math.log(b) for b in s["sigma_bounds"])
        weight_bounds = tuple(math.log(b) for b in s["weight_bounds"])
        lead_bounds = tuple(b / _LEAD_UNIT for b in s["lead_bounds"])
        self.bounds = (
            [(low, high)] * self.n_spans
            + [weight_bounds] * self.weight_size
            + ([lead_bounds] if self.learn_lead else [])
        )

    def unpack(self, x: np.ndarray, lead: float) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
        """(before (K, C), after (K, C), lead, weight (K, C))."""
        before = np.exp(x[: self.size]).reshape(self.shape)
        after = np.exp(x[self.size : 2 * self.size]).reshape(self.shape) if self.separate else before
        if self.learn_lead:
            lead = float(x[-1]) * _LEAD_UNIT
        return self._full(before), self._full(after), lead, self._full(self._weights(x))

    def _weights(self, x: np.ndarray) -> np.ndarray:
        if self.weight_shape is None:
            return np.ones(self.K)
        return np.exp(x[self.n_spans : self.n_spans + self.weight_size]).reshape(self.weight_shape)

    def _full(self, sigma: np.ndarray) -> np.ndarray:
        if sigma.ndim == 1:
            sigma = np.repeat(sigma[:, None], self.C, axis=1)
        return np.ascontiguousarray(sigma, np.float64)

    def pack_gradient(
        self, grad_before: np.ndarray, grad_after: np.ndarray, grad_lead: float, grad_weight: np.ndarray
    ) -> np.ndarray:
        reduce = (lambda g: g.sum(axis=1)) if len(self.shape) == 1 else (lambda g: g)
        if self.separate:
            parts = [reduce(grad_before).ravel(), reduce(grad_after).ravel()]
        else:
            parts = [reduce(grad_before + grad_after).ravel()]
        if self.weight_shape is not None:
            parts.append((grad_weight.sum(axis=1) if len(self.weight_shape) == 1 else grad_weight).ravel())
        if self.learn_lead:
            parts.append(np.array([grad_lead * _LEAD_UNIT]))
        return np.concatenate(parts)

    def initial(self, sigma: float, lead: float) -> np.ndarray:
        parts = [np.full(self.n_spans, math.log(sigma)), np.zeros(self.weight_size)]
        if self.learn_lead:
            parts.append(np.array([lead / _LEAD_UNIT]))
        return np.concatenate(parts)

    def expand(self, simple: "_Spans", x: np.ndarray) -> np.ndarray:
        """This parameterisation's vector for the point *x* of a simpler one
        (shared and/or symmetric spans): each span copied where it applies."""
        before = x[: simple.size].reshape(simple.shape)
        after = x[simple.size : 2 * simple.size].reshape(simple.shape) if simple.separate else before
        if len(self.shape) == 2 and len(simple.shape) == 1:
            before = np.repeat(before[:, None], self.C, axis=1)
            after = np.repeat(after[:, None], self.C, axis=1)
        parts = [before.ravel()] + ([after.ravel()] if self.separate else [])
        if self.weight_shape is not None:
            weight = np.log(simple._weights(x)).reshape(simple.weight_shape or (self.K,))
            if len(self.weight_shape) == 2 and weight.ndim == 1:
                weight = np.repeat(weight[:, None], self.C, axis=1)
            parts.append(weight.ravel())
        if self.learn_lead:
            parts.append(x[-1:] if simple.learn_lead else np.array([0.0]))
        return np.concatenate(parts)

    def sigma_fields(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        before = np.exp(x[: self.size]).reshape(self.shape)
        after = np.exp(x[self.size : 2 * self.size]).reshape(self.shape) if self.separate else None
        return before, after

    def weight_field(self, x: np.ndarray) -> np.ndarray | None:
        """The model's ``weight`` field (None when weights are not learnt)."""
        return None if self.weight_shape is None else self._weights(x)


def _fit_alternating(problem, spans, x, lower, upper, s, progress):
    """The paper's alternation: exact animeme step, then at most
    dominance_iterations L-BFGS-B iterations on the spans with a fixed."""
    from scipy.optimize import minimize

    history: list[float] = []
    converged = False
    rounds = 0
    bar = _progress(s["max_rounds"], enabled=progress)
    try:
        for rounds in range(1, s["max_rounds"] + 1):
            before, after, lead, weight = spans.unpack(x, s["lead"])
            coef, rest = problem.animeme_step(before, after, lead, weight)
            penalty = problem.ridge_term(coef)

            def objective(z: np.ndarray) -> tuple[float, np.ndarray]:
                b, a, l, w = spans.unpack(z, s["lead"])
                r = problem.loss(coef, rest, b, a, l, w)
                return r.loss + penalty, spans.pack_gradient(r.grad_before, r.grad_after, r.grad_lead, r.grad_weight)

            result = minimize(
                objective, x, jac=True, method="L-BFGS-B", bounds=spans.bounds,
                options={"maxiter": s["dominance_iterations"]},
            )
            x = np.clip(result.x, lower, upper)
            energy = float(result.fun)
            bar.update(1)
            bar.set_postfix(rmse=f"{math.sqrt(max(energy - penalty, 0.0) / problem.p.targets.size):.4f}")
            done = bool(history) and (history[-1] - energy) <= s["tolerance"] * history[-1]
            history.append(energy)
            if done:
                converged = True
                break
    finally:
        bar.close()
    reason = "relative decrease below the tolerance" if converged else f"{rounds} rounds done"
    return x, history, rounds, converged, reason


def _fit_projected(problem, spans, x, lower, upper, s, progress):
    """L-BFGS-B on the projected objective E*(sigma) = min_a E(a, sigma).

    Every evaluation solves the animeme step exactly, so by the envelope
    theorem dE*/dsigma is the partial derivative at the optimal a: the
    alternation with the inner step taken to convergence. One iteration
    counts as one round; it stops when three rounds together lower E by
    less than three times ``tolerance`` (relative), or after
    ``max_rounds * dominance_iterations`` iterations.
    """
    from scipy.optimize import minimize

    def objective(z: np.ndarray) -> tuple[float, np.ndarray]:
        b, a, l, w = spans.unpack(z, s["lead"])
        coef, rest = problem.animeme_step(b, a, l, w)
        r = problem.loss(coef, rest, b, a, l, w)
        return r.loss + problem.ridge_term(coef), spans.pack_gradient(r.grad_before, r.grad_after, r.grad_lead, r.grad_weight)

    history: list[float] = [objective(x)[0]]
    limit = s["max_rounds"] * s["dominance_iterations"]
    bar = _progress(limit, enabled=progress)

    def callback(intermediate_result) -> None:  # the name makes scipy pass the OptimizeResult
        energy = float(intermediate_result.fun)
        history.append(energy)
        bar.update(1)
        bar.set_postfix(rmse=f"{math.sqrt(energy / problem.p.targets.size):.4f}")
        if len(history) > _PATIENCE:
            earlier = history[-1 - _PATIENCE]
            if earlier - energy <= _PATIENCE * s["tolerance"] * earlier:
                raise StopIteration

    try:
        # A callback that raises StopIteration ends the search with its x (scipy >= 1.11).
        result = minimize(
            objective, x, jac=True, method="L-BFGS-B", bounds=spans.bounds, callback=callback,
            options={"maxiter": limit, "ftol": 0.0, "gtol": 1e-10},
        )
    finally:
        bar.close()
    converged = bool(result.success) or result.status == 99
    reason = "relative decrease below the tolerance" if result.status == 99 else str(result.message)
    return np.clip(result.x, lower, upper), history, len(history) - 1, converged, reason


def fit_dam(
    utterances: Sequence[Utterance],
    *,
    channels: str | Sequence[str] | None = "mouth",
    progress: bool = False,
    metadata: Mapping[str, Any] | None = None,
    **settings: Any,
) -> FitResult:
    """Fit a DAM model to recorded utterances.

    Parameters
    ----------
    utterances : sequence of Utterance
        Time-aligned phonemes plus recorded control signals.
    channels : str or sequence of str, default "mouth"
        Channel groups or names (:func:`dam_live.train.channels.resolve_channels`),
        resolved against the channels every utterance has.
    progress : bool, default False
        Show a tqdm progress bar of the rounds on stderr.
    metadata : mapping, optional
        Extra entries for the model's metadata (data source, split, licence).
    **settings
        Keyword settings, defaults in :data:`FIT_DEFAULTS`:

        order (3) : polynomial order M.
        output_form ("normalised") : "sum" (the seed paper's words) or
        "normalised"; normalised won on held-out GRID data (MODEL_CARD.md).
        ridge (1.0) : lambda of the ridge term (summed-squared-error units).
        truncation (3.0), duration_cap (0.3 s), epsilon (1e-4) : as in the model.
        sigma_init (0.5), sigma_bounds ((0.05, 3.0)) : span start and bounds.
        per_channel_spans (False) : sigma of shape (K, C) instead of (K,)
        (about ten times the fit time).
        separate_spans (True) : fit sigma_after (carry-over) apart from sigma
        (anticipation); False gives the paper's symmetric spans.
        learn_weights (False), per_channel_weights (False), weight_bounds
        ((0.01, 100)) : fit the dominance weights ("weighted Gaussian
        dominance"), per class, or per class and channel; normalised form only.
        hold_ends (False) : clamp the animeme's normalised time to [-1/2, 1/2].
        dominance ("gaussian") : or "exponential" (Cohen-Massaro's shape; use
        a larger truncation, e.g. 8).
        fix_rest (False) : the rest pose is the mean recorded pose of the
        silence frames instead of a fitted intercept.
        learn_lead (False), lead (0.0 s), lead_bounds ((-0.2, 0.2) s) : the
        lead time (fitted when learn_lead, else held at lead).
        min_frames (25) : frames a phoneme needs to get its own class.
        max_rounds (30), tolerance (1e-5), dominance_iterations (20) : the
        alternation stops after max_rounds or when E falls by less than
        tolerance (relative) in a round.
        significant_digits (7) : coefficients, spans and rest pose are
        rounded to this many significant digits (None: not rounded).

    Returns
    -------
    FitResult

    Raises
    ------
    TrainingError
        No usable data, a bad setting, a missing channel.
    """
    import scipy.optimize  # noqa: F401 (fail now, not after packing, without the train extra)

    started = time.perf_counter()
    unknown = sorted(set(settings) - set(FIT_DEFAULTS))
    if unknown:
        raise TrainingError(f"{unknown[0]}: unknown fit setting (known: {', '.join(FIT_DEFAULTS)})")
    s = {**FIT_DEFAULTS, **settings}
    s["sigma_bounds"] = tuple(float(b) for b in s["sigma_bounds"])
    s["lead_bounds"] = tuple(float(b) for b in s["lead_bounds"])
    _check_settings(s)
    if not utterances:
        raise TrainingError("no utterances to train on")
    try:
        chosen = resolve_channels(channels, common_channels(utterances))
    except Exception as error:
        raise TrainingError(str(error)) from None
    packed = pack_utterances(utterances, chosen, duration_cap=s["duration_cap"])
    classes, fallbacks, reasons = choose_classes(packed, min_frames=s["min_frames"])
    table = class_table(classes, fallbacks)
    problem = _Problem(packed, table[packed.phoneme], len(classes), s)
    spans = _Spans(problem.K, problem.C, s)

    fit = _fit_projected if s["method"] == "projected" else _fit_alternating
    x = spans.initial(s["sigma_init"], s["lead"])
    history: list[float] = []
    rounds = 0
    if s["per_channel_spans"] or s["per_channel_weights"]:
        # Per-channel spans and weights have local minima: start them from the
        # fitted ones shared by all channels (copied to every channel). Separate
        # spans are not staged the same way: from the symmetric optimum they
        # settle in a worse minimum than from sigma_init on GRID (MODEL_CARD.md).
        simple_settings = {**s, "per_channel_spans": False, "per_channel_weights": False}
        simple = _Spans(problem.K, problem.C, simple_settings)
        z = simple.initial(s["sigma_init"], s["lead"])
        z, history, rounds, _, _ = fit(problem, simple, z, *_limits(simple), simple_settings, progress)
        x = np.clip(spans.expand(simple, z), *_limits(spans))
    x, more, extra, converged, reason = fit(problem, spans, x, *_limits(spans), s, progress)
    history, rounds = history + more, rounds + extra

    # Finish with an exact animeme step for the final spans, then round.
    before, after, lead, weight = spans.unpack(x, s["lead"])
    digits = s["significant_digits"]
    weight_field = spans.weight_field(x)
    if weight_field is not None:
        # Round the weights first: the animemes are solved for the weights as saved.
        weight_field = round_significant(weight_field, digits)
        weight = spans._full(weight_field)
    coef, rest = problem.animeme_step(before, after, lead, weight)
    sigma, sigma_after = spans.sigma_fields(x)
    model_fields = dict(
        weight=weight_field,
        coefficients=round_significant(coef, digits),
        sigma=round_significant(sigma, digits),
        sigma_after=None if sigma_after is None else round_significant(sigma_after, digits),
        rest_pose=round_significant(rest, digits),
        lead=float(round_significant(np.array(lead), digits)),
    )
    seconds = time.perf_counter() - started

    recorded = {k: (list(v) if isinstance(v, tuple) else v) for k, v in s.items()}
    info = {
        "date": _datetime.datetime.now(_datetime.timezone.utc).replace(microsecond=0).isoformat(),
        "dam_live_version": __version__,
        "n_utterances": len(packed.uids),
        "n_frames": packed.n_frames,
        "utterances": sorted(packed.uids),
        "settings": recorded,
        "rounds": rounds,
        "converged": converged,
        "stop_reason": reason,
        "objective_history": [float(f"{e:.7g}") for e in history],
        "fit_seconds": round(seconds, 2),
        "class_frames": {p: int(n) for p, n in zip(PHONEMES, packed.phoneme_frames()) if n > 0},
        "fallback_reasons": {p: f"{reasons[p]}: uses {fallbacks[p]}" for p in fallbacks},
    }
    meta = {"name": "dam_live trained model", "trained": True}
    if metadata:
        meta.update(metadata)
    model = DamModel(
        channels=chosen,
        classes=classes,
        order=s["order"],
        output_form=s["output_form"],
        truncation=float(s["truncation"]),
        duration_cap=float(s["duration_cap"]),
        epsilon=float(s["epsilon"]),
        hold_ends=bool(s["hold_ends"]),
        dominance=s["dominance"],
        fallbacks=fallbacks,
        mean_durations=mean_durations(packed),
        metadata=meta,
        **model_fields,
    )
    # The training error of the model as saved (rounded), by the fit's kernel.
    span_before, span_after = model.span_arrays()
    loss = problem.loss(
        model.coefficients, model.rest_pose, span_before, span_after, model.lead, model.weight_array()
    ).loss
    train_rmse = math.sqrt(loss / packed.targets.size)
    info["train_rmse"] = round(train_rmse, 6)
    meta["training"] = {**dict(meta.get("training", {})), **info}
    model = model.replace(metadata=meta)
    return FitResult(model, history, rounds, converged, train_rmse, seconds, info)


class _NoBar:
    def update(self, n: int = 1) -> None:
        pass

    def set_postfix(self, **kwargs: Any) -> None:
        pass

    def close(self) -> None:
        pass


def _progress(total: int, *, enabled: bool):
    if not enabled:
        return _NoBar()
    from tqdm import tqdm

    return tqdm(total=total, desc="dam-live train", unit="round", file=sys.stderr, leave=False)
