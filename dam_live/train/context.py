"""Context-dependent animemes: one animeme per class and group of the class before it.

A fitted model's animemes are refitted with its dominances held, once per
class and *context group* (the group of the previous phoneme's class), each
pulled toward the class's own animeme by a ridge of strength *pull*:

    minimise  sum over frames |y - w(t)|^2 + pull * sum_{g,k} |a[g, k] - a[k]|^2

plus the base fit's pose prior (each animeme's pose at its start, middle
and end near its class's recorded pose, with the model's ``pose_prior``).
The output is linear in the animemes, so this is one least-squares system
(the animeme step of :mod:`dam_live.train.fit` over G * K animemes); a huge
pull gives back the model's own animemes, and the rest pose stays the
model's. The system's normal equations do not depend on the pull, so
:func:`fit_context` builds them once and solves for every pull asked for,
choosing on validation utterances when given.

Only the left context is used: a stream knows the phoneme before when a
phoneme arrives, so streaming still equals offline
(:attr:`dam_live.model.DamModel.context_groups`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from ..errors import TrainingError
from ..io.capture import Utterance
from ..kernels.training import train_dam_gram
from ..model import LEAD_SILENCE, DamModel
from ..phonemes import SILENCE, canonical
from .evaluate import offline_rmse
from .fit import _class_poses, _pose_prior_rows, class_table, fit_settings, pack_utterances, round_significant

__all__ = ["DEFAULT_CONTEXT_GROUPS", "DEFAULT_PULLS", "ContextFit", "context_groups_for", "fit_context"]

#: Groups of the previous phoneme that the animemes depend on; a class in
#: none of them makes one more group. Pairs of phonemes that leave the mouth
#: alike (voiced and voiceless, near vowels). On the GRID validation split
#: (MODEL_CARD.md, variants) 20 groups beat 6, 8, 10 and 14 coarser ones and
#: one group per class (33), which also takes three times as long.
DEFAULT_CONTEXT_GROUPS: tuple[tuple[str, ...], ...] = (
    (SILENCE,),
    ("P", "B"), ("M",), ("F", "V"),
    ("UW", "UH"), ("OW",), ("AO", "OY"), ("W",), ("R", "ER"),
    ("AA", "AW"), ("AY",), ("AE", "AH"), ("EH", "EY"), ("IY", "IH"),
    ("T", "D"), ("N", "L"), ("S", "Z"), ("TH", "DH"), ("CH", "JH", "SH", "ZH", "Y"), ("K", "G", "NG", "HH"),
)

#: Pulls tried by default (chosen on validation; without validation the middle one).
DEFAULT_PULLS = (0.3, 1.0, 3.0, 10.0)

#: Instances of a (previous group, class) pair the data needs before the
#: pair gets its own animeme (rarer ones play the class's own).
DEFAULT_MIN_INSTANCES = 20

#: Validation scores within this fraction of the best count as a tie, which
#: :func:`settle_distance` breaks.
TIE = 5e-4

#: The trailing silence :func:`settle_distance` gives each utterance, and the
#: seconds of frames after it (seconds).
SETTLE_SILENCE, SETTLE_AFTER = 1.0, 2.0


@dataclass(frozen=True)
class ContextFit:
    """What :func:`fit_context` returns.

    model : DamModel, the model with its context animemes
    pull : float, the pull used (chosen on validation when there was some)
    validation_rmse : dict, pull -> RMSE on the validation utterances
        (``"none"``: the model without context); empty without validation
    train_rmse : float, on the fitting frames, with the context animemes
    seconds : float
    """

    model: DamModel
    pull: float
    validation_rmse: dict = field(default_factory=dict)
    train_rmse: float = math.nan
    seconds: float = 0.0


def context_groups_for(
    model: DamModel, groups: Sequence[Sequence[str]] = DEFAULT_CONTEXT_GROUPS
) -> tuple[tuple[str, ...], ...]:
    """The model's classes split by *groups* of phonemes: a class joins the
    group holding its phoneme (the leading silence joins silence's), the
    classes in none make one more group; empty groups are left out."""
    where: dict[str, int] = {}
    for g, group in enumerate(groups):
        for phoneme in group:
            if phoneme == LEAD_SILENCE:  # a model's own layout given back: it follows silence
                continue
            name = canonical(phoneme)
            if name in where:
                raise TrainingError(f"context groups: {name!r} is in two groups")
            where[name] = g
    rest = len(groups)
    members: list[list[str]] = [[] for _ in range(rest + 1)]
    for k in model.classes:
        key = SILENCE if k == LEAD_SILENCE else k
        members[where.get(key, rest)].append(k)
    return tuple(tuple(m) for m in members if m)


def settle_distance(model: DamModel, utterances: Sequence[Utterance]) -> float:
    """How far the face stays from the rest pose once speech is over: the
    largest |frame - rest| (any channel, 100 fps) after each utterance's
    speech, a trailing silence of :data:`SETTLE_SILENCE` s and
    :data:`SETTLE_AFTER` s beyond it, from ``silence_hold`` after the
    speech ends (the lips have settled), worst over *utterances*."""
    from ..events import PhonemeEvent
    from ..synth import frame_times, synthesize

    worst = 0.0
    for u in utterances:
        events = list(u.events)
        while events and events[-1].phoneme == SILENCE:
            events.pop()
        if not events:
            continue
        end = events[-1].end if events[-1].end is not None else events[-1].start
        events.append(PhonemeEvent(SILENCE, end, end + SETTLE_SILENCE))
        times = frame_times(end + SETTLE_SILENCE + SETTLE_AFTER, 100.0)
        after = times > end + model.silence_hold
        frames = synthesize(model, events, times, strict=False)[after]  # whole, as the speed limit runs
        worst = max(worst, float(np.abs(frames - model.rest_pose).max()))
    return worst


def fit_context(
    model: DamModel,
    utterances: Sequence[Utterance],
    *,
    groups: Sequence[Sequence[str]] = DEFAULT_CONTEXT_GROUPS,
    pulls: Sequence[float] = DEFAULT_PULLS,
    validation: Sequence[Utterance] | None = None,
    pose_prior: float | None = None,
    min_instances: int = DEFAULT_MIN_INSTANCES,
    after_silence: bool = False,
) -> ContextFit:
    """Give *model* context animemes fitted on *utterances* (its dominances held).

    Parameters
    ----------
    model : DamModel, a fitted model without context animemes
    utterances : the utterances the model was fitted on
    groups : phoneme groups (:data:`DEFAULT_CONTEXT_GROUPS`; :func:`context_groups_for`)
    pulls : ridge strengths toward the class's own animeme to try
    validation : held-out utterances: the pull that scores best on them wins
        (and the model without context is scored too, in ``validation_rmse``);
        of pulls within :data:`TIE` of the best, the one with the smallest
        :func:`settle_distance` on them; without them the middle pull of
        *pulls* is used
    pose_prior : float, optional
        Strength of the pose prior on every context animeme (default: the
        model's own fit's ``pose_prior``; 0: none)
    min_instances : int
        Instances of a (group, class) pair the data needs for its own
        animeme; rarer pairs keep the class's (:data:`DEFAULT_MIN_INSTANCES`)
    after_silence : bool, default False
        Phonemes after a silence get context animemes too (by default they
        keep the class's own: see the comment in ``_ContextSystem``)

    Raises
    ------
    TrainingError
        No utterances, a model that already has context, a pull <= 0.
    """
    started = time.perf_counter()
    if model.context_groups is not None:
        raise TrainingError("the model already has context animemes: fit them on the model without")
    if not utterances:
        raise TrainingError("no utterances to fit the context animemes on")
    pulls = [float(p) for p in pulls]
    if not pulls or not all(math.isfinite(p) and p > 0 for p in pulls):
        raise TrainingError(f"context pulls must be positive numbers, got {pulls!r}")
    layout = context_groups_for(model, groups)
    if pose_prior is not None and not (math.isfinite(pose_prior) and pose_prior >= 0):
        raise TrainingError(f"pose_prior must be a number >= 0, got {pose_prior!r}")
    if isinstance(min_instances, bool) or not isinstance(min_instances, int) or min_instances < 1:
        raise TrainingError(f"min_instances must be an integer >= 1, got {min_instances!r}")
    system = _ContextSystem(model, utterances, layout, pose_prior, min_instances, bool(after_silence))
    candidates = system.solve(pulls)
    scores: dict[Any, float] = {}
    if validation:
        scores["none"] = offline_rmse(model, validation)
        for p, candidate in candidates.items():
            scores[p] = offline_rmse(candidate, validation)
        best = min(scores[p] for p in pulls)
        # Among the pulls that tie for the best score, the one whose face settles
        # nearest the rest pose after speech (the edges no frame of the data shows).
        tied = [p for p in pulls if scores[p] <= best * (1.0 + TIE)]
        settle = {p: settle_distance(candidates[p], validation) for p in tied}
        chosen = min(tied, key=lambda p: (settle[p], scores[p]))
    else:
        chosen = sorted(pulls)[len(pulls) // 2]
    fitted = candidates[chosen]
    train_rmse = system.rmse(fitted)
    seconds = time.perf_counter() - started
    metadata = dict(fitted.metadata)
    training = dict(metadata.get("training", {}))
    training["context"] = {
        "groups": [list(g) for g in layout],
        **({"settle_distance": {str(p): round(v, 5) for p, v in settle.items()}} if validation else {}),
        "pull": chosen,
        "pose_prior": system.pose_prior,
        "min_instances": min_instances,
        "after_silence": bool(after_silence),
        "own_animemes": int((~system.rare).sum()),
        "pulls_tried": pulls,
        "validation_rmse": {str(k): v for k, v in scores.items()},
        "train_rmse": round(train_rmse, 6),
        "fit_seconds": round(seconds, 2),
    }
    metadata["training"] = training
    return ContextFit(fitted.replace(metadata=metadata), chosen, {str(k): v for k, v in scores.items()},
                      train_rmse, seconds)


class _ContextSystem:
    """The least-squares problem of the animemes over (group, class), solved one channel at a time."""

    def __init__(self, model: DamModel, utterances: Sequence[Utterance], layout: tuple[tuple[str, ...], ...],
                 pose_prior: float | None = None, min_instances: int = 1, after_silence: bool = False):
        s = fit_settings(model)
        self.model, self.layout = model, layout
        K, M, C, G = model.n_classes, model.order, model.n_channels, len(layout)
        self.K, self.M, self.C, self.G = K, M, C, G
        try:
            packed = pack_utterances(utterances, model.channels, duration_cap=model.duration_cap,
                                     duration_exponent=model.duration_exponent, min_duration=model.min_duration)
        except TrainingError as error:
            raise TrainingError(f"context animemes: {error}") from None
        self.packed = packed
        phoneme_classes = [k for k in model.classes if k != LEAD_SILENCE]
        table = class_table(phoneme_classes, model.fallbacks)
        lead = model.classes.index(LEAD_SILENCE) if LEAD_SILENCE in model.classes else None
        cls, frame_cls = packed.classes_of(table, lead)
        # The group of the class before each instance (the first of an utterance: the leading silence's).
        group_of = model.replace(
            context_groups=layout, context_coefficients=np.tile(model.coefficients[None], (G, 1, 1, 1))
        ).context_group_of()
        previous = np.empty_like(cls)
        previous[1:] = cls[:-1]
        previous[packed.instance_offsets[:-1]] = model.lead_class
        self.cls = np.ascontiguousarray(cls + K * group_of[previous], np.int32)
        # The training kernels index every class array by the instance's class:
        # for G * K animeme classes, each class's dominance repeats for every group.
        plain = model.kernel_args()
        self.args = plain._replace(**{
            name: np.ascontiguousarray(np.tile(getattr(plain, name), (G,) + (1,) * (getattr(plain, name).ndim - 1)))
            for name in ("span_before", "span_after", "weight", "offset", "power", "cut", "scale", "hold")
        })
        # Coefficients the base fit held at zero stay zero in every group (a silence
        # held at rest: fix_rest with silence_hold makes A_sil(0) = 0, silence_at_rest all of it).
        frozen = np.zeros((G, K, M + 1), bool)
        if s.get("silence_at_rest"):
            for k in (SILENCE, LEAD_SILENCE):
                if k in model.classes:
                    frozen[:, model.classes.index(k), :] = True
        elif s.get("fix_rest") and float(s.get("silence_hold", 0.0)) > 0 and SILENCE in model.classes:
            k = model.classes.index(SILENCE)
            if np.all(model.coefficients[k, 0] == 0.0):
                frozen[:, k, 0] = True
        # A (group, class) pair the data has fewer than min_instances of keeps the class's
        # own animeme exactly: GRID's 51 words show few of English's transitions, and an
        # animeme fitted on a handful (or none) would stand for all of them.
        counts = np.bincount(self.cls, minlength=G * K).reshape(G, K)
        self.rare = counts < min_instances
        if not after_silence:
            # After a silence a phoneme plays its own animeme: the aligned data puts a
            # stop's closure in the silence before it (the lips close before the burst),
            # so an animeme after silence learns the closure as done and a "b" after a
            # pause of new text would not close the lips.
            self.rare[int(group_of[model.lead_class])] = True
        frozen |= self.rare[:, :, None]
        self.frozen = frozen.reshape(-1)
        self.target = np.tile(model.coefficients[None], (G, 1, 1, 1)).reshape(G * K * (M + 1), C)
        self.digits = s.get("significant_digits", 7)
        # The base fit's pose prior holds for every context animeme too: its pose at the
        # start, middle and end stays near its class's recorded pose (normal-equation terms).
        self.prior = None
        strength = float(s.get("pose_prior", 0.0) or 0.0) if pose_prior is None else float(pose_prior)
        self.pose_prior = strength
        if strength > 0:
            poses = np.tile(_class_poses(packed, frame_cls, K), (G, 1))
            rows, targets = _pose_prior_rows(G * K, M, poses)
            rows = rows[:, 1:]  # the rest pose is held: column 0 moves to the right
            self.prior = (strength * rows.T @ rows, strength * rows.T @ (targets - model.rest_pose[None, :]))

    def _options(self, columns: slice) -> dict[str, Any]:
        a, model = self.args, self.model
        return dict(
            weight=np.ascontiguousarray(a.weight[:, columns]), offset=np.ascontiguousarray(a.offset[:, columns]),
            power=a.power, taper=model.taper, clamp=a.clamp, window=a.window, lead=model.lead,
            min_duration=model.min_duration, duration_cap=model.duration_cap, plateau=model.plateau, hold=a.hold,
        )

    def _normal_equations(self, columns: slice) -> tuple[np.ndarray, np.ndarray]:
        """(gram [P, P], rhs [P, c]) over the coefficients of the channels in *columns*, the rest
        pose held (its terms moved to the right), for channels that share their dominances."""
        p, a, model = self.packed, self.args, self.model
        gram, rhs = train_dam_gram(
            p.times, p.frame_offsets, self.cls, p.centre - model.lead, p.dur, p.dspan, p.instance_offsets,
            np.ascontiguousarray(a.span_before[:, columns]), np.ascontiguousarray(a.span_after[:, columns]),
            order=self.M, truncation=model.truncation, epsilon=model.epsilon,
            normalised=model.output_form == "normalised", targets=np.ascontiguousarray(p.targets[:, columns]),
            channel_shared=True, **self._options(columns),
        )
        rest = model.rest_pose[columns]
        return np.ascontiguousarray(gram[0, 1:, 1:]), rhs[1:] - np.outer(gram[0, 1:, 0], rest)

    def solve(self, pulls: Sequence[float]) -> dict[float, DamModel]:
        """The model with context animemes for each pull."""
        import scipy.linalg  # the train extra

        a = self.args
        shared = all(bool(np.all(x == x[:, :1])) for x in (a.span_before, a.span_after, a.weight, a.offset))
        # One channel at a time (all at once when they share their dominances): the
        # gram of G * K * (M+1) unknowns is built per utterance chunk, so memory
        # stays at a few of them, not one per channel.
        groups = [slice(None)] if shared else [slice(c, c + 1) for c in range(self.C)]
        P = self.target.shape[0]
        solutions = {float(p): np.empty((P, self.C)) for p in pulls}
        for columns in groups:
            gram, rhs = self._normal_equations(columns)
            if self.prior is not None:
                gram = gram + self.prior[0]
                rhs = rhs + self.prior[1][:, columns]
            target = self.target[:, columns]
            for pull, solution in solutions.items():
                system = gram + pull * np.eye(P)
                right = rhs + pull * target
                # Held coefficients (at the class's own values): their terms move to the right.
                held = target[self.frozen]
                right -= system[:, self.frozen] @ held
                system[self.frozen, :] = 0.0
                system[:, self.frozen] = 0.0
                system[self.frozen, self.frozen] = 1.0
                right[self.frozen] = held
                try:  # LAPACK: 14 times the numba Cholesky's speed on systems this size
                    solution[:, columns] = scipy.linalg.cho_solve(scipy.linalg.cho_factor(system), right)
                except np.linalg.LinAlgError:  # not positive definite: cannot happen with pull > 0
                    raise TrainingError("the context animeme system is singular: use a larger pull") from None
        shape = (self.G, self.K, self.M + 1, self.C)
        return {
            pull: self.model.replace(context_groups=self.layout,
                                     context_coefficients=round_significant(solution.reshape(shape), self.digits))
            for pull, solution in solutions.items()
        }

    def rmse(self, model: DamModel) -> float:
        """RMSE on the fitting frames by the training kernel's prediction."""
        from ..kernels.training import train_dam_loss

        p, a = self.packed, self.args
        loss = train_dam_loss(
            p.times, p.frame_offsets, self.cls, p.centre - model.lead, p.dur, p.dspan, p.instance_offsets,
            np.ascontiguousarray(model.animeme_coefficients(), np.float64), a.span_before, a.span_after,
            model.rest_pose.copy(), truncation=model.truncation, epsilon=model.epsilon,
            normalised=model.output_form == "normalised", targets=p.targets, want_lead=False, want_power=False,
            **self._options(slice(None)),
        ).loss
        return math.sqrt(loss / p.targets.size)
