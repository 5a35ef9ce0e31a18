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
from ..model import LEAD_SILENCE, OUTPUT_FORMS, DamModel, default_fallbacks
from ..phonemes import PHONEMES, SILENCE
from ..timeline import instances_from_segments, leading_silences, resolve_segments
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
    "pose_prior": 0.0,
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
    "power": None,
    "learn_power": False,
    "power_bounds": (0.7, 3.0),
    "offsets": None,
    "offset_bounds": (-0.15, 0.15),
    "taper": False,
    "duration_exponent": 1.0,
    "anticipation_limit": None,
    "carryover_limit": None,
    "min_duration": 0.0,
    "plateau": 0.0,
    "silence_hold": 0.0,
    "lead_silence": False,
    "fix_rest": False,
    "silence_at_rest": False,
    "refine": True,
    "validation_patience": 10,
    "max_iterations": None,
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
    leading, frame_leading : bool [shape=(N,), (T,)], a silence before the
        utterance's first speech (the instance; the segment holding the frame)
    frame_since : float64 [shape=(T,), seconds], since that segment's start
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
    leading: np.ndarray | None = None
    frame_leading: np.ndarray | None = None
    frame_since: np.ndarray | None = None

    def classes_of(self, table: np.ndarray, lead: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """int32 class of every instance and of every frame's segment, by the
        phoneme -> class *table*; leading silences take class *lead* when given."""
        cls = np.ascontiguousarray(table[self.phoneme], np.int32)
        frame_cls = np.ascontiguousarray(table[self.frame_phoneme], np.int32)
        if lead is not None:
            cls[self.leading] = lead
            frame_cls[self.frame_leading] = lead
        return cls, frame_cls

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


def _identity_model(duration_cap: float, duration_exponent: float = 1.0, min_duration: float = 0.0) -> DamModel:
    # One class per canonical phoneme: class index == phoneme index.
    return DamModel(
        channels=("x",), classes=PHONEMES, order=0, coefficients=np.zeros((len(PHONEMES), 1, 1)),
        sigma=np.ones(len(PHONEMES)), duration_cap=duration_cap, duration_exponent=duration_exponent,
        min_duration=min_duration,
    )


def pack_utterances(
    utterances: Sequence[Utterance],
    channels: Sequence[str],
    *,
    duration_cap: float = 0.3,
    duration_exponent: float = 1.0,
    min_duration: float = 0.0,
) -> Packed:
    """Pack utterances for the training kernels, with the evaluator's event policy.

    Segments come from :func:`dam_live.timeline.resolve_segments` (gaps
    filled with silence, overlaps clipped), so training sees the instances
    synthesis will use; span durations follow *duration_cap*,
    *duration_exponent* and *min_duration*
    (:meth:`dam_live.model.DamModel.span_duration`).

    Raises
    ------
    TrainingError
        An utterance lacks a channel, has no events, non-finite values, or
        its times are not increasing.
    """
    identity = _identity_model(duration_cap, duration_exponent, min_duration)
    times, targets, frame_counts = [], [], [0]
    phoneme, centre, dur, dspan, counts = [], [], [], [], [0]
    frame_phoneme, frame_duration = [], []
    leading, frame_leading, frame_since = [], [], []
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
        lead = leading_silences(segments)
        leading.append(lead[order])
        frame_leading.append(lead[index])
        frame_since.append(t - starts[index])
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
        leading=np.concatenate(leading),
        frame_leading=np.concatenate(frame_leading),
        frame_since=np.concatenate(frame_since),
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
            dominance=model.dominance, taper=model.taper, duration_exponent=model.duration_exponent,
            anticipation_limit=model.anticipation_limit, carryover_limit=model.carryover_limit,
            min_duration=model.min_duration, plateau=model.plateau,
            silence_hold=model.silence_hold, lead_silence=LEAD_SILENCE in model.classes,
        )
    for key in ("sigma_bounds", "lead_bounds", "weight_bounds", "power_bounds", "offset_bounds"):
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
    low, high = s["power_bounds"]
    if not (0.5 <= low <= high <= 4.0):
        raise bad("power_bounds", "expected 0.5 <= low <= high <= 4")
    if s["power"] is not None:
        if isinstance(s["power"], bool) or not isinstance(s["power"], (int, float)) or not low <= s["power"] <= high:
            raise bad("power", f"expected None or a number in power_bounds ({low}, {high})")
        if s["dominance"] != "gaussian":
            raise bad("power", "give power or dominance='exponential', not both (exponential is power 1)")
    if s["offsets"] not in (None, "class", "channel"):
        raise bad("offsets", "expected None, 'class' or 'channel'")
    low, high = s["offset_bounds"]
    if not (-0.5 <= low <= 0.0 <= high <= 0.5):
        raise bad("offset_bounds", "expected -0.5 <= low <= 0 <= high <= 0.5 seconds")
    for name in ("taper", "refine", "silence_at_rest", "lead_silence"):
        if not isinstance(s[name], bool):
            raise bad(name, "expected True or False")
    beta = s["duration_exponent"]
    if isinstance(beta, bool) or not isinstance(beta, (int, float)) or not 0.0 <= beta <= 1.0:
        raise bad("duration_exponent", "expected a number in [0, 1]")
    hold = s["hold_ends"]
    if not isinstance(hold, bool) and not (isinstance(hold, (int, float)) and math.isfinite(hold) and hold > 0):
        raise bad("hold_ends", "expected True, False or a clamp h > 0")
    if isinstance(s["plateau"], bool) or not isinstance(s["plateau"], (int, float)) or not 0.0 <= s["plateau"] <= 10.0:
        raise bad("plateau", "expected seconds in [0, 10]")
    floor = s["min_duration"]
    if isinstance(floor, bool) or not isinstance(floor, (int, float)) or not 0.0 <= floor <= s["duration_cap"]:
        raise bad("min_duration", "expected seconds in [0, duration_cap]")
    hold = s["silence_hold"]
    if isinstance(hold, bool) or not isinstance(hold, (int, float)) or not (math.isfinite(hold) and 0.0 <= hold <= 10.0):
        raise bad("silence_hold", "expected seconds in [0, 10] (0: off)")
    for name in ("anticipation_limit", "carryover_limit"):
        limit = s[name]
        if limit is not None and not (isinstance(limit, (int, float)) and not isinstance(limit, bool)
                                      and math.isfinite(limit) and 0 < limit <= 60):
            raise bad(name, "expected None or seconds in (0, 60]")
    for name in ("truncation", "duration_cap", "epsilon", "sigma_init", "tolerance"):
        if not (isinstance(s[name], (int, float)) and math.isfinite(s[name]) and s[name] > 0):
            raise bad(name, "expected a finite number > 0")
    for name in ("ridge", "pose_prior"):
        if not (isinstance(s[name], (int, float)) and math.isfinite(s[name]) and s[name] >= 0):
            raise bad(name, "expected a finite number >= 0")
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
    if s["max_iterations"] is not None and not (isinstance(s["max_iterations"], int) and s["max_iterations"] >= 1):
        raise bad("max_iterations", "expected None or an integer >= 1")
    for name in ("min_frames", "max_rounds", "dominance_iterations", "validation_patience"):
        if not (isinstance(s[name], int) and s[name] >= 1):
            raise bad(name, "expected an integer >= 1")
    digits = s["significant_digits"]
    if digits is not None and not (isinstance(digits, int) and 3 <= digits <= 17):
        raise bad("significant_digits", "expected None or an integer 3-17")


class Dominance(NamedTuple):
    """Every dominance parameter of a fit in full: what the kernels take.

    before, after : np.ndarray [shape=(K, C)], spans (sigma) for tau <= 0 / tau > 0
    weight : np.ndarray [shape=(K, C)], dominance weights
    offset : np.ndarray [shape=(K, C), seconds], centre offsets
    power : np.ndarray [shape=(K,)], shape exponents p
    lead : float, seconds
    """

    before: np.ndarray
    after: np.ndarray
    weight: np.ndarray
    offset: np.ndarray
    power: np.ndarray
    lead: float


class _Problem:
    """The packed data plus the fixed settings of one fit."""

    def __init__(self, packed: Packed, cls: np.ndarray, frame_cls: np.ndarray, n_classes: int,
                 s: Mapping[str, Any], hold: np.ndarray | None = None) -> None:
        self.p = packed
        self.hold = np.zeros(n_classes) if hold is None else np.asarray(hold, np.float64)
        self.cls = np.ascontiguousarray(cls, np.int32)
        self.K = n_classes
        self.C = len(packed.channels)
        self.M = s["order"]
        self.s = s
        self.normalised = s["output_form"] == "normalised"
        hold = s["hold_ends"]
        self.clamp = math.inf if hold is False else (0.5 if hold is True else float(hold))
        self.window = tuple(math.inf if s[name] is None else float(s[name])
                            for name in ("anticipation_limit", "carryover_limit"))
        self.penalty = np.full(1 + self.K * (self.M + 1), float(s["ridge"]))
        self.penalty[0] = 0.0  # the rest pose is not penalised
        self.frozen = np.zeros(self.penalty.size, bool)
        if s["silence_at_rest"]:
            silent = np.flatnonzero(packed.phoneme == _PHONEME_INDEX["sil"])
            if silent.size == 0:
                raise TrainingError("silence_at_rest needs silence (sil) segments in the data")
            # Their animemes' columns are dropped from the animeme step: their coefficients stay 0.
            for silence in np.unique(self.cls[silent]).tolist():  # sil, and the leading silence's class
                self.frozen[1 + silence * (self.M + 1) : 1 + (silence + 1) * (self.M + 1)] = True
        # The pose prior as pseudo-observations (rows over rest + coefficients, and their
        # targets), and its normal-equation terms, made once for every animeme step.
        self.prior = None
        if s["pose_prior"] > 0:
            rows, poses = _pose_prior_rows(self.K, self.M, _class_poses(packed, frame_cls, n_classes))
            lam = float(s["pose_prior"])
            self.prior = (rows, poses, lam * rows.T @ rows, lam * rows.T @ poses)
        self.fixed_rest = None
        if s["fix_rest"]:
            # In the normalised form the rest pose only shows where every
            # dominance has faded, which long-reaching dominances make rare in
            # the data: fix it to the recorded face in silence instead.
            silent = packed.frame_phoneme == _PHONEME_INDEX["sil"]
            if not np.any(silent):
                raise TrainingError("fix_rest needs frames labelled silence (sil) in the data")
            hold = float(s["silence_hold"])
            if hold > 0:
                # The face a silence after speech settles to (past its hold), which
                # its animeme then holds: a long pause, the end of speech and an idle
                # stream all show the same pose.
                settled = silent & ~packed.frame_leading & (packed.frame_since >= hold)
                if np.any(settled):
                    silent = settled
                    silence = int(np.flatnonzero(self.hold > 0)[0])  # the class holding it: sil
                    self.frozen[1 + silence * (self.M + 1)] = True  # A_sil(0) = 0: it rests at rest
            self.fixed_rest = packed.targets[silent].mean(axis=0)

    def _dominance_options(self, d: Dominance) -> dict[str, Any]:
        return dict(
            weight=d.weight, offset=d.offset, power=d.power, taper=bool(self.s["taper"]), clamp=self.clamp,
            window=self.window, lead=float(d.lead), min_duration=float(self.s["min_duration"]),
            duration_cap=float(self.s["duration_cap"]), plateau=float(self.s["plateau"]), hold=self.hold,
        )

    def animeme_step(self, d: Dominance) -> tuple[np.ndarray, np.ndarray]:
        p = self.p
        shared = all(bool(np.all(a == a[:, :1])) for a in (d.before, d.after, d.weight, d.offset))
        gram, rhs = train_dam_gram(
            p.times, p.frame_offsets, self.cls, p.centre - d.lead, p.dur, p.dspan, p.instance_offsets,
            d.before, d.after, order=self.M, truncation=self.s["truncation"], epsilon=self.s["epsilon"],
            normalised=self.normalised, targets=p.targets, channel_shared=shared, **self._dominance_options(d),
        )
        solution = np.empty_like(rhs)
        for g in range(gram.shape[0]):
            system = gram[g] + np.diag(self.penalty)
            columns = slice(None) if gram.shape[0] == 1 else slice(g, g + 1)
            target = rhs[:, columns].copy()
            if self.prior is not None:
                system += self.prior[2]
                target += self.prior[3][:, columns]
            # Classes no frame reaches have empty rows: the ridge (or this floor) keeps them at 0.
            empty = np.diag(system) == 0.0
            system[empty, empty] = 1.0
            if self.frozen.any():  # held at 0: identity rows and columns, nothing on the right
                system[self.frozen, :] = 0.0
                system[:, self.frozen] = 0.0
                system[self.frozen, self.frozen] = 1.0
                target[self.frozen] = 0.0
            try:
                # The system is symmetric positive definite; the numba Cholesky stays
                # fast where a threaded LAPACK stalls on busy cores.
                if self.fixed_rest is None:
                    solution[:, columns] = cholesky_solve(system, target)
                else:
                    # Column 0 of the system is the rest pose's: with it fixed, move its terms to the right.
                    rest = self.fixed_rest[columns]
                    shifted = target[1:] - np.outer(system[1:, 0], rest)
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

    def loss(self, coef: np.ndarray, rest: np.ndarray, d: Dominance, *, want_power: bool = False):
        p = self.p
        return train_dam_loss(
            p.times, p.frame_offsets, self.cls, p.centre - d.lead, p.dur, p.dspan, p.instance_offsets,
            coef, d.before, d.after, rest, truncation=self.s["truncation"], epsilon=self.s["epsilon"],
            normalised=self.normalised, targets=p.targets, want_lead=bool(self.s["learn_lead"]),
            want_power=want_power, **self._dominance_options(d),
        )

    def ridge_term(self, coef: np.ndarray, rest: np.ndarray | None = None) -> float:
        """The penalties of the objective at the animemes (the ridge, and the pose prior with *rest*)."""
        term = float(self.s["ridge"]) * float(np.sum(coef * coef))
        if self.prior is not None and rest is not None:
            rows, poses, _, _ = self.prior
            residual = rows @ np.vstack([rest[None, :], coef.reshape(-1, coef.shape[2])]) - poses
            term += float(self.s["pose_prior"]) * float(np.sum(residual * residual))
        return term


#: Normalised times at which the pose prior holds an animeme near its class's recorded pose.
_PRIOR_POINTS = (-0.5, 0.0, 0.5)


def _pose_prior_rows(K: int, M: int, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The pose prior's pseudo-observations: one row per class and point u of
    :data:`_PRIOR_POINTS` over (rest, coefficients), reading rest + A_k(u),
    and its target, the class's recorded pose [shape=(3 K, 1 + K (M+1)), (3 K, C)]."""
    rows = np.zeros((len(_PRIOR_POINTS) * K, 1 + K * (M + 1)))
    targets = np.empty((rows.shape[0], poses.shape[1]))
    for i, u in enumerate(_PRIOR_POINTS):
        for k in range(K):
            r = i * K + k
            rows[r, 0] = 1.0
            rows[r, 1 + k * (M + 1) : 1 + (k + 1) * (M + 1)] = u ** np.arange(M + 1)
            targets[r] = poses[k]
    return rows, targets


def _class_poses(packed: Packed, frame_cls: np.ndarray, n_classes: int) -> np.ndarray:
    """Mean recorded pose [shape=(K, C)] of the frames of each class (*frame_cls*:
    each frame's class), the mean of all frames for a class with none."""
    frame_class = np.asarray(frame_cls, np.int64)
    sums = np.zeros((n_classes, packed.targets.shape[1]))
    np.add.at(sums, frame_class, packed.targets)
    counts = np.bincount(frame_class, minlength=n_classes)[:, None]
    mean = packed.targets.mean(axis=0)
    return np.where(counts > 0, sums / np.maximum(counts, 1), mean)


def _limits(spans: "_Spans") -> tuple[np.ndarray, np.ndarray]:
    return np.array([b[0] for b in spans.bounds]), np.array([b[1] for b in spans.bounds])


#: The lead and the centre offsets are searched in units of 0.1 s, a scale
#: like that of log sigma.
_LEAD_UNIT = 0.1
#: Iterations over which the relative decrease must stay below the tolerance.
_PATIENCE = 3


def search_stalled(history: Sequence[float], tolerance: float) -> bool:
    """The searches' stopping rule: the last :data:`_PATIENCE` iterations
    together lowered the objective by less than ``_PATIENCE * tolerance``
    of it (relative)."""
    if len(history) <= _PATIENCE:
        return False
    earlier = history[-1 - _PATIENCE]
    return earlier - history[-1] <= _PATIENCE * tolerance * earlier


class _Spans:
    """The free dominance parameters of a fit as one vector, in this order:
    log sigma (and log sigma_after when separate), log weights, centre
    offsets (units of 0.1 s), shape exponents, the lead (units of 0.1 s).
    What is not fitted comes from a base :class:`Dominance`."""

    def __init__(self, K: int, C: int, s: Mapping[str, Any], base: Dominance, *, keep_power: bool = False) -> None:
        self.K, self.C = K, C
        self.base = base
        # Save the base's shape exponent in the model (a start's, or an explicit one) rather
        # than leaving it to the model's ``dominance`` field.
        self.keep_power = keep_power
        self.shape = (K, C) if s["per_channel_spans"] else (K,)
        self.size = int(np.prod(self.shape))
        self.separate = bool(s["separate_spans"])
        self.learn_lead = bool(s["learn_lead"])
        self.learn_power = bool(s["learn_power"])
        learn_weights = bool(s["learn_weights"] or s["per_channel_weights"])
        self.weight_shape = ((K, C) if s["per_channel_weights"] else (K,)) if learn_weights else None
        self.offset_shape = {None: None, "class": (K,), "channel": (K, C)}[s["offsets"]]
        self.weight_size = int(np.prod(self.weight_shape)) if self.weight_shape else 0
        self.offset_size = int(np.prod(self.offset_shape)) if self.offset_shape else 0
        self.n_spans = self.size * (2 if self.separate else 1)
        low, high = (math.log(b) for b in s["sigma_bounds"])
        self.bounds = (
            [(low, high)] * self.n_spans
            + [tuple(math.log(b) for b in s["weight_bounds"])] * self.weight_size
            + [tuple(b / _LEAD_UNIT for b in s["offset_bounds"])] * self.offset_size
            + [tuple(s["power_bounds"])] * (K if self.learn_power else 0)
            + ([tuple(b / _LEAD_UNIT for b in s["lead_bounds"])] if self.learn_lead else [])
        )

    def _parts(self, x: np.ndarray) -> dict[str, np.ndarray]:
        sizes = [("before", self.size), ("after", self.size if self.separate else 0), ("weight", self.weight_size),
                 ("offset", self.offset_size), ("power", self.K if self.learn_power else 0),
                 ("lead", 1 if self.learn_lead else 0)]  # fmt: skip
        parts, at = {}, 0
        for name, n in sizes:
            parts[name] = x[at : at + n]
            at += n
        return parts

    def _full(self, values: np.ndarray) -> np.ndarray:
        if values.ndim == 1:
            values = np.repeat(values[:, None], self.C, axis=1)
        return np.ascontiguousarray(values, np.float64)

    def unpack(self, x: np.ndarray) -> Dominance:
        parts, base = self._parts(x), self.base
        before = self._full(np.exp(parts["before"]).reshape(self.shape))
        after = self._full(np.exp(parts["after"]).reshape(self.shape)) if self.separate else before
        weight = self._full(np.exp(parts["weight"]).reshape(self.weight_shape)) if self.weight_shape else base.weight
        offset = (self._full(parts["offset"].reshape(self.offset_shape) * _LEAD_UNIT) if self.offset_shape
                  else base.offset)  # fmt: skip
        power = np.array(parts["power"], np.float64) if self.learn_power else base.power
        lead = float(parts["lead"][0]) * _LEAD_UNIT if self.learn_lead else base.lead
        return Dominance(before, after, weight, offset, power, lead)

    def pack_gradient(self, r: Any) -> np.ndarray:
        """The gradient by this vector of a :class:`~dam_live.kernels.training.DamLoss`."""
        def reduce(g: np.ndarray, shape) -> np.ndarray:
            return (g.sum(axis=1) if len(shape) == 1 else g).ravel()

        if self.separate:
            parts = [reduce(r.grad_before, self.shape), reduce(r.grad_after, self.shape)]
        else:
            parts = [reduce(r.grad_before + r.grad_after, self.shape)]
        if self.weight_shape:
            parts.append(reduce(r.grad_weight, self.weight_shape))
        if self.offset_shape:
            parts.append(reduce(r.grad_offset, self.offset_shape) * _LEAD_UNIT)
        if self.learn_power:
            parts.append(np.asarray(r.grad_power, np.float64))
        if self.learn_lead:
            parts.append(np.array([r.grad_lead * _LEAD_UNIT]))
        return np.concatenate(parts)

    def pack(self, d: Dominance) -> np.ndarray:
        """This vector at the dominance *d* (class-shaped parts take the
        geometric mean over channels of spans and weights, the mean of offsets)."""
        def shaped(values: np.ndarray, shape, *, log: bool) -> np.ndarray:
            v = np.log(values) if log else np.asarray(values, np.float64)
            return (v.mean(axis=1) if len(shape) == 1 else v).ravel()

        parts = [shaped(d.before, self.shape, log=True)]
        if self.separate:
            parts.append(shaped(d.after, self.shape, log=True))
        if self.weight_shape:
            parts.append(shaped(d.weight, self.weight_shape, log=True))
        if self.offset_shape:
            parts.append(shaped(d.offset, self.offset_shape, log=False) / _LEAD_UNIT)
        if self.learn_power:
            parts.append(np.asarray(d.power, np.float64))
        if self.learn_lead:
            parts.append(np.array([d.lead / _LEAD_UNIT]))
        return np.clip(np.concatenate(parts), *_limits(self))

    def model_fields(self, x: np.ndarray, digits: int | None) -> dict[str, Any]:
        """The model's dominance fields at *x*, rounded: sigma, sigma_after,
        weight and offset (fitted, or the base's when they are not plain), power
        (fitted, the base's when kept, else None: the model's dominance shape)."""
        parts, base = self._parts(x), self.base
        fields: dict[str, Any] = {
            "sigma": round_significant(np.exp(parts["before"]).reshape(self.shape), digits),
            "sigma_after": (round_significant(np.exp(parts["after"]).reshape(self.shape), digits)
                            if self.separate else None),
            "weight": None,
            "offset": None,
            "power": None,
        }  # fmt: skip
        if self.weight_shape:
            fields["weight"] = round_significant(np.exp(parts["weight"]).reshape(self.weight_shape), digits)
        elif np.any(base.weight != 1.0):
            fields["weight"] = round_significant(base.weight, digits)  # the start's weights, held
        if self.offset_shape:
            fields["offset"] = round_significant(parts["offset"].reshape(self.offset_shape) * _LEAD_UNIT, digits)
        elif np.any(base.offset != 0.0):
            fields["offset"] = round_significant(base.offset, digits)
        if self.learn_power:
            fields["power"] = round_significant(parts["power"], digits)
        elif self.keep_power:
            fields["power"] = float(base.power[0]) if np.all(base.power == base.power[0]) else base.power.copy()
        return fields

    def dominance_of(self, fields: Mapping[str, Any], lead: float) -> Dominance:
        """The full dominance of :meth:`model_fields` (what the saved model evaluates)."""
        before = self._full(np.asarray(fields["sigma"], np.float64))
        after = before if fields["sigma_after"] is None else self._full(np.asarray(fields["sigma_after"], np.float64))
        weight = self.base.weight if fields["weight"] is None else self._full(np.asarray(fields["weight"], np.float64))
        offset = self.base.offset if fields["offset"] is None else self._full(np.asarray(fields["offset"], np.float64))
        power = self.base.power if fields["power"] is None else np.array(
            np.broadcast_to(np.asarray(fields["power"], np.float64), (self.K,)))
        return Dominance(before, after, weight, offset, power, float(lead))


def _base_dominance(K: int, C: int, s: Mapping[str, Any]) -> Dominance:
    """The dominance of a fit's settings before any search: every span sigma_init,
    weights 1, offsets 0, the settings' shape exponent and lead."""
    p = s["power"] if s["power"] is not None else (1.0 if s["dominance"] == "exponential" else 2.0)
    span = np.full((K, C), float(s["sigma_init"]))
    return Dominance(span, span.copy(), np.ones((K, C)), np.zeros((K, C)), np.full(K, float(p)), float(s["lead"]))


def dominance_from_cohen_massaro(cm: Any, classes: Sequence[str], channels: Sequence[str], s: Mapping[str, Any],
                                 packed: Packed, table: np.ndarray) -> Dominance:
    """The dominance of a fitted Cohen-Massaro model in DAM's terms.

    Cohen-Massaro's ``alpha exp(-theta |tau|**c)`` is DAM's ``weight
    exp(-(|tau| / s)**p / p)`` with p = c and s = (p theta)**(-1/p) seconds,
    and the same centre offsets; DAM's span is s over the span duration,
    which with ``duration_exponent`` 0 is the duration cap for every
    instance (so the two are the same function), and else the class's mean
    span duration in the data. Spans are clipped to ``sigma_bounds``.
    """
    if tuple(cm.classes) != tuple(classes) or tuple(cm.channels) != tuple(channels):
        raise TrainingError(
            "the Cohen-Massaro start was fitted on other classes or channels than this fit's: fit it on the "
            "same utterances with the same channels (dam-live eval's baselines are)"
        )
    p = float(cm.power)
    seconds_before = (p * np.asarray(cm.theta_back)) ** (-1.0 / p)
    seconds_after = (p * np.asarray(cm.theta_fwd)) ** (-1.0 / p)
    cls = table[packed.phoneme]
    K = len(classes)
    counts = np.bincount(cls, minlength=K)
    unit = np.bincount(cls, weights=packed.dspan, minlength=K) / np.maximum(counts, 1)
    unit = np.where(counts > 0, unit, float(s["duration_cap"]))[:, None]  # (K, 1) seconds per span unit
    low, high = s["sigma_bounds"]
    before = np.clip(seconds_before / unit, low, high)
    after = np.clip(seconds_after / unit, low, high)
    weight = np.clip(np.asarray(cm.alpha, np.float64), *s["weight_bounds"])
    offset = np.clip(np.asarray(cm.offset, np.float64), *s["offset_bounds"])
    return Dominance(np.ascontiguousarray(before), np.ascontiguousarray(after), np.ascontiguousarray(weight),
                     np.ascontiguousarray(offset), np.full(K, p), float(s["lead"]))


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
            coef, rest = problem.animeme_step(spans.unpack(x))
            penalty = problem.ridge_term(coef, rest)

            def objective(z: np.ndarray) -> tuple[float, np.ndarray]:
                r = problem.loss(coef, rest, spans.unpack(z), want_power=spans.learn_power)
                return r.loss + penalty, spans.pack_gradient(r)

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


def _fit_projected(problem, spans, x, lower, upper, s, progress, validation=None, record=None):
    """L-BFGS-B on the projected objective E*(sigma) = min_a E(a, sigma).

    Every evaluation solves the animeme step exactly, so by the envelope
    theorem dE*/dsigma is the partial derivative at the optimal a: the
    alternation with the inner step taken to convergence. One iteration
    counts as one round; it stops when three rounds together lower E by
    less than three times ``tolerance`` (relative), or after
    ``max_rounds * dominance_iterations`` iterations.

    With *validation* (a :class:`_Problem` of held-out utterances) the
    model of every iteration is scored on it, the search stops when
    ``validation_patience`` iterations in a row did not improve that score,
    and the best-scoring iterate is returned (early stopping); *record*
    (a dict) gets the scores and the best iteration.
    """
    from scipy.optimize import minimize

    last: dict[str, Any] = {}

    def objective(z: np.ndarray) -> tuple[float, np.ndarray]:
        d = spans.unpack(z)
        coef, rest = problem.animeme_step(d)
        r = problem.loss(coef, rest, d, want_power=spans.learn_power)
        last.update(x=z.copy(), coef=coef, rest=rest, d=d)
        return r.loss + problem.ridge_term(coef, rest), spans.pack_gradient(r)

    history: list[float] = [objective(x)[0]]
    limit = s["max_iterations"] or s["max_rounds"] * s["dominance_iterations"]
    bar = _progress(limit, enabled=progress)
    best = record if record is not None else {}
    best.update(score=math.inf, x=x, iteration=0, scores=[])

    def score_validation(z: np.ndarray) -> None:
        if not (last and np.array_equal(last["x"], z)):
            objective(z)
        score = validation.loss(last["coef"], last["rest"], last["d"]).loss
        best["scores"].append(float(score))
        if score < best["score"]:
            best.update(score=float(score), x=z.copy(), iteration=len(history) - 1)

    if validation is not None:
        score_validation(x)

    def callback(intermediate_result) -> None:  # the name makes scipy pass the OptimizeResult
        energy = float(intermediate_result.fun)
        history.append(energy)
        bar.update(1)
        bar.set_postfix(rmse=f"{math.sqrt(energy / problem.p.targets.size):.4f}")
        if validation is not None:
            score_validation(np.asarray(intermediate_result.x))
            if len(history) - 1 - best["iteration"] >= s["validation_patience"]:
                raise StopIteration
        if search_stalled(history, s["tolerance"]):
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
    if validation is not None:
        reason = (f"validation error lowest at iteration {best['iteration']} of {len(history) - 1} "
                  f"({reason})")
        return np.clip(best["x"], lower, upper), history, len(history) - 1, converged, reason
    return np.clip(result.x, lower, upper), history, len(history) - 1, converged, reason


def fit_dam(
    utterances: Sequence[Utterance],
    *,
    channels: str | Sequence[str] | None = "mouth",
    progress: bool = False,
    metadata: Mapping[str, Any] | None = None,
    start: Any = None,
    validation: Sequence[Utterance] | None = None,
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
    start : CohenMassaro or DamModel, optional
        Where the dominance search starts: a fitted Cohen-Massaro
        (:func:`dam_live.train.baselines.fit_cohen_massaro`, on the same
        utterances and channels; its dominances in DAM's terms, see
        :func:`dominance_from_cohen_massaro`), or a DAM model with the same
        classes and channels (its dominances). With the first, use the
        normalised form, per-channel spans, weights and offsets, the
        Cohen-Massaro power and ``duration_exponent`` 0: that family
        contains Cohen-Massaro, and the search only goes down from it.
        Default: every span ``sigma_init``.
    validation : sequence of Utterance, optional
        Held-out utterances (never the test set): the dominance search
        keeps the iterate that scores best on them and stops after
        ``validation_patience`` (10) iterations without improvement (early
        stopping; the projected method only). Their scores are in the
        model's metadata.
    **settings
        Keyword settings, defaults in :data:`FIT_DEFAULTS`:

        order (3) : polynomial order M.
        output_form ("normalised") : "sum" (the seed paper's words) or
        "normalised"; normalised won on held-out GRID data (MODEL_CARD.md).
        ridge (1.0) : lambda of the ridge term (summed-squared-error units).
        pose_prior (0.0) : lambda of a penalty on each class's pose at the
        start, centre and end of its animeme (rest + A(u), u = -1/2, 0, 1/2)
        away from the mean recorded pose of its frames:
        a class that never dominates in the data (always mixed with its
        neighbours) keeps a plausible pose when it is alone (a long phoneme).
        truncation (3.0), duration_cap (0.3 s), epsilon (1e-4) : as in the model.
        sigma_init (0.5), sigma_bounds ((0.05, 3.0)) : span start and bounds.
        per_channel_spans (False) : sigma of shape (K, C) instead of (K,)
        (about ten times the fit time).
        separate_spans (True) : fit sigma_after (carry-over) apart from sigma
        (anticipation); False gives the paper's symmetric spans.
        learn_weights (False), per_channel_weights (False), weight_bounds
        ((0.01, 100)) : fit the dominance weights ("weighted Gaussian
        dominance"), per class, or per class and channel; normalised form only.
        offsets (None), offset_bounds ((-0.15, 0.15) s) : fit dominance
        centre offsets, per "class" or per "channel" (class and channel).
        hold_ends (False) : clamp the animeme's normalised time to [-1/2, 1/2]
        (True) or [-h, h] (a number h).
        dominance ("gaussian") : or "exponential" (Cohen-Massaro's shape; use
        a larger truncation, e.g. 8).
        power (None), learn_power (False), power_bounds ((0.7, 3.0)) : the
        shape exponent p of exp(-x**p / p) (None: from dominance), fitted
        per class when learn_power.
        taper (False) : every dominance reaches zero continuously at the
        truncation (no jump where an instance stops counting).
        duration_exponent (1.0) : spans follow the capped duration to this
        power (0: fixed spans in seconds, as Cohen-Massaro's).
        min_duration (0.0 s) : floor of the duration in the animeme's
        normalised time and the spans (very short phonemes move the mouth no
        faster than this long ones).
        plateau (0.0 s) : a phoneme longer than the duration cap holds its
        dominance's peak over up to this many seconds of its extra length.
        lead_silence (False) : a silence before an utterance's first speech
            gets its own class, ``sil_lead`` (the breath before speech is not
            the lips settling after it).
        silence_hold (0.0 s) : a silence plays its animeme's first half over
        this many seconds after its start and holds its middle pose after
        (0: normalised time over its whole length, as every class).
        anticipation_limit (None) : seconds before its start that a phoneme
        may first influence the face (the live lookahead the model is fitted
        for: streaming at it equals the offline output).
        carryover_limit (None) : seconds after its end that a phoneme may
        last influence the face (a long silence then shows only itself).
        fix_rest (False) : the rest pose is the mean recorded pose of the
        silence frames instead of a fitted intercept; with ``silence_hold``,
        of the frames of silences after speech past their hold (the face
        settled after speech), and the silence's animeme holds it there
        (A(0) = 0), so a long pause and an idle stream show the same pose.
        silence_at_rest (False) : the silence class's animeme is zero (the
        rest pose) all along: a silence holds the face at rest however long
        it is, instead of replaying the gestures the data has in silences
        (breathing in before speech) stretched over its length.
        refine (True) : search the dominances; False fits only the animemes
        (exactly) for the start's dominances (with a Cohen-Massaro start:
        polynomial animemes on Cohen-Massaro's dominances).
        learn_lead (False), lead (0.0 s), lead_bounds ((-0.2, 0.2) s) : the
        lead time (fitted when learn_lead, else held at lead).
        min_frames (25) : frames a phoneme needs to get its own class.
        max_rounds (30), tolerance (1e-5), dominance_iterations (20) : the
        alternation stops after max_rounds or when E falls by less than
        tolerance (relative) in a round.
        max_iterations (None) : the projected search's iteration limit
        (default max_rounds * dominance_iterations), e.g. the best iteration
        of a validated fit, to fit all the data as long.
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
    for key in ("sigma_bounds", "lead_bounds", "weight_bounds", "power_bounds", "offset_bounds"):
        s[key] = tuple(float(b) for b in s[key])
    _check_settings(s)
    if not utterances:
        raise TrainingError("no utterances to train on")
    try:
        chosen = resolve_channels(channels, common_channels(utterances))
    except Exception as error:
        raise TrainingError(str(error)) from None
    packed = pack_utterances(
        utterances, chosen, duration_cap=s["duration_cap"], duration_exponent=float(s["duration_exponent"]),
        min_duration=float(s["min_duration"]),
    )
    phoneme_classes, fallbacks, reasons = choose_classes(packed, min_frames=s["min_frames"])
    table = class_table(phoneme_classes, fallbacks)
    classes, lead = phoneme_classes, None
    if s["lead_silence"]:
        if SILENCE not in classes or int(packed.frame_leading.sum()) < s["min_frames"]:
            raise TrainingError(f"lead_silence needs at least {s['min_frames']} frames of leading silence in the data")
        classes, lead = (*phoneme_classes, LEAD_SILENCE), len(phoneme_classes)
    hold = np.zeros(len(classes))
    if s["silence_hold"] > 0:
        if SILENCE not in classes:
            raise TrainingError("silence_hold needs silence (sil) segments in the data")
        hold[classes.index(SILENCE)] = float(s["silence_hold"])
        if lead is not None:
            hold[lead] = -float(s["silence_hold"])
    cls, frame_cls = packed.classes_of(table, lead)
    problem = _Problem(packed, cls, frame_cls, len(classes), s, hold)
    base = _base_dominance(problem.K, problem.C, s)
    started_from = None
    if start is not None:
        whole = isinstance(start, DamModel) and tuple(start.classes) == tuple(classes)
        base, started_from = _start_dominance(start, classes if whole else phoneme_classes, chosen, s, packed,
                                              table, base)
        if lead is not None and not whole:  # the leading silence starts as the silence
            base = _copy_class(base, phoneme_classes.index(SILENCE))
    spans = _Spans(problem.K, problem.C, s, base, keep_power=s["power"] is not None or start is not None)

    fit = _fit_projected if s["method"] == "projected" else _fit_alternating
    x = spans.pack(base)
    history: list[float] = []
    rounds = 0
    if start is None and (s["per_channel_spans"] or s["per_channel_weights"] or s["offsets"] == "channel"):
        # Per-channel spans, weights and offsets have local minima: start them
        # from the fitted ones shared by all channels (copied to every channel).
        # Separate spans are not staged the same way: from the symmetric optimum
        # they settle in a worse minimum than from sigma_init on GRID (MODEL_CARD.md).
        simple_settings = {
            **s, "per_channel_spans": False, "per_channel_weights": False,
            "offsets": "class" if s["offsets"] else None,
        }  # fmt: skip
        simple = _Spans(problem.K, problem.C, simple_settings, base)
        z, history, rounds, _, _ = fit(problem, simple, simple.pack(base), *_limits(simple), simple_settings, progress)
        x = spans.pack(simple.unpack(z))
    start_objective = None
    if start is not None:
        d0 = spans.unpack(x)
        coef0, rest0 = problem.animeme_step(d0)
        start_objective = problem.loss(coef0, rest0, d0).loss + problem.ridge_term(coef0, rest0)
    held_out = None
    if validation:
        if s["method"] != "projected":
            raise TrainingError("validation (early stopping) needs method='projected'")
        held = pack_utterances(
            validation, chosen, duration_cap=s["duration_cap"], duration_exponent=float(s["duration_exponent"]),
            min_duration=float(s["min_duration"]),
        )
        held_out = _Problem(held, *held.classes_of(table, lead), len(classes), s, hold)
    validation_info = None
    if s["refine"]:
        if held_out is not None:
            best: dict[str, Any] = {}
            x, more, extra, converged, reason = _fit_projected(
                problem, spans, x, *_limits(spans), s, progress, validation=held_out, record=best
            )
            validation_info = {
                "n_utterances": len(held.uids),
                "best_iteration": best["iteration"],
                "rmse": [round(math.sqrt(v / held.targets.size), 6) for v in best["scores"]],
            }
        else:
            x, more, extra, converged, reason = fit(problem, spans, x, *_limits(spans), s, progress)
        history, rounds = history + more, rounds + extra
    else:
        converged, reason = True, "dominances held at the start (refine=False)"

    # Finish with an exact animeme step for the final dominances as saved (rounded), then round.
    digits = s["significant_digits"]
    dominance_fields = spans.model_fields(x, digits)
    rounded = spans.dominance_of(dominance_fields, float(round_significant(np.array(spans.unpack(x).lead), digits)))
    coef, rest = problem.animeme_step(rounded)
    model_fields = dict(
        coefficients=round_significant(coef, digits),
        rest_pose=round_significant(rest, digits),
        lead=rounded.lead,
        **dominance_fields,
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
        "start": started_from,
        "rounds": rounds,
        "converged": converged,
        "stop_reason": reason,
        "objective_history": [float(f"{e:.7g}") for e in history],
        "fit_seconds": round(seconds, 2),
        "class_frames": {p: int(n) for p, n in zip(PHONEMES, packed.phoneme_frames()) if n > 0},
        # The recorded face in silence (mean of the frames labelled sil), for the edges' checks.
        "silence_pose": _silence_pose(packed),
        "fallback_reasons": {p: f"{reasons[p]}: uses {fallbacks[p]}" for p in fallbacks},
    }
    if start_objective is not None:
        info["start_objective"] = float(f"{start_objective:.7g}")
    if validation_info is not None:
        info["validation"] = validation_info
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
        hold_ends=s["hold_ends"] if isinstance(s["hold_ends"], bool) else float(s["hold_ends"]),
        dominance=s["dominance"] if model_fields["power"] is None else "gaussian",
        taper=bool(s["taper"]),
        duration_exponent=float(s["duration_exponent"]),
        anticipation_limit=None if s["anticipation_limit"] is None else float(s["anticipation_limit"]),
        carryover_limit=None if s["carryover_limit"] is None else float(s["carryover_limit"]),
        min_duration=float(s["min_duration"]),
        plateau=float(s["plateau"]),
        silence_hold=float(s["silence_hold"]),
        fallbacks=fallbacks,
        mean_durations=mean_durations(packed),
        metadata=meta,
        **model_fields,
    )
    # The training error of the model as saved (rounded), by the fit's kernel.
    span_before, span_after = model.span_arrays()
    saved = Dominance(span_before, span_after, model.weight_array(), model.offset_array(), model.power_array(),
                      model.lead)
    loss = problem.loss(model.coefficients, model.rest_pose, saved).loss
    train_rmse = math.sqrt(loss / packed.targets.size)
    info["train_rmse"] = round(train_rmse, 6)
    meta["training"] = {**dict(meta.get("training", {})), **info}
    model = model.replace(metadata=meta)
    return FitResult(model, history, rounds, converged, train_rmse, seconds, info)


def _copy_class(d: Dominance, k: int) -> Dominance:
    """*d* with one more class at the end, a copy of class *k*."""
    def more(a: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(np.concatenate([a, a[k : k + 1]]))

    return Dominance(more(d.before), more(d.after), more(d.weight), more(d.offset), more(d.power), d.lead)


def _silence_pose(packed: Packed) -> list[float] | None:
    silent = packed.frame_phoneme == _PHONEME_INDEX["sil"]
    if not np.any(silent):
        return None
    return [round(float(v), 6) for v in packed.targets[silent].mean(axis=0)]


def _start_dominance(start: Any, classes, channels, s, packed, table, base: Dominance) -> tuple[Dominance, str]:
    """The dominance a fit starts from (see :func:`fit_dam`'s *start*), and its name."""
    if isinstance(start, DamModel):
        if tuple(start.classes) != tuple(classes) or tuple(start.channels) != tuple(channels):
            raise TrainingError("the start model has other classes or channels than this fit")
        before, after = start.span_arrays()
        d = Dominance(before, after, start.weight_array(), start.offset_array(), start.power_array(), start.lead)
        return d._replace(lead=base.lead if not s["learn_lead"] else d.lead), "dam_model"
    if getattr(start, "name", None) == "cohen_massaro":
        d = dominance_from_cohen_massaro(start, classes, channels, s, packed, table)
        if s["power"] is None and not s["learn_power"] and s["dominance"] == "gaussian":
            raise TrainingError(
                f"starting from Cohen-Massaro needs its shape: give power={float(start.power):g} (or learn_power)"
            )
        if s["power"] is not None:
            d = d._replace(power=np.full(len(classes), float(s["power"])))
        return d, "cohen_massaro"
    raise TrainingError(f"start: expected a CohenMassaro or a DamModel, got {type(start).__name__}")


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
