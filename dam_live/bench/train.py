"""How fast DAM trains, and its Cohen-Massaro baseline: the figures ``dam-live bench --train`` prints."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from ..errors import ConfigError

__all__ = ["default_data_path", "measure_training_speed"]

#: Cohen-Massaro's search limits under ``quick`` (its full fit takes minutes).
QUICK_COHEN_MASSARO = {"max_shared_iterations": 5, "max_iterations": 10}


def default_data_path() -> Path:
    """``../shared/data/grid-s1`` beside the repository (where the shared GRID data lives)."""
    return Path(__file__).resolve().parents[2].parent / "shared" / "data" / "grid-s1"


def measure_training_speed(
    *,
    data: str | Path | None = None,
    quick: bool = False,
    channels: str = "mouth",
    recipe: str = "default_model",
    cohen_massaro: bool = True,
    **settings: Any,
) -> dict[str, Any]:
    """Time loading a data set and fitting DAM on all of it, then Cohen-Massaro.

    Parameters
    ----------
    data : path, optional
        Data folder; default :func:`default_data_path`.
    quick : bool, default False
        Use the first 100 utterances only.
    channels : str, default "mouth"
    recipe : {"default_model", "cli"}
        The settings: those the embedded default model was trained with, or
        the defaults of ``dam-live train`` (:data:`~dam_live.train.fit.FIT_DEFAULTS`).
        When the default model was started from a fitted Cohen-Massaro, its
        recipe here fits that start first (timed as ``start_seconds``) and
        runs the search for as many iterations as the model's validation
        chose (``max_iterations``); with context animemes (``dam-live train
        --context``) it fits them after, with the pull the model's validation
        chose (``context_seconds``); ``recipe_seconds`` is start plus fit
        plus context.
    cohen_massaro : bool, default True
        Also fit Cohen-Massaro (:func:`dam_live.train.baselines.fit_cohen_massaro`,
        as ``dam-live eval`` does) on the same utterances, channels and
        classes as DAM, in the same run; under ``quick`` with the search
        limits of :data:`QUICK_COHEN_MASSARO`.
    **settings
        Passed to :func:`dam_live.train.fit.fit_dam`, over the recipe's.

    Returns
    -------
    dict
        ``{"skipped": reason}`` when the data is absent; else ``data``,
        ``utterances``, ``frames``, ``channels``, ``classes``, ``rounds``,
        ``load_seconds``, ``warm_up_seconds`` (numba cache load / compile,
        on three utterances), ``fit_seconds``, ``total_seconds`` (load +
        fit), ``frames_per_second`` (training frames over fit time),
        ``train_rmse``, ``threads`` (numba threads) and ``settings`` (the
        settings that differ from :data:`dam_live.train.fit.FIT_DEFAULTS`);
        with *cohen_massaro*, beside ``fit_seconds``:
        ``cohen_massaro_fit_seconds``, ``cohen_massaro_iterations``,
        ``cohen_massaro_train_rmse``, ``cohen_massaro_workers`` (threads),
        ``cohen_massaro_settings`` (the limits used, {} for the defaults) and
        ``cohen_massaro_warm_up_seconds``.
    """
    path = Path(data) if data is not None else default_data_path()
    if not path.exists():
        return {"skipped": f"no training data at {path}"}
    import numba

    from ..io.dataset import load_dataset
    from ..model import load_default_model
    from ..train.fit import FIT_DEFAULTS, fit_dam, fit_settings

    if recipe not in ("default_model", "cli"):
        raise ConfigError(f"recipe must be 'default_model' or 'cli', got {recipe!r}")
    default = load_default_model()
    chosen = fit_settings(default) if recipe == "default_model" else dict(FIT_DEFAULTS)
    training = default.metadata.get("training", {}) if recipe == "default_model" else {}
    from_cm = training.get("start") == "cohen_massaro"
    if from_cm and isinstance(training.get("validation"), dict) and training["validation"].get("best_iteration"):
        chosen["max_iterations"] = int(training["validation"]["best_iteration"])
    chosen.update(settings)

    started = time.perf_counter()
    utterances, _ = load_dataset(path, limit=100 if quick else None)
    loaded = time.perf_counter() - started
    warm = time.perf_counter()
    fit_dam(utterances[:3], channels=channels, max_rounds=1, dominance_iterations=1, min_frames=1)
    warm_up = time.perf_counter() - warm
    start, start_seconds = None, 0.0
    if from_cm:
        start_limits = dict(training.get("start_search") or {})
        start, start_seconds = _cohen_massaro_start(utterances, channels, chosen, quick, start_limits)
    result = fit_dam(utterances, channels=channels, start=start, **chosen)
    info = result.info
    context = training.get("context") if isinstance(training.get("context"), dict) else None
    context_seconds = 0.0
    if context:  # the recipe's context animemes, with the pull its validation chose
        from ..train.context import fit_context

        fitted = fit_context(result.model, utterances, groups=context["groups"], pulls=(float(context["pull"]),))
        context_seconds = fitted.seconds
    figures = {
        "data": str(path),
        "utterances": info["n_utterances"],
        "frames": info["n_frames"],
        "channels": result.model.n_channels,
        "classes": result.model.n_classes,
        "rounds": result.rounds,
        "load_seconds": round(loaded, 3),
        "warm_up_seconds": round(warm_up, 3),
        "fit_seconds": round(result.seconds, 3),
    }
    if from_cm:
        figures["start_seconds"] = round(start_seconds, 3)
        figures["recipe_seconds"] = round(start_seconds + result.seconds + context_seconds, 3)
    if context:
        figures["context_seconds"] = round(context_seconds, 3)
    if cohen_massaro:
        figures.update(_time_cohen_massaro(utterances, result.model, quick))
    figures.update({
        "total_seconds": round(loaded + result.seconds, 3),
        "frames_per_second": round(info["n_frames"] / result.seconds, 1),
        "train_rmse": round(result.train_rmse, 6),
        "threads": numba.get_num_threads(),
        "recipe": recipe,
        "settings": {k: v for k, v in chosen.items() if FIT_DEFAULTS.get(k) != v},
    })
    return figures


def _cohen_massaro_start(utterances, channels, settings, quick: bool, limits: dict) -> tuple[Any, float]:
    """The Cohen-Massaro a recipe starts from, fitted as ``dam-live train --start cohen-massaro`` fits it
    (DAM's channels and classes, by the same rule, with the recipe's search *limits*), and its seconds."""
    from ..train.baselines import fit_cohen_massaro

    limits = dict(QUICK_COHEN_MASSARO) if quick else limits
    started = time.perf_counter()
    cm = fit_cohen_massaro(utterances, channels=channels, min_frames=settings["min_frames"], **limits)
    return cm, time.perf_counter() - started


def _time_cohen_massaro(utterances, model, quick: bool) -> dict[str, Any]:
    """Fit Cohen-Massaro on DAM's utterances, channels and classes; its figures."""
    import os

    from ..model import LEAD_SILENCE
    from ..train.baselines import fit_cohen_massaro

    classes = tuple(k for k in model.classes if k != LEAD_SILENCE)  # a class by context, not a phoneme's
    common = {"channels": tuple(model.channels), "classes": classes, "fallbacks": dict(model.fallbacks)}
    limits = dict(QUICK_COHEN_MASSARO) if quick else {}
    warm = time.perf_counter()  # numba cache load / compile of its kernels, on three utterances
    fit_cohen_massaro(utterances[:3], max_shared_iterations=1, max_iterations=1, **common)
    warm_up = time.perf_counter() - warm
    started = time.perf_counter()
    fitted = fit_cohen_massaro(utterances, **common, **limits)
    seconds = time.perf_counter() - started
    return {
        "cohen_massaro_fit_seconds": round(seconds, 3),
        "cohen_massaro_iterations": fitted.info["iterations"],
        "cohen_massaro_train_rmse": round(fitted.info["train_rmse"], 6),
        "cohen_massaro_workers": os.cpu_count() or 1,
        "cohen_massaro_settings": limits,
        "cohen_massaro_warm_up_seconds": round(warm_up, 3),
    }
