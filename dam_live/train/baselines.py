"""The paper's two baselines and two floors, fitted on the same data as DAM.

- :class:`CohenMassaro` (Cohen & Massaro 1993): per class k and channel c
  a target T, a magnitude alpha, anticipation and carry-over rates
  theta_back / theta_fwd and a time offset; dominance
  ``alpha exp(-theta |tau|**c)`` with c = 1, output
  ``sum_s D_s T_s / sum_s D_s``. Fitted like DAM (the same optimiser, so
  neither model is favoured by a better search): targets by ridge least
  squares with the dominances fixed, exactly, inside every evaluation of a
  bounded L-BFGS-B search over log alpha, log theta and the offset.
- :class:`MMM` (Ezzat, Geiger & Poggio 2002): per class a Gaussian (mean,
  diagonal variance); per utterance and channel the trajectory solves the
  banded system ``(D S D + lambda W^T W) y = D S D m``. The difference order
  (1 or 2), the duration weighting (none, or ``D_ii = sqrt(0.1 s / phone
  duration)``, which favours short phones) and lambda (one per channel)
  are chosen on a held-out part of the training utterances; then means and
  variances are refined by L-BFGS on the trajectory error of the training
  utterances (exact gradients through the banded solve).
- :class:`StaticPoses`: each class's mean pose held for the phone's
  duration (no coarticulation).
- :class:`MeanPose`: the training mean pose, always.

Every baseline uses DAM's classes (phonemes with at least ``min_frames``
frames, the rest through :func:`dam_live.model.default_fallbacks`) unless
given others, and has ``predict(utterance) -> np.ndarray [shape=(T, C)]``
with columns in its ``channels`` order.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
import zipfile
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

from ..errors import TrainingError
from ..io.capture import Utterance
from ..kernels.baselines import train_cm_channel, train_cm_loss, train_mmm_loss
from ..model import default_fallbacks
from .channels import resolve_channels
from .fit import Packed, choose_classes, class_table, common_channels, pack_utterances, search_stalled
from .split import validation_split

# scipy and tqdm (the optional "train" extra) are imported where they are
# used: the floors and saved baselines work without them (dam-live preview --compare).

__all__ = [
    "CohenMassaro",
    "MMM",
    "StaticPoses",
    "MeanPose",
    "fit_cohen_massaro",
    "fit_mmm",
    "fit_static",
    "fit_mean_pose",
    "save_baselines",
    "load_baselines",
]

#: Reference duration of the MMM duration weighting (seconds).
MMM_REFERENCE_DURATION = 0.1


@dataclass(frozen=True)
class _Setup:
    packed: Packed
    classes: tuple[str, ...]
    fallbacks: dict[str, str]
    table: np.ndarray  # class index of every canonical phoneme

    @property
    def frame_class(self) -> np.ndarray:
        return self.table[self.packed.frame_phoneme]

    @property
    def instance_class(self) -> np.ndarray:
        return self.table[self.packed.phoneme]


def _setup(
    utterances: Sequence[Utterance],
    channels: str | Sequence[str] | None,
    classes: Sequence[str] | None,
    fallbacks: Mapping[str, str] | None,
    min_frames: int,
) -> _Setup:
    if not utterances:
        raise TrainingError("no utterances to fit on")
    if isinstance(channels, (tuple, list)) and all(c in common_channels(utterances) for c in channels):
        chosen = tuple(channels)
    else:
        try:
            chosen = resolve_channels(channels, common_channels(utterances))
        except Exception as error:
            raise TrainingError(str(error)) from None
    packed = pack_utterances(utterances, chosen)
    if classes is None:
        classes, fallbacks, _ = choose_classes(packed, min_frames=min_frames)
    else:
        classes = tuple(classes)
        if fallbacks is None:
            fallbacks = default_fallbacks(classes)
    return _Setup(packed, tuple(classes), dict(fallbacks or {}), class_table(classes, fallbacks or {}))


def _pack_like(model, utterances: Sequence[Utterance]) -> tuple[Packed, np.ndarray]:
    packed = pack_utterances(utterances, model.channels)
    return packed, class_table(model.classes, model.fallbacks)


# ---------------------------------------------------------------------------
# Cohen-Massaro


@dataclass(frozen=True, eq=False)
class CohenMassaro:
    """A fitted Cohen-Massaro model; every array [shape=(K, C)].

    theta in 1/s, offset in seconds (positive: the dominance peaks after the
    segment's centre), power the exponent c of ``|tau|**c``.
    """

    channels: tuple[str, ...]
    classes: tuple[str, ...]
    fallbacks: Mapping[str, str]
    alpha: np.ndarray
    theta_back: np.ndarray
    theta_fwd: np.ndarray
    offset: np.ndarray
    target: np.ndarray
    power: float = 1.0
    info: dict = field(default_factory=dict)

    name = "cohen_massaro"

    def predict_packed(self, packed: Packed, table: np.ndarray) -> np.ndarray:
        _, pred, *_ = train_cm_loss(
            packed.times, packed.frame_offsets, table[packed.phoneme], packed.centre,
            packed.instance_offsets, self.alpha, self.theta_back, self.theta_fwd, self.offset,
            self.target, power=self.power, targets=packed.targets, want_grad=False,
        )
        return pred

    def predict(self, utterance: Utterance) -> np.ndarray:
        """Control signals [shape=(T, C)] at the utterance's frame times."""
        return self.predict_packed(*_pack_like(self, [utterance]))


def fit_cohen_massaro(
    utterances: Sequence[Utterance],
    *,
    channels: str | Sequence[str] | None = "mouth",
    classes: Sequence[str] | None = None,
    fallbacks: Mapping[str, str] | None = None,
    min_frames: int = 25,
    power: float = 1.0,
    ridge: float = 1e-4,
    alpha_bounds: tuple[float, float] = (1e-2, 1e2),
    theta_bounds: tuple[float, float] = (0.5, 500.0),
    offset_bounds: tuple[float, float] = (-0.1, 0.1),
    max_iterations: int = 500,
    max_shared_iterations: int = 100,
    tolerance: float = 1e-5,
    start: CohenMassaro | None = None,
    workers: int | None = None,
    progress: bool = False,
) -> CohenMassaro:
    """Fit Cohen-Massaro by the alternation of models.md, inner step exact.

    Two stages of bounded L-BFGS-B over log alpha, log theta and the offset,
    the targets solved exactly inside every evaluation: first each class's
    dominance shared by all channels (a start), then each channel's own
    search from there. The channels are independent; their searches run in
    *workers* threads at once (the kernel releases the GIL), and the result
    does not depend on how many.

    Parameters
    ----------
    utterances : sequence of Utterance
    channels : groups or names (see :mod:`dam_live.train.channels`), or the
        exact channel tuple to use.
    classes, fallbacks : optional, default DAM's rule (``min_frames``).
    power : float, default 1.0, the exponent c (fixed).
    ridge : float, default 1e-4, ridge on the targets (keeps rare classes sane).
    alpha_bounds, theta_bounds (1/s), offset_bounds (s) : search bounds.
    max_shared_iterations : int, default 100, L-BFGS-B iterations at most of
        the first stage (class dominances shared by all channels: a start).
    max_iterations : int, default 500, L-BFGS-B iterations at most of each
        channel's own search.
    tolerance : float, default 1e-5, stop when an iteration lowers the error
        by less than this fraction (DAM's rule).
    start : CohenMassaro, optional
        A fitted model to start each channel's search from (a warm start:
        e.g. one fitted on part of these utterances, or on the same ones by
        an earlier run). Its dominances are taken by class and channel name
        and clipped into the bounds; its targets are not needed (they are
        solved). The shared stage runs only when *start* lacks some of this
        fit's classes or channels, to start those.
    workers : int, optional
        Threads for the channels' searches; default ``os.cpu_count()``.
    progress : bool, default False, a tqdm bar on stderr.

    Returns
    -------
    CohenMassaro
        ``info`` holds ``iterations`` (L-BFGS-B iterations of both stages),
        ``shared_iterations``, ``evaluations`` (channel objective
        evaluations), ``train_rmse``, ``n_utterances``, ``warm_start`` and
        ``fit_seconds``.

    Raises
    ------
    TrainingError
        No utterances, unknown channels, a bad *start* or *workers*.
    """
    from concurrent.futures import ThreadPoolExecutor

    from scipy.optimize import minimize

    started = time.perf_counter()
    setup = _setup(utterances, channels, classes, fallbacks, min_frames)
    p = setup.packed
    cls = setup.instance_class.astype(np.int32)
    K, C = len(setup.classes), len(p.channels)
    if workers is None:
        workers = os.cpu_count() or 1
    if not (isinstance(workers, int) and workers >= 1):
        raise TrainingError(f"workers must be a positive number of threads, got {workers!r}")
    lower = np.repeat(np.array([math.log(alpha_bounds[0]), *[math.log(theta_bounds[0])] * 2, offset_bounds[0]]), K)
    upper = np.repeat(np.array([math.log(alpha_bounds[1]), *[math.log(theta_bounds[1])] * 2, offset_bounds[1]]), K)
    # One contiguous column per channel, packed once (the kernel reads a channel's frames in a row).
    columns = [np.ascontiguousarray(p.targets[:, c]) for c in range(C)]

    # The search is over z = (log alpha, log theta_back, log theta_fwd, offset in s). Measured:
    # the offset in 0.1 s units makes L-BFGS-B converge in 40 % fewer evaluations to a 2 %
    # lower training error and a 5 % higher validation error (it overfits): kept in seconds.
    def evaluate(c: int, z: np.ndarray):
        """Channel c at z [shape=(4 K,)]: (loss, dloss/dz, target (K,), pred (T,))."""
        parts = z.reshape(4, K)
        loss, pred, target, ga, gb, gf, go = train_cm_channel(
            p.times, p.frame_offsets, cls, p.centre, p.instance_offsets, np.exp(parts[0]), np.exp(parts[1]),
            np.exp(parts[2]), parts[3], power=power, ridge=ridge, targets=columns[c],
        )
        return loss, np.concatenate([ga, gb, gf, go]), target, pred

    bounds = list(zip(lower, upper))
    x0, missing = _cm_start(setup, p, cls, start, power, theta_bounds, lower, upper)
    shared_stage = start is None or bool(missing.any())
    bar = _bar((max_shared_iterations if shared_stage else 0) + C * max_iterations, progress, "Cohen-Massaro")
    with ThreadPoolExecutor(max_workers=min(workers, C)) as pool:
        try:
            shared_iterations, shared_evaluations = 0, 0
            if shared_stage:
                def shared_objective(z: np.ndarray):
                    # Every channel with the same dominances, summed in channel order (deterministic).
                    results = list(pool.map(lambda c: evaluate(c, z), range(C)))
                    return sum(r[0] for r in results), np.sum([r[1] for r in results], axis=0)

                shared, shared_iterations, shared_evaluations = _search(
                    shared_objective, _cm_defaults(setup, p, cls, theta_bounds), bounds, max_shared_iterations,
                    tolerance, minimize, bar,
                )
                for c in range(C):
                    x0[:, c] = np.where(missing[:, c], shared, x0[:, c]) if start is not None else shared

            def channel(c: int):
                last: dict[str, Any] = {}

                def function(z: np.ndarray):
                    loss, gradient, target, pred = evaluate(c, z)
                    last.update(z=z.copy(), target=target, pred=pred)
                    return loss, gradient

                x, iterations, evaluations = _search(function, x0[:, c], bounds, max_iterations, tolerance, minimize, bar)
                if "z" not in last or not np.array_equal(last["z"], x):  # the search ended elsewhere
                    function(x)
                    evaluations += 1
                return x, iterations, evaluations, last["target"], last["pred"]

            fitted = list(pool.map(channel, range(C)))
        finally:
            bar.close()
    x = np.stack([f[0] for f in fitted], axis=1).reshape(4, K, C)
    model = CohenMassaro(
        p.channels, setup.classes, setup.fallbacks, np.exp(x[0]), np.exp(x[1]), np.exp(x[2]),
        np.ascontiguousarray(x[3]), np.stack([f[3] for f in fitted], axis=1), float(power),
    )
    pred = np.stack([f[4] for f in fitted], axis=1)
    model.info.update(
        iterations=shared_iterations + sum(f[1] for f in fitted),
        shared_iterations=shared_iterations,
        evaluations=shared_evaluations * C + sum(f[2] for f in fitted),
        train_rmse=float(np.sqrt(np.mean((pred - p.targets) ** 2))),
        n_utterances=len(p.uids),
        warm_start=start is not None,
        fit_seconds=round(time.perf_counter() - started, 3),
    )
    return model


def _cm_defaults(setup: _Setup, p: Packed, cls: np.ndarray, theta_bounds: tuple[float, float]) -> np.ndarray:
    """The shared stage's start [shape=(4 K,)]: alpha 1, both rates ln 4 over
    the class's mean duration (the dominance halves a half-phone away), offset 0."""
    K = len(setup.classes)
    durations = np.bincount(cls, weights=p.dur, minlength=K) / np.maximum(np.bincount(cls, minlength=K), 1)
    theta0 = np.clip(2.0 * math.log(2.0) / np.maximum(durations, 1e-3), *theta_bounds)
    return np.concatenate([np.zeros(K), np.log(theta0), np.log(theta0), np.zeros(K)])


def _cm_start(setup, p, cls, start, power, theta_bounds, lower, upper) -> tuple[np.ndarray, np.ndarray]:
    """Each channel's start [shape=(4 K, C)] from *start* (by class and
    channel name, clipped into the bounds) and where it has none [bool, same shape]."""
    K, C = len(setup.classes), len(p.channels)
    x0 = np.repeat(_cm_defaults(setup, p, cls, theta_bounds)[:, None], C, axis=1)
    missing = np.ones((4 * K, C), dtype=bool)
    if start is None:
        return x0, missing
    if not isinstance(start, CohenMassaro):
        raise TrainingError(f"start must be a fitted CohenMassaro, got {type(start).__name__}")
    if float(start.power) != float(power):
        raise TrainingError(
            f"start was fitted with power {start.power:g}, this fit uses {power:g}: pass power={start.power:g} "
            "or a start of the same power"
        )
    rows = {k: i for i, k in enumerate(start.classes)}
    cols = {c: i for i, c in enumerate(start.channels)}
    here = [a for a, k in enumerate(setup.classes) if k in rows]
    there = [b for b, c in enumerate(p.channels) if c in cols]
    pick = np.ix_([rows[setup.classes[a]] for a in here], [cols[p.channels[b]] for b in there])
    with np.errstate(divide="ignore", invalid="ignore"):
        parts = (np.log(start.alpha), np.log(start.theta_back), np.log(start.theta_fwd), np.asarray(start.offset))
    for part, values in enumerate(parts):
        values = np.asarray(values, np.float64)[pick]
        if not np.all(np.isfinite(values)):
            raise TrainingError("start has non-finite or non-positive dominances: pass a fitted CohenMassaro")
        x0[np.ix_([part * K + a for a in here], there)] = values
        missing[np.ix_([part * K + a for a in here], there)] = False
    return np.clip(x0, lower[:, None], upper[:, None]), missing


def _search(function, x0, bounds, limit, tolerance, minimize, bar) -> tuple[np.ndarray, int, int]:
    """Bounded L-BFGS-B from x0, stopped by DAM's relative-decrease rule:
    (x, iterations, evaluations)."""
    local: list[float] = []

    def callback(intermediate_result) -> None:  # the name makes scipy pass the OptimizeResult
        local.append(float(intermediate_result.fun))
        bar.update(1)
        if search_stalled(local, tolerance):
            raise StopIteration

    result = minimize(
        function, x0, jac=True, method="L-BFGS-B", bounds=bounds, callback=callback,
        options={"maxiter": limit, "ftol": 0.0, "gtol": 1e-10},
    )
    x = np.clip(result.x, [b[0] for b in bounds], [b[1] for b in bounds])
    return x, len(local), int(result.nfev)


# ---------------------------------------------------------------------------
# MMM


@dataclass(frozen=True, eq=False)
class MMM:
    """A fitted MMM trajectory model.

    means, precision : np.ndarray [shape=(K, C)], precision = 1 / variance
    smoothing : np.ndarray [shape=(C,)], lambda per channel
    order : int, 1 or 2, the difference operator W
    weighting : "none" or "duration" (D_ii = sqrt(0.1 s / phone duration))
    """

    channels: tuple[str, ...]
    classes: tuple[str, ...]
    fallbacks: Mapping[str, str]
    means: np.ndarray
    precision: np.ndarray
    smoothing: np.ndarray
    order: int = 2
    weighting: str = "none"
    info: dict = field(default_factory=dict)

    name = "mmm"

    def predict_packed(self, packed: Packed, table: np.ndarray) -> np.ndarray:
        _, pred, _, _ = train_mmm_loss(
            packed.frame_offsets, table[packed.frame_phoneme], _mmm_weights(packed, self.weighting),
            self.means, self.precision, smoothing=self.smoothing, order=self.order,
            targets=packed.targets, want_grad=False,
        )
        return pred

    def predict(self, utterance: Utterance) -> np.ndarray:
        """Control signals [shape=(T, C)] at the utterance's frame times."""
        return self.predict_packed(*_pack_like(self, [utterance]))


def _mmm_weights(packed: Packed, weighting: str) -> np.ndarray:
    if weighting == "none":
        return np.ones(packed.n_frames)
    if weighting == "duration":
        return np.sqrt(MMM_REFERENCE_DURATION / np.maximum(packed.frame_duration, 1e-3))
    raise TrainingError(f"MMM weighting must be 'none' or 'duration', got {weighting!r}")


def _class_statistics(targets: np.ndarray, labels: np.ndarray, K: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-class mean and variance (floored) of the labelled frames."""
    counts = np.bincount(labels, minlength=K).astype(np.float64)
    sums = np.zeros((K, targets.shape[1]))
    np.add.at(sums, labels, targets)
    overall_mean = targets.mean(axis=0)
    means = np.where(counts[:, None] > 0, sums / np.maximum(counts, 1)[:, None], overall_mean)
    squares = np.zeros_like(sums)
    np.add.at(squares, labels, (targets - means[labels]) ** 2)
    overall_var = targets.var(axis=0)
    variance = np.where(counts[:, None] > 1, squares / np.maximum(counts - 1, 1)[:, None], overall_var)
    floor = 1e-3 * overall_var + 1e-10
    return means, np.maximum(variance, floor)


def _mmm_refine(packed, labels, weights, means, precision, smoothing, order, iterations, tolerance=1e-5):
    """L-BFGS over (means, log precision) on the trajectory error of *packed*
    (at most *iterations*; stops early on DAM's relative-decrease rule)."""
    from scipy.optimize import minimize

    K, C = means.shape
    log0 = np.log(precision)
    x0 = np.concatenate([means.ravel(), log0.ravel()])
    bounds = [(None, None)] * (K * C) + list(zip((log0 - 6).ravel(), (log0 + 6).ravel()))

    def objective(z):
        m = z[: K * C].reshape(K, C)
        s = np.exp(z[K * C :]).reshape(K, C)
        loss, _, gm, gs = train_mmm_loss(
            packed.frame_offsets, labels, weights, m, s, smoothing=smoothing, order=order,
            targets=packed.targets,
        )
        return loss, np.concatenate([gm.ravel(), gs.ravel()])

    history: list[float] = []

    def callback(intermediate_result) -> None:  # the name makes scipy pass the OptimizeResult
        history.append(float(intermediate_result.fun))
        if search_stalled(history, tolerance):
            raise StopIteration

    result = minimize(
        objective, x0, jac=True, method="L-BFGS-B", bounds=bounds, callback=callback,
        options={"maxiter": iterations, "ftol": 0.0, "gtol": 1e-12},
    )
    return result.x[: K * C].reshape(K, C).copy(), np.exp(result.x[K * C :]).reshape(K, C).copy()


def fit_mmm(
    utterances: Sequence[Utterance],
    *,
    channels: str | Sequence[str] | None = "mouth",
    classes: Sequence[str] | None = None,
    fallbacks: Mapping[str, str] | None = None,
    min_frames: int = 25,
    orders: Sequence[int] = (1, 2),
    weightings: Sequence[str] = ("none", "duration"),
    smoothing_grid: Sequence[float] = tuple(10.0 ** np.arange(-1.0, 7.01, 0.5)),
    validation_fraction: float = 0.2,
    refine_iterations: int = 150,
    finalists: int = 3,
    progress: bool = False,
) -> MMM:
    """Fit MMM: Gaussians from the data, hyper-parameters on held-out
    utterances, then means and variances refined on the trajectory error.

    1. Split the utterances by a hash of their ids (:func:`validation_split`)
       into a fitting part and a validation part (``validation_fraction``).
    2. For every difference order and duration weighting, initialise the
       Gaussians from the fitting part and pick lambda per channel from
       ``smoothing_grid`` by validation error.
    3. Refine the best ``finalists`` of those on the fitting part
       (``refine_iterations`` of L-BFGS-B) and keep the one with the lowest
       validation error.
    4. Re-initialise on all utterances and refine with the chosen settings.

    Returns
    -------
    MMM
    """
    setup = _setup(utterances, channels, classes, fallbacks, min_frames)
    K = len(setup.classes)
    by_uid = {u.uid: u for u in utterances}
    fit_ids, val_ids = validation_split([u.uid for u in utterances], fraction=validation_fraction)
    fit_part = _setup([by_uid[u] for u in fit_ids], setup.packed.channels, setup.classes, setup.fallbacks, 1)
    val_part = _setup([by_uid[u] for u in val_ids], setup.packed.channels, setup.classes, setup.fallbacks, 1)
    grid = np.asarray(smoothing_grid, np.float64)
    configs = [(o, w) for o in orders for w in weightings]
    bar = _bar(len(configs) + finalists + 1, progress, "MMM")
    candidates = []
    try:
        means, variance = _class_statistics(fit_part.packed.targets, fit_part.frame_class, K)
        for order, weighting in configs:
            val_w = _mmm_weights(val_part.packed, weighting)
            errors = np.empty((grid.size, len(setup.packed.channels)))
            for g, lam in enumerate(grid):
                _, pred, _, _ = train_mmm_loss(
                    val_part.packed.frame_offsets, val_part.frame_class, val_w, means, 1.0 / variance,
                    smoothing=lam, order=order, targets=val_part.packed.targets, want_grad=False,
                )
                errors[g] = np.sum((pred - val_part.packed.targets) ** 2, axis=0)
            smoothing = grid[np.argmin(errors, axis=0)]
            candidates.append((float(errors.min(axis=0).sum()), order, weighting, smoothing))
            bar.update(1)
        candidates.sort(key=lambda c: c[0])
        scored = []
        for _, order, weighting, smoothing in candidates[:finalists]:
            m, s = _mmm_refine(
                fit_part.packed, fit_part.frame_class, _mmm_weights(fit_part.packed, weighting), means,
                1.0 / variance, smoothing, order, refine_iterations,
            )
            loss, _, _, _ = train_mmm_loss(
                val_part.packed.frame_offsets, val_part.frame_class, _mmm_weights(val_part.packed, weighting),
                m, s, smoothing=smoothing, order=order, targets=val_part.packed.targets, want_grad=False,
            )
            scored.append((loss, order, weighting, smoothing))
            bar.update(1)
        scored.sort(key=lambda c: c[0])
        _, order, weighting, smoothing = scored[0]
        p = setup.packed
        means, variance = _class_statistics(p.targets, setup.frame_class, K)
        m, s = _mmm_refine(
            p, setup.frame_class, _mmm_weights(p, weighting), means, 1.0 / variance, smoothing, order,
            refine_iterations,
        )
        bar.update(1)
    finally:
        bar.close()
    model = MMM(p.channels, setup.classes, setup.fallbacks, m, s, np.asarray(smoothing, np.float64), int(order), weighting)
    train = model.predict_packed(p, setup.table)
    n_val = val_part.packed.targets.size
    model.info.update(
        order=int(order),
        weighting=weighting,
        validation_rmse_before_refining=float(math.sqrt(candidates[0][0] / n_val)),
        validation_rmse_refined=float(math.sqrt(scored[0][0] / n_val)),
        train_rmse=float(np.sqrt(np.mean((train - p.targets) ** 2))),
        n_utterances=len(p.uids),
        n_validation=len(val_ids),
    )
    return model


# ---------------------------------------------------------------------------
# Floors


@dataclass(frozen=True, eq=False)
class StaticPoses:
    """Each class's mean pose [shape=(K, C)] held over its phone (no coarticulation)."""

    channels: tuple[str, ...]
    classes: tuple[str, ...]
    fallbacks: Mapping[str, str]
    poses: np.ndarray

    name = "static"

    def predict(self, utterance: Utterance) -> np.ndarray:
        packed, table = _pack_like(self, [utterance])
        return self.poses[table[packed.frame_phoneme]]


@dataclass(frozen=True, eq=False)
class MeanPose:
    """The training mean pose [shape=(C,)], at every frame."""

    channels: tuple[str, ...]
    pose: np.ndarray

    name = "mean_pose"

    def predict(self, utterance: Utterance) -> np.ndarray:
        return np.repeat(self.pose[None, :], len(utterance.times), axis=0)


def fit_static(
    utterances: Sequence[Utterance],
    *,
    channels: str | Sequence[str] | None = "mouth",
    classes: Sequence[str] | None = None,
    fallbacks: Mapping[str, str] | None = None,
    min_frames: int = 25,
) -> StaticPoses:
    """Mean pose of the frames of each class."""
    setup = _setup(utterances, channels, classes, fallbacks, min_frames)
    means, _ = _class_statistics(setup.packed.targets, setup.frame_class, len(setup.classes))
    return StaticPoses(setup.packed.channels, setup.classes, setup.fallbacks, means)


def fit_mean_pose(utterances: Sequence[Utterance], *, channels: str | Sequence[str] | None = "mouth") -> MeanPose:
    """Mean pose over every frame."""
    setup = _setup(utterances, channels, None, None, 1)
    return MeanPose(setup.packed.channels, setup.packed.targets.mean(axis=0))


class _NoBar:
    def update(self, n: int = 1) -> None:
        pass

    def close(self) -> None:
        pass


def _bar(total: int, enabled: bool, desc: str) -> Any:
    if not enabled:
        return _NoBar()
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, file=sys.stderr, leave=False)


# ---------------------------------------------------------------------------
# Saving fitted baselines (Cohen-Massaro takes minutes to fit on GRID, so
# `dam-live eval --baselines FILE` and `dam-live preview --compare` reuse them)

#: Version of the baselines file layout.
BASELINES_FORMAT = 1

_ARRAYS = {
    "cohen_massaro": ("alpha", "theta_back", "theta_fwd", "offset", "target"),
    "mmm": ("means", "precision", "smoothing"),
    "static": ("poses",),
    "mean_pose": ("pose",),
}
_TYPES = {"cohen_massaro": CohenMassaro, "mmm": MMM, "static": StaticPoses, "mean_pose": MeanPose}


def save_baselines(path: Any, baselines: Mapping[str, Any], *, train_uids: Sequence[str]) -> None:
    """Write fitted baselines (any of cohen_massaro, mmm, static, mean_pose)
    to one ``.npz`` file, with the training utterance ids they were fitted on."""
    arrays: dict[str, np.ndarray] = {}
    header: dict[str, Any] = {"format": BASELINES_FORMAT, "train_uids": sorted(train_uids), "models": {}}
    for name, model in baselines.items():
        if name not in _ARRAYS:
            raise TrainingError(f"cannot save baseline {name!r}: known are {', '.join(_ARRAYS)}")
        entry: dict[str, Any] = {"channels": list(model.channels)}
        for attribute in ("classes", "fallbacks", "power", "order", "weighting", "info"):
            if hasattr(model, attribute):
                value = getattr(model, attribute)
                entry[attribute] = list(value) if attribute == "classes" else (
                    dict(value) if isinstance(value, Mapping) else value
                )
        header["models"][name] = entry
        for field_name in _ARRAYS[name]:
            arrays[f"{name}.{field_name}"] = np.asarray(getattr(model, field_name), np.float64)
    arrays["header"] = np.frombuffer(json.dumps(header).encode("utf-8"), dtype=np.uint8)
    with open(path, "wb") as handle:
        np.savez(handle, **arrays)


def load_baselines(path: Any) -> tuple[dict[str, Any], list[str]]:
    """Read a file of :func:`save_baselines`: (baselines by name, training uids).

    Raises
    ------
    TrainingError
        The file is missing, not a baselines file, or of another format.
    """
    try:
        with np.load(path, allow_pickle=False) as data:
            header = json.loads(bytes(data["header"]).decode("utf-8"))
            arrays = {key: np.array(data[key]) for key in data.files if key != "header"}
    except FileNotFoundError:
        raise TrainingError(f"{path}: no such baselines file") from None
    except (OSError, KeyError, ValueError, zipfile.BadZipFile) as exc:
        raise TrainingError(f"{path}: not a dam_live baselines file ({exc})") from None
    if not isinstance(header, dict) or header.get("format") != BASELINES_FORMAT:
        raise TrainingError(f"{path}: baselines file format {header.get('format')!r}, expected {BASELINES_FORMAT}")
    models: dict[str, Any] = {}
    for name, entry in header["models"].items():
        if name not in _TYPES:
            raise TrainingError(f"{path}: unknown baseline {name!r}")
        kwargs: dict[str, Any] = {"channels": tuple(entry["channels"])}
        for attribute in ("classes", "fallbacks", "power", "order", "weighting", "info"):
            if attribute in entry:
                kwargs[attribute] = tuple(entry[attribute]) if attribute == "classes" else entry[attribute]
        for field_name in _ARRAYS[name]:
            key = f"{name}.{field_name}"
            if key not in arrays:
                raise TrainingError(f"{path}: {name} lacks its {field_name!r} array")
            kwargs[field_name] = arrays[key]
        models[name] = _TYPES[name](**kwargs)
    return models, list(header["train_uids"])
