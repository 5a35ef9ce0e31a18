"""Held-out evaluation of DAM against the paper's baselines.

The score is the root mean square error per frame and channel (signals in
[0, 1]) on held-out utterances, over the model's channels that the test
data has, for:

``dam``
    the DAM model, offline (:func:`dam_live.synth.synthesize`);
``dam_stream``
    the same model through :class:`dam_live.stream.StreamingEvaluator` as a
    live source would drive it: each phoneme is pushed when the frame clock
    reaches its start minus :data:`DEFAULT_LOOKAHEAD` seconds, and every
    frame is asked for at its own time, so coarticulation with phonemes not
    yet known is lost;
``cohen_massaro``, ``mmm``, ``static``, ``mean_pose``
    the baselines and floors of :mod:`dam_live.train.baselines`, fitted on
    the training utterances only.

The test utterances are those of the hash split of :mod:`dam_live.train.split`
(:func:`~dam_live.train.split.split_uids`); hyper-parameters are chosen on
its validation split inside the training part, never on the test part.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from ..errors import TrainingError
from ..io.capture import Utterance
from ..model import DamModel
from ..stream import StreamingEvaluator
from ..synth import synthesize
from .baselines import fit_cohen_massaro, fit_mean_pose, fit_mmm, fit_static, load_baselines, save_baselines
from .channels import MAIN_CHANNELS
from .fit import choose_classes, common_channels, fit_dam, fit_settings, pack_utterances
from .split import DEFAULT_TEST_FRACTION, SPLIT_SALT, split_utterances

__all__ = [
    "DEFAULT_LOOKAHEAD",
    "PAPER_RATIOS",
    "MODEL_ORDER",
    "recorded_training_uids",
    "predict_offline",
    "predict_streaming",
    "score_predictions",
    "offline_rmse",
    "fit_baselines",
    "evaluate",
    "format_report",
    "card_tables",
    "write_card_tables",
    "plot_utterance",
]

#: Seconds before its start that a phoneme reaches the streaming evaluator
#: in the ``dam_stream`` score: what a live aligner or TTS engine that emits
#: phonemes 100 ms ahead of the audio would give.
DEFAULT_LOOKAHEAD = 0.1
#: The lookaheads the streaming DAM is also scored at (``dam_stream_at``).
STREAM_LOOKAHEADS = (0.1, 0.2, 0.3)
#: The seed paper's ratios (Figure 3: DAM 0.0524, Cohen-Massaro 0.0858, MMM 0.0793).
PAPER_RATIOS = {"dam/cohen_massaro": 0.61, "dam/mmm": 0.66}
#: Report order of the scored models.
MODEL_ORDER = ("dam", "dam_stream", "cohen_massaro", "mmm", "static", "mean_pose")

_LABELS = {
    "dam": "DAM (offline)",
    "dam_stream": "DAM (streaming)",
    "cohen_massaro": "Cohen-Massaro",
    "mmm": "MMM",
    "static": "static poses",
    "mean_pose": "mean pose",
}


def _columns(model_channels: Sequence[str], channels: Sequence[str]) -> list[int]:
    index = {c: i for i, c in enumerate(model_channels)}
    return [index[c] for c in channels]


def predict_offline(model: DamModel, utterance: Utterance, channels: Sequence[str]) -> np.ndarray:
    """DAM frames [shape=(T, len(channels))] at the utterance's frame times."""
    frames = synthesize(model, utterance.events, utterance.times, strict=False)
    return frames[:, _columns(model.channels, channels)]


def predict_streaming(
    model: DamModel, utterance: Utterance, channels: Sequence[str], *, lookahead: float = DEFAULT_LOOKAHEAD
) -> np.ndarray:
    """DAM frames through the streaming evaluator, driven as a live source.

    Each event is pushed once the frame clock reaches ``start - lookahead``;
    each frame is asked for at its own time, after the pushes due by then.
    """
    evaluator = StreamingEvaluator(model, strict=False)
    events = utterance.events
    out = np.empty((len(utterance.times), model.n_channels))
    k = 0
    for i, t in enumerate(np.asarray(utterance.times, np.float64)):
        while k < len(events) and events[k].start - lookahead <= t:
            evaluator.push(events[k])
            k += 1
        out[i] = evaluator.frame(float(t))
    return out[:, _columns(model.channels, channels)]


def _pearson(a: np.ndarray, b: np.ndarray) -> float | None:
    a, b = a - a.mean(), b - b.mean()
    denominator = math.sqrt(float(np.sum(a * a)) * float(np.sum(b * b)))
    return None if denominator == 0.0 else float(np.sum(a * b) / denominator)


def score_predictions(
    predictions: Sequence[np.ndarray], targets: Sequence[np.ndarray], channels: Sequence[str]
) -> dict[str, Any]:
    """RMSE per frame and channel, and per main channel RMSE and correlation.

    Parameters
    ----------
    predictions, targets : sequences of np.ndarray [shape=(T_u, C)], per utterance
    channels : the C channel names

    Returns
    -------
    dict
        ``{"rmse": float, "per_channel": {name: {"rmse": float, "corr": float | None}}}``;
        a main channel given as a Left/Right pair (MouthSmile) is scored on
        the average of the two, and main channels the data lacks are left out.
    """
    prediction = np.concatenate([np.asarray(p, np.float64) for p in predictions])
    target = np.concatenate([np.asarray(t, np.float64) for t in targets])
    if prediction.shape != target.shape:
        raise TrainingError(f"prediction shape {prediction.shape} does not match the data's {target.shape}")
    result: dict[str, Any] = {"rmse": float(np.sqrt(np.mean((prediction - target) ** 2)))}
    per_channel = {}
    index = {c: i for i, c in enumerate(channels)}
    for name, members in MAIN_CHANNELS.items():
        if not all(m in index for m in members):
            continue
        columns = [index[m] for m in members]
        p, t = prediction[:, columns].mean(axis=1), target[:, columns].mean(axis=1)
        per_channel[name] = {"rmse": float(np.sqrt(np.mean((p - t) ** 2))), "corr": _pearson(p, t)}
    result["per_channel"] = per_channel
    return result


def offline_rmse(model: DamModel, utterances: Sequence[Utterance]) -> float:
    """RMSE per frame and channel of *model*'s offline synthesis on *utterances*
    (on the model's channels; :func:`score_predictions`), rounded to 7 digits."""
    channels = list(model.channels)
    predictions = [predict_offline(model, u, channels) for u in utterances]
    targets = [u.select(channels).values for u in utterances]
    return round(score_predictions(predictions, targets, channels)["rmse"], 7)


def fit_baselines(
    train: Sequence[Utterance],
    channels: Sequence[str],
    *,
    min_frames: int = 25,
    progress: bool = False,
    power: float = 1.0,
) -> dict[str, Any]:
    """Fit Cohen-Massaro, MMM and the two floors on *train* (DAM's class rule)."""
    classes, fallbacks, _ = choose_classes(pack_utterances(train, channels), min_frames=min_frames)
    common = dict(channels=tuple(channels), classes=classes, fallbacks=fallbacks)
    return {
        "cohen_massaro": fit_cohen_massaro(train, power=power, progress=progress, **common),
        "mmm": fit_mmm(train, progress=progress, **common),
        "static": fit_static(train, **common),
        "mean_pose": fit_mean_pose(train, channels=tuple(channels)),
    }


def _reuse_baselines(path: Any, train: Sequence[Utterance], channels: Sequence[str], say) -> dict[str, Any] | None:
    """The baselines saved at *path* if they fit this evaluation, else None."""
    if path is None or not os.path.exists(path):
        return None
    saved, uids = load_baselines(path)
    if set(uids) != {u.uid for u in train}:
        say(f"{path} was fitted on other training utterances: fitting again")
        return None
    if set(saved) != {"cohen_massaro", "mmm", "static", "mean_pose"} or any(
        tuple(m.channels) != tuple(channels) for m in saved.values()
    ):
        say(f"{path} holds other baselines or channels: fitting again")
        return None
    say(f"reusing the baselines fitted on these {len(uids)} training utterances from {path}")
    return saved


def _check_disjoint(train: Sequence[Utterance], test: Sequence[Utterance]) -> None:
    overlap = sorted({u.uid for u in train} & {u.uid for u in test})
    if overlap:
        raise TrainingError(
            f"{len(overlap)} utterance(s) are both training and test data "
            f"({', '.join(overlap[:5])}{', ...' if len(overlap) > 5 else ''}): the test set must be held out"
        )


def recorded_training_uids(model: DamModel) -> set[str] | None:
    """The utterance ids *model*'s metadata lists as its training data (the
    utterances it was fitted on and those its fit was validated on), or
    None when it lists none (a hand-set model)."""
    training = model.metadata.get("training") if isinstance(model.metadata, Mapping) else None
    uids = training.get("utterances") if isinstance(training, Mapping) else None
    if not isinstance(uids, (list, tuple)):
        return None
    held = training.get("validation_utterances") or ()
    return {str(u) for u in uids} | {str(u) for u in held}


def evaluate(
    train: Sequence[Utterance],
    test: Sequence[Utterance] | None = None,
    *,
    model: DamModel,
    test_fraction: float = DEFAULT_TEST_FRACTION,
    refit: bool | None = None,
    lookahead: float = DEFAULT_LOOKAHEAD,
    stream_lookaheads: Sequence[float] = STREAM_LOOKAHEADS,
    progress: bool = False,
    log: Callable[[str], None] | None = None,
    baselines_file: Any = None,
) -> dict[str, Any]:
    """Score DAM, streaming DAM, the baselines and the floors on held-out utterances.

    Parameters
    ----------
    train : sequence of Utterance
        Training utterances (the baselines are fitted on them).
    test : sequence of Utterance, optional
        Test utterances; must share no id with *train*, nor with the
        utterances *model* records as its training data. Default: *train*
        is split by :func:`split_uids` (``test_fraction``).
    model : DamModel
        The DAM model to score.
    refit : bool, optional
        Re-fit DAM on the training utterances with the model's settings
        (:func:`dam_live.train.fit.fit_settings`). Default: when *test* is
        None, re-fit unless the model's metadata lists exactly the split's
        training utterances as its training data; with *test*, score *model*.
    lookahead : float, default DEFAULT_LOOKAHEAD
        Seconds ahead a phoneme reaches the streaming evaluator (the
        ``dam_stream`` row: the live lookahead of ``serve`` and ``say``).
    stream_lookaheads : sequence of float, default (0.1, 0.2, 0.3)
        The streaming DAM is also scored at each of these
        (``dam_stream_at``: lookahead -> RMSE).
    progress : bool
        tqdm progress bars on stderr.
    log : callable, optional
        Receives one line per step (for a CLI's stderr).
    baselines_file : path, optional
        Reuse the baselines saved there when they were fitted on exactly
        these training utterances and channels; otherwise fit them and save
        them there (:func:`dam_live.train.baselines.save_baselines`).

    Returns
    -------
    dict
        One key per model of :data:`MODEL_ORDER` (each as
        :func:`score_predictions` returns, plus ``"ratio_to_dam"``), and
        ``"ratios"``, ``"channels"``, ``"n_train_utterances"``,
        ``"n_test_utterances"``, ``"lookahead"``, ``"split"``, ``"dam_model"``.

    Raises
    ------
    TrainingError
        Overlapping train and test data, no shared channels, too few utterances.
    """
    say = log or (lambda line: None)
    split = None
    recorded = recorded_training_uids(model)
    if test is None:
        train, test = split_utterances(train, test_fraction=test_fraction)
        split = {"rule": f"sha256('{SPLIT_SALT}:' + uid) < {test_fraction:g}", "test_fraction": test_fraction}
        if refit is None:
            # A model trained on exactly this split's training part needs no re-fit.
            refit = recorded != {u.uid for u in train}
    else:
        refit = False if refit is None else refit
    train, test = list(train), list(test)
    _check_disjoint(train, test)
    test_ids = {u.uid for u in test}

    available = set(common_channels(train)) & set(common_channels(test))
    channels = tuple(c for c in model.channels if c in available)
    if not channels:
        raise TrainingError(
            f"the data has none of the model's channels ({', '.join(model.channels[:6])}, ...)"
        )
    settings = fit_settings(model)
    if refit:
        say(f"fitting DAM on {len(train)} training utterances ({len(channels)} channels)")
        dam = fit_dam(train, channels=list(channels), progress=progress, **settings).model
        if model.context_groups is not None:  # the model's context animemes, with the pull it used
            from .context import DEFAULT_PULLS, fit_context

            record = model.metadata.get("training", {}).get("context", {})
            pull = record.get("pull") if isinstance(record, Mapping) else None
            dam = fit_context(dam, train, groups=model.context_groups,
                              pulls=(float(pull),) if pull else DEFAULT_PULLS).model
        dam = dam.replace(max_speed=model.max_speed)
        source = "re-fitted on the training utterances with the given model's settings"
    else:
        if recorded is not None and recorded & test_ids:
            raise TrainingError(
                f"the model was trained on {len(recorded & test_ids)} of the test utterances: "
                f"score it on held-out data (or let eval re-fit it)"
            )
        dam = model
        if recorded is not None and split is not None and recorded == {u.uid for u in train}:
            source = "the given model (trained on exactly the training part of this split)"
        elif recorded is not None:
            source = "the given model (trained on none of the test utterances)"
        else:
            source = "the given model"

    baselines = _reuse_baselines(baselines_file, train, channels, say)
    if baselines is None:
        say(f"fitting the baselines on {len(train)} training utterances")
        baselines = fit_baselines(train, channels, min_frames=int(settings["min_frames"]), progress=progress)
        if baselines_file is not None:
            save_baselines(baselines_file, baselines, train_uids=[u.uid for u in train])
            say(f"saved the fitted baselines to {baselines_file}")

    say(f"scoring on {len(test)} test utterances")
    targets = [u.select(channels).values for u in test]
    predictors: dict[str, Callable[[Utterance], np.ndarray]] = {
        "dam": lambda u: predict_offline(dam, u, channels),
        "dam_stream": lambda u: predict_streaming(dam, u, channels, lookahead=lookahead),
    }
    for name, baseline in baselines.items():
        predictors[name] = (lambda b: (lambda u: b.predict(u.select(b.channels))))(baseline)
    report: dict[str, Any] = {}
    for name in MODEL_ORDER:
        report[name] = score_predictions([predictors[name](u) for u in test], targets, channels)
    for name in MODEL_ORDER:
        report[name]["ratio_to_dam"] = report["dam"]["rmse"] / report[name]["rmse"] if report[name]["rmse"] else None
    report["dam_stream_at"] = {
        f"{L:g}": score_predictions(
            [predict_streaming(dam, u, channels, lookahead=float(L)) for u in test], targets, channels
        )["rmse"]
        for L in stream_lookaheads
    }
    report["ratios"] = {
        "dam/cohen_massaro": report["dam"]["rmse"] / report["cohen_massaro"]["rmse"],
        "dam/mmm": report["dam"]["rmse"] / report["mmm"]["rmse"],
        "dam_stream/cohen_massaro": report["dam_stream"]["rmse"] / report["cohen_massaro"]["rmse"],
        "dam_stream/mmm": report["dam_stream"]["rmse"] / report["mmm"]["rmse"],
        "paper": dict(PAPER_RATIOS),
    }
    report["channels"] = list(channels)
    report["n_train_utterances"] = len(train)
    report["n_test_utterances"] = len(test)
    report["n_test_frames"] = int(sum(len(u.times) for u in test))
    report["lookahead"] = lookahead
    report["split"] = split
    report["dam_model"] = {
        "source": source,
        "order": dam.order,
        "output_form": dam.output_form,
        "per_channel_spans": dam.per_channel_sigma,
        "separate_spans": dam.sigma_after is not None,
        "lead": dam.lead,
        "anticipation_limit": dam.anticipation_limit,
        "carryover_limit": dam.carryover_limit,
        "anticipation": dam.anticipation(),
    }
    report["baselines"] = {
        "cohen_massaro": {"power": baselines["cohen_massaro"].power, **baselines["cohen_massaro"].info},
        "mmm": dict(baselines["mmm"].info),
    }
    report["test_uids"] = sorted(test_ids)
    # Kept for plotting; not part of the JSON.
    report["_models"] = {"dam": dam, **baselines}
    report["_test"] = test
    return report


def public_report(report: Mapping[str, Any]) -> dict[str, Any]:
    """The report without its private (non-JSON) entries."""
    return {k: v for k, v in report.items() if not k.startswith("_")}


def format_report(report: Mapping[str, Any]) -> str:
    """A readable table of a report from :func:`evaluate`."""
    lines = [
        f"held-out evaluation: {report['n_test_utterances']} test utterances "
        f"({report['n_test_frames']} frames), {report['n_train_utterances']} training utterances, "
        f"{len(report['channels'])} channels",
        "",
        f"{'model':<18}{'RMSE':>9}{'DAM / model':>13}",
    ]
    for name in MODEL_ORDER:
        entry = report[name]
        ratio = entry.get("ratio_to_dam")
        lines.append(f"{_LABELS[name]:<18}{entry['rmse']:>9.4f}{'' if ratio is None else f'{ratio:>13.2f}'}")
    r = report["ratios"]
    lines += [
        "",
        f"DAM / Cohen-Massaro = {r['dam/cohen_massaro']:.2f}   (paper {PAPER_RATIOS['dam/cohen_massaro']:.2f})",
        f"DAM / MMM           = {r['dam/mmm']:.2f}   (paper {PAPER_RATIOS['dam/mmm']:.2f})",
        f"streaming DAM (lookahead {report['lookahead']:g} s) / Cohen-Massaro = {r['dam_stream/cohen_massaro']:.2f}, "
        f"/ MMM = {r['dam_stream/mmm']:.2f}",
        "streaming DAM RMSE by lookahead: " + ", ".join(
            f"{L} s {v:.4f}" for L, v in report.get("dam_stream_at", {}).items()
        ),
        "",
        "per channel: RMSE (correlation)",
    ]
    names = [n for n in MAIN_CHANNELS if n in report["dam"]["per_channel"]]
    header = f"{'channel':<14}" + "".join(f"{_LABELS[m][:15]:>17}" for m in MODEL_ORDER)
    lines.append(header)
    for channel in names:
        cells = []
        for m in MODEL_ORDER:
            entry = report[m]["per_channel"][channel]
            corr = "  n/a" if entry["corr"] is None else f"{entry['corr']:5.2f}"
            cells.append(f"{entry['rmse']:>10.4f} ({corr})")
        lines.append(f"{channel:<14}" + "".join(f"{c:>17}" for c in cells))
    lines += ["", f"DAM model: {report['dam_model']['source']}"]
    if report.get("split"):
        lines.append(f"split: test if {report['split']['rule']}")
    return "\n".join(lines)


#: The markers around the block of a model card that :func:`write_card_tables` rewrites.
CARD_BEGIN = "<!-- begin: dam-live eval --card (generated: do not edit by hand) -->"
CARD_END = "<!-- end: dam-live eval --card -->"


def card_tables(report: Mapping[str, Any], *, command: str = "", plot: str | None = None) -> str:
    """The held-out tables of a model card, in Markdown: every model's RMSE and
    DAM's ratio to it, the streaming DAM at each lookahead, per-channel RMSE
    (correlation), and the plot of one test utterance when *plot* names it."""
    r = report["ratios"]
    at = report.get("dam_stream_at", {})
    lines = [
        f"Held out: {report['n_test_utterances']} test utterances ({report['n_test_frames']} frames), "
        f"{len(report['channels'])} channels; every model trained on the {report['n_train_utterances']} "
        f"training utterances only. RMSE per frame and channel.",
        "",
    ]
    if command:
        lines += ["```", command, "```", ""]
    lines += ["| model | RMSE | DAM / model |", "|---|---|---|"]
    for name in MODEL_ORDER:
        entry = report[name]
        ratio = entry.get("ratio_to_dam")
        label = _LABELS[name] + (f", {report['lookahead']:g} s lookahead" if name == "dam_stream" else "")
        lines.append(f"| {label} | {entry['rmse']:.5f} | {'' if ratio is None else f'{ratio:.3f}'} |")
    lines += [
        "",
        f"DAM / Cohen-Massaro = **{r['dam/cohen_massaro']:.3f}**, DAM / MMM = **{r['dam/mmm']:.3f}** "
        f"(the paper: {PAPER_RATIOS['dam/cohen_massaro']:.2f} and {PAPER_RATIOS['dam/mmm']:.2f}); streaming "
        f"DAM / Cohen-Massaro = **{r['dam_stream/cohen_massaro']:.3f}**, / MMM = {r['dam_stream/mmm']:.3f}.",
        "",
        "| streaming DAM, lookahead | " + " | ".join(f"{L} s" for L in at) + " |",
        "|---|" + "---|" * len(at),
        "| RMSE | " + " | ".join(f"{v:.5f}" for v in at.values()) + " |",
        "",
        "Per channel, RMSE (correlation); the lowest in bold:",
        "",
        "| channel | " + " | ".join(_LABELS[m] for m in MODEL_ORDER) + " |",
        "|---|" + "---|" * len(MODEL_ORDER),
    ]
    for channel in [n for n in MAIN_CHANNELS if n in report["dam"]["per_channel"]]:
        best = min(MODEL_ORDER, key=lambda m: report[m]["per_channel"][channel]["rmse"])
        cells = []
        for m in MODEL_ORDER:
            entry = report[m]["per_channel"][channel]
            text = f"{entry['rmse']:.4f}" + ("" if entry["corr"] is None else f" ({entry['corr']:.2f})")
            cells.append(f"**{text}**" if m == best else text)
        lines.append(f"| {channel} | " + " | ".join(cells) + " |")
    if plot:
        lines += ["", f"![recorded and synthesised curves of one test utterance]({plot})"]
    return "\n".join(lines) + "\n"


def write_card_tables(path: Any, tables: str, *, begin: str = CARD_BEGIN, end: str = CARD_END) -> None:
    """Put *tables* between the *begin* and *end* lines (default :data:`CARD_BEGIN`
    and :data:`CARD_END`) of the card at *path* (appended, with the markers,
    when it has none)."""
    text = Path(path).read_text(encoding="utf-8") if Path(path).exists() else ""
    block = f"{begin}\n{tables}{end}\n"
    if begin in text and end in text:
        head, rest = text.split(begin, 1)
        tail = rest.split(end, 1)[1].lstrip("\n")
        text = head + block + ("\n" + tail if tail else "")
    else:
        text = text.rstrip("\n") + ("\n\n" if text else "") + block
    Path(path).write_text(text, encoding="utf-8")


def plot_utterance(report: Mapping[str, Any], path: str, *, uid: str | None = None) -> str:
    """Draw one test utterance's recorded curves against every model's
    (main channels, phone boundaries marked and labelled), as the paper's
    Figure 3, into *path* (PNG). Returns the utterance id drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    test: list[Utterance] = report["_test"]
    models = report["_models"]
    channels = report["channels"]
    if uid is None:
        utterance = test[0]
    else:
        found = [u for u in test if u.uid == uid]
        if not found:
            raise TrainingError(f"utterance {uid!r} is not in the test set")
        utterance = found[0]
    lookahead = report["lookahead"]
    curves = {
        "dam": predict_offline(models["dam"], utterance, channels),
        "dam_stream": predict_streaming(models["dam"], utterance, channels, lookahead=lookahead),
    }
    for name in ("cohen_massaro", "mmm", "static", "mean_pose"):
        model = models[name]
        curves[name] = model.predict(utterance.select(model.channels))
    recorded = utterance.select(channels).values
    index = {c: i for i, c in enumerate(channels)}
    shown = [(n, [index[m] for m in ms]) for n, ms in MAIN_CHANNELS.items() if all(m in index for m in ms)]
    figure, axes = plt.subplots(len(shown), 1, figsize=(11, 1.9 * len(shown) + 0.8), sharex=True, squeeze=False)
    styles = {
        "dam": ("tab:red", "-", 1.8), "dam_stream": ("tab:red", ":", 1.4),
        "cohen_massaro": ("tab:blue", "-", 1.2), "mmm": ("tab:green", "-", 1.2),
        "static": ("tab:gray", "--", 1.0), "mean_pose": ("tab:gray", ":", 1.0),
    }
    t = utterance.times
    for axis, (name, columns) in zip(axes[:, 0], shown):
        axis.plot(t, recorded[:, columns].mean(axis=1), color="black", lw=2.2, label="recorded")
        for model_name in MODEL_ORDER:
            colour, style, width = styles[model_name]
            axis.plot(t, curves[model_name][:, columns].mean(axis=1), color=colour, ls=style, lw=width,
                      label=_LABELS[model_name])
        axis.set_ylabel(name, fontsize=8)
        top = axis.get_ylim()[1]
        for event in utterance.events:
            axis.axvline(event.start, color="0.8", lw=0.6, zorder=0)
        if axis is axes[0, 0]:
            for event in utterance.events:
                middle = 0.5 * (event.start + (event.end if event.end is not None else event.start))
                axis.text(middle, top, event.phoneme, ha="center", va="bottom", fontsize=7)
    axes[-1, 0].set_xlabel("time (s)")
    axes[0, 0].legend(loc="upper right", fontsize=7, ncol=4)
    figure.suptitle(f"{utterance.uid}: recorded vs synthesised (held-out utterance)", fontsize=10, y=0.995)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return utterance.uid
