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
import sys
import zipfile
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

from ..errors import TrainingError
from ..io.capture import Utterance
from ..kernels.baselines import train_cm_loss, train_cm_projected, train_mmm_loss
from ..model import default_fallbacks
from .channels import resolve_channels
from .fit import Packed, choose_classes, class_table, common_channels, pack_utterances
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
#: Iterations over which the relative decrease must stay below the tolerance (as DAM's fit).
_PATIENCE = 3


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
    progress: bool = False,
) -> CohenMassaro:
    """Fit Cohen-Massaro by the alternation of models.md, inner step exact.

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
        channel's own search (the channels are independent).
    tolerance : float, default 1e-5, stop when an iteration lowers the error
        by less than this fraction (DAM's rule).

    Returns
    -------
    CohenMassaro
    """
    from scipy.optimize import minimize

    setup = _setup(utterances, channels, classes, fallbacks, min_frames)
    p = setup.packed
    cls = setup.instance_class
    K, C = len(setup.classes), len(p.channels)
    durations = np.bincount(cls, weights=p.dur, minlength=K) / np.maximum(np.bincount(cls, minlength=K), 1)
    theta0 = np.clip(2.0 * math.log(2.0) / np.maximum(durations, 1e-3), *theta_bounds)
    # Stage 1 shares each class's dominance across channels (4 K numbers); stage 2
    # frees them per channel from there, one channel at a time.
    start = np.concatenate([np.zeros(K), np.log(theta0), np.log(theta0), np.zeros(K)])
    shared_bounds = (
        [tuple(np.log(alpha_bounds))] * K + [tuple(np.log(theta_bounds))] * (2 * K) + [tuple(offset_bounds)] * K
    )

    def unpack(z: np.ndarray):
        parts = z.reshape(4, K, C)
        return np.exp(parts[0]), np.exp(parts[1]), np.exp(parts[2]), np.ascontiguousarray(parts[3])

    def broadcast(z: np.ndarray) -> np.ndarray:
        return np.repeat(z.reshape(4, K, 1), C, axis=2).ravel()

    history: list[float] = []
    bar = _bar(max_shared_iterations + C * max_iterations, progress, "Cohen-Massaro")

    def projected(z: np.ndarray):
        alpha, tb, tf, off = unpack(z)
        return train_cm_projected(
            p.times, p.frame_offsets, cls, p.centre, p.instance_offsets, alpha, tb, tf, off,
            power=power, ridge=ridge, targets=p.targets,
        )

    def objective(z: np.ndarray):
        loss, _, _, ga, gb, gf, go = projected(z)
        return loss, np.concatenate([ga.ravel(), gb.ravel(), gf.ravel(), go.ravel()])

    def shared_objective(z: np.ndarray):
        loss, gradient = objective(broadcast(z))
        return loss, gradient.reshape(4, K, C).sum(axis=2).ravel()

    def search(function, x0, search_bounds, limit):
        local: list[float] = []

        def callback(intermediate_result) -> None:  # the name makes scipy pass the OptimizeResult
            local.append(float(intermediate_result.fun))
            history.append(local[-1])
            bar.update(1)
            if len(local) > _PATIENCE and local[-1 - _PATIENCE] - local[-1] <= (
                _PATIENCE * tolerance * local[-1 - _PATIENCE]
            ):
                raise StopIteration

        result = minimize(
            function, x0, jac=True, method="L-BFGS-B", bounds=search_bounds, callback=callback,
            options={"maxiter": limit, "ftol": 0.0, "gtol": 1e-10},
        )
        return np.clip(result.x, [b[0] for b in search_bounds], [b[1] for b in search_bounds])

    def channel_objective(c: int, base: np.ndarray):
        # Channels are independent: search each one's 4 K numbers alone.
        def function(zc: np.ndarray):
            z = base.copy()
            z[:, :, c] = zc.reshape(4, K)
            alpha, tb, tf, off = unpack(z.ravel())
            loss, _, _, ga, gb, gf, go = train_cm_projected(
                p.times, p.frame_offsets, cls, p.centre, p.instance_offsets, alpha, tb, tf, off,
                power=power, ridge=ridge, targets=p.targets, channel=c,
            )
            return loss, np.stack([ga[:, c], gb[:, c], gf[:, c], go[:, c]]).ravel()

        return function

    try:
        shared = search(shared_objective, start, shared_bounds, max_shared_iterations)
        x = broadcast(shared).reshape(4, K, C)
        for c in range(C):
            x[:, :, c] = search(channel_objective(c, x), x[:, :, c].ravel(), shared_bounds, max_iterations).reshape(4, K)
        x = x.ravel()
    finally:
        bar.close()
    alpha, tb, tf, off = unpack(x)
    target = projected(x)[2]
    model = CohenMassaro(
        p.channels, setup.classes, setup.fallbacks, alpha, tb, tf, off, target, float(power),
    )
    train = model.predict_packed(p, setup.table)
    model.info.update(
        iterations=len(history),
        train_rmse=float(np.sqrt(np.mean((train - p.targets) ** 2))),
        n_utterances=len(p.uids),
    )
    return model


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
        if len(history) > _PATIENCE and history[-1 - _PATIENCE] - history[-1] <= (
            _PATIENCE * tolerance * history[-1 - _PATIENCE]
        ):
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
