"""From training videos and their transcripts to a trained model driving a rig.

:func:`from_videos` runs the whole front end of the seed paper, writing
every intermediate file into one folder so that each step can be checked
or redone by hand with its own command::

    DIR/tracked/<uid>.track.csv     dam-live track VIDEO --out ... --audio ...
    DIR/audio/<uid>.wav             (16 kHz mono, in sync with the frames)
    DIR/aligned/<uid>.TextGrid      dam-live align AUDIO TRANSCRIPT --out ...
    DIR/keyshapes.json, .png        dam-live keyshapes --tracked DIR/tracked --textgrids DIR/aligned
    DIR/signals/<uid>.csv+TextGrid  dam-live crossmap DIR/keyshapes.json --tracked ... --out-dir ...
    DIR/mapping.json                (which rig pose each key face is)
    DIR/model.json                  dam-live train DIR/signals --channels all --out ...
    DIR/summary.json                what was done, errors, counts

The utterance id of a video is its file stem. Key shapes are chosen from,
and the model is trained on, the training side of ``dam-live eval``'s
hash split (:func:`dam_live.train.split.split_uids`) when it has both
sides, so the split's test utterances stay unseen.

:func:`evaluate_on_landmarks` then scores the model on another set of
lip landmarks (the shared GRID ``lip_landmarks.npz``), cross-mapped onto
the same key shapes, with the training issue's held-out split, baselines
and scores (:func:`dam_live.train.evaluate.evaluate`).
"""

from __future__ import annotations

import json
import logging
import math
import os
import shutil
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError, DataError, TrainingError
from ..io.capture import Utterance
from ..io.dataset import load_dataset
from ..io.textgrid import read_phones, write_textgrid
from ..sources.align import Aligner, align
from ..train.baselines import fit_mean_pose, fit_static
from ..train.evaluate import evaluate, predict_offline, score_predictions
from ..train.fit import choose_classes, fit_dam, fit_settings, pack_utterances
from ..train.split import split_uids, split_utterances
from .crossmap import (
    arkit_poses,
    crossmap,
    mapping_dict,
    reconstruct,
    reconstruction_error,
    write_mapping,
    write_signals_csv,
)
from .keyshapes import KeyShapes, LipFrames, draw_sheet, find_keyshapes, frame_phonemes, load_tracked
from .track import FaceMeshTracker, extract_audio, probe_video, track_video, write_track_csv

__all__ = [
    "find_textgrid",
    "signal_utterances",
    "write_signal_folder",
    "find_transcript",
    "from_videos",
    "evaluate_on_landmarks",
]

logger = logging.getLogger(__name__)


def find_textgrid(uid: str, folders: Sequence[str | os.PathLike]) -> Path | None:
    """The first ``<uid>.TextGrid`` in *folders*, or None."""
    for folder in folders:
        path = Path(folder) / f"{uid}.TextGrid"
        if path.is_file():
            return path
    return None


def signal_utterances(
    frames: LipFrames,
    keys: KeyShapes,
    *,
    textgrid_folders: Sequence[str | os.PathLike],
    weights: np.ndarray | None = None,
) -> tuple[list[Utterance], np.ndarray]:
    """Cross-mapped utterances: key-shape signals plus their TextGrid phones.

    Parameters
    ----------
    frames : LipFrames
    keys : KeyShapes
    textgrid_folders : sequence of path-like
        Where ``<uid>.TextGrid`` files are looked up.
    weights : np.ndarray [shape=(N, K)], optional
        Precomputed :func:`~dam_live.video.crossmap.crossmap` weights.

    Returns
    -------
    utterances : list of Utterance
        Channels ``keys.names``; untracked frames left out; utterances with
        no TextGrid or no tracked frame are skipped (logged).
    weights : np.ndarray [shape=(N, K)], the weights of every frame
    """
    if weights is None:
        weights = crossmap(frames.lips, keys.lips).weights
    result = []
    for u, uid in enumerate(frames.uids):
        part = slice(frames.offsets[u], frames.offsets[u + 1])
        w, t = weights[part], frames.times[part]
        good = np.all(np.isfinite(w), axis=1)
        grid = find_textgrid(uid, textgrid_folders)
        if grid is None or not good.any():
            logger.info("%s: skipped (%s)", uid, "no TextGrid" if grid is None else "no tracked frame")
            continue
        events = tuple(read_phones(grid))
        result.append(Utterance(uid, events, t[good].copy(), w[good].copy(), tuple(keys.names)))
    return result, weights


def write_signal_folder(
    frames: LipFrames,
    keys: KeyShapes,
    out_dir: str | os.PathLike,
    *,
    textgrid_folders: Sequence[str | os.PathLike] = (),
    uids: Sequence[str] | None = None,
) -> dict[str, Any]:
    """Cross-map *frames* and write ``<uid>.csv`` (+ a copy of ``<uid>.TextGrid``) per utterance.

    Parameters
    ----------
    frames : LipFrames
    keys : KeyShapes
    out_dir : path-like, created if missing
    textgrid_folders : sequence of path-like
    uids : sequence of str, optional
        Only these utterances (default: all).

    Returns
    -------
    dict
        ``written``, ``rows``, ``dropped_frames`` (untracked),
        ``without_textgrid``, ``reconstruction`` (as
        :func:`~dam_live.video.crossmap.reconstruction_error`),
        ``weight_sum_min``/``max``, ``uids``.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if uids is not None:
        frames = frames.subset(uids)
    mapped = crossmap(frames.lips, keys.lips)
    written, rows, missing, names = 0, 0, 0, []
    for u, uid in enumerate(frames.uids):
        part = slice(frames.offsets[u], frames.offsets[u + 1])
        if not np.isfinite(mapped.weights[part]).all(axis=1).any():
            continue
        rows += write_signals_csv(out / f"{uid}.csv", frames.times[part], mapped.weights[part], keys.names)
        written += 1
        names.append(uid)
        grid = find_textgrid(uid, textgrid_folders)
        if grid is None:
            missing += 1
        elif grid.resolve() != (out / grid.name).resolve():
            shutil.copyfile(grid, out / grid.name)
    sums = np.nansum(mapped.weights, axis=1)[np.isfinite(mapped.weights).all(axis=1)]
    return {
        "written": written,
        "rows": rows,
        "dropped_frames": int(frames.n_frames - rows),
        "without_textgrid": missing,
        "reconstruction": reconstruction_error(frames.lips, reconstruct(mapped.weights, keys.lips)),
        "weight_sum_min": float(sums.min()) if len(sums) else math.nan,
        "weight_sum_max": float(sums.max()) if len(sums) else math.nan,
        "uids": names,
    }


def find_transcript(video: str | os.PathLike, folders: Sequence[str | os.PathLike] = ()) -> str:
    """The transcript of *video*: ``<stem>.txt`` in *folders*, else beside the video or one folder up.

    Raises
    ------
    DataError
        No transcript found, or an empty one.
    """
    video = Path(video)
    places = [Path(f) for f in folders] + [video.parent, video.parent.parent]
    for place in places:
        path = place / f"{video.stem}.txt"
        if path.is_file():
            text = path.read_text(encoding="utf-8-sig").strip()
            if not text:
                raise DataError(f"{path}: the transcript is empty")
            return text
    raise DataError(
        f"{video}: no transcript {video.stem}.txt in {', '.join(str(p) for p in places)} "
        f"(give --transcript TEXT for a single video, or --transcripts DIR)"
    )


def _split(uids: Sequence[str]) -> tuple[list[str], list[str]]:
    try:
        return split_uids(list(uids))
    except TrainingError:
        return list(uids), []  # too few videos for a split: use them all


def from_videos(
    videos: Sequence[str | os.PathLike],
    out_dir: str | os.PathLike,
    *,
    transcripts: Mapping[str, str] | None = None,
    transcript_folders: Sequence[str | os.PathLike] = (),
    k: int | str = "auto",
    held_out: bool = True,
    rig_shapes: Sequence[str] | None = None,
    arkit_folders: Sequence[str | os.PathLike] = (),
    fit: Mapping[str, Any] | None = None,
    progress: bool = False,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Track, align, find key shapes, cross-map and train, from videos and transcripts.

    Parameters
    ----------
    videos : sequence of path-like
        Video files of one speaker; the utterance id is the file stem.
    out_dir : path-like
        Everything is written here (layout in the module docstring).
    transcripts : mapping, optional
        Utterance id -> transcript text; others are found with
        :func:`find_transcript` in *transcript_folders*.
    k : int or "auto", default "auto"
        Number of key shapes (:func:`~dam_live.video.keyshapes.find_keyshapes`).
    held_out : bool, default True
        Choose keys from and train on the training side of the eval split
        only (all videos when the split would leave a side empty).
    rig_shapes : sequence of str, optional
        The rig's blend shape for each key face (mapping.json); default
        Key1..KeyK. Exclusive with *arkit_folders*.
    arkit_folders : sequence of path-like
        Folders of Live Link Face CSVs ``<uid>.csv`` giving each key
        face's ARKit pose: mapping.json then maps to ARKit shapes.
    fit : mapping, optional
        Settings for :func:`dam_live.train.fit.fit_dam` (channels are all K signals).
    progress : bool
        Progress bars on stderr.
    log : callable, optional
        Receives one line per step.

    Returns
    -------
    dict
        The summary also written to ``summary.json``: paths, counts, K,
        reconstruction error, training RMSE, the split.

    Raises
    ------
    DataError, AlignError, TrackError, TrainingError
    """
    say = log or (lambda line: None)
    out = Path(out_dir)
    folders = {name: out / name for name in ("tracked", "audio", "aligned", "signals")}
    for folder in folders.values():
        folder.mkdir(parents=True, exist_ok=True)
    videos = [Path(v) for v in videos]
    if not videos:
        raise DataError("no videos given")
    uids = [v.stem for v in videos]
    if len(set(uids)) != len(uids):
        raise DataError("two videos have the same file name stem (the utterance id)")
    given = transcripts or {}
    texts = {uid: given.get(uid) or find_transcript(v, transcript_folders) for uid, v in zip(uids, videos)}

    say(f"tracking {len(videos)} video(s)")
    failures: dict[str, int] = {}
    aligner = Aligner()
    for uid, video in zip(uids, videos):
        info = probe_video(video)
        with FaceMeshTracker() as tracker:  # a fresh tracker per video: no state carries over
            result = track_video(video, tracker=tracker, progress=progress)
        write_track_csv(folders["tracked"] / f"{uid}.track.csv", result)
        failures[uid] = result.n_frames - int(result.tracked.sum())
        wav = extract_audio(video, folders["audio"] / f"{uid}.wav", info=info)
        tiers = align(wav, texts[uid], aligner=aligner)
        write_textgrid(folders["aligned"] / f"{uid}.TextGrid", tiers, xmin=0.0, xmax=tiers["phones"][-1][1])
    say(f"aligned {len(videos)} recording(s); {sum(failures.values())} frame(s) not tracked")

    frames = load_tracked(sorted(folders["tracked"].glob("*.track.csv")))
    train, test = _split(frames.uids) if held_out else (list(frames.uids), [])
    chosen_from = frames.subset(train)
    phonemes = frame_phonemes(chosen_from, [folders["aligned"]])
    say(f"finding key shapes in {chosen_from.n_frames} frames of {len(train)} video(s)")
    keys, _ = find_keyshapes(
        chosen_from, k=k, phonemes=phonemes, subsample=min(2000, int(chosen_from.valid().sum()))
    )
    keys.save(out / "keyshapes.json")
    draw_sheet(keys, out / "keyshapes.png", title=f"{keys.k} key lip shapes")
    signals = write_signal_folder(frames, keys, folders["signals"], textgrid_folders=[folders["aligned"]])
    say(
        f"K = {keys.k}: reconstruction RMS {signals['reconstruction']['rms']:.5f} "
        f"({100 * signals['reconstruction']['unexplained']:.1f}% unexplained)"
    )
    if arkit_folders:
        mapping = mapping_dict(keys.names, arkit_poses=arkit_poses(keys.names, keys.sources, arkit_folders))
    else:
        mapping = mapping_dict(keys.names, rig_shapes=rig_shapes)
    write_mapping(out / "mapping.json", mapping)

    pairs = [folders["signals"] / f"{uid}.csv" for uid in train if (folders["signals"] / f"{uid}.csv").is_file()]
    utterances, report = load_dataset(pairs, skip_bad=True)
    say(f"training DAM on {len(utterances)} utterance(s), {keys.k} key-shape signals")
    # A video gives seconds of speech, not the minutes of a capture session:
    # the paper's symmetric spans (half the span parameters) unless asked.
    settings = {"separate_spans": False, **(fit or {})}
    result = fit_dam(
        utterances,
        channels=list(keys.names),
        progress=progress,
        metadata={"source": "dam-live from-video", "keyshapes": "keyshapes.json", "mapping": "mapping.json"},
        **settings,
    )
    result.model.save(out / "model.json")
    summary = {
        "videos": [str(v) for v in videos],
        "untracked_frames": failures,
        "train_uids": train,
        "held_out_uids": test,
        "k": keys.k,
        "keyshape_curve": [{k_: v for k_, v in c.items() if k_ != "indices"} for c in keys.curve],
        "reconstruction": signals["reconstruction"],
        "training": {
            "utterances": len(utterances),
            "skipped": report.summary(),
            "train_rmse": result.train_rmse,
            "rounds": result.rounds,
        },
        "files": {
            "model": "model.json",
            "mapping": "mapping.json",
            "keyshapes": "keyshapes.json",
            "sheet": "keyshapes.png",
            "signals": "signals/",
        },
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n", encoding="utf-8")
    say(f"wrote {out / 'model.json'} (train RMSE {result.train_rmse:.4f}) and {out / 'mapping.json'}")
    return summary


def evaluate_on_landmarks(
    model,
    keys: KeyShapes,
    frames: LipFrames,
    *,
    textgrid_folders: Sequence[str | os.PathLike],
    refit: bool = False,
    baselines: str = "all",
    progress: bool = False,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Score *model* on lip landmarks cross-mapped onto *keys*, against the baselines.

    The landmark set is split with ``dam-live eval``'s hash split; the
    baselines (Cohen-Massaro, MMM, static poses, mean pose) are fitted on
    its training side and everything is scored on its test side
    (:func:`dam_live.train.evaluate.evaluate`). With ``refit=True`` DAM is
    also re-fitted on the training side with *model*'s settings (the DAM
    the whole landmark set would train) instead of scoring *model* itself.

    Parameters
    ----------
    model : DamModel, channels = ``keys.names``
    keys : KeyShapes
    frames : LipFrames
    textgrid_folders : sequence of path-like
    refit : bool, default False
    baselines : {"all", "floors"}, default "all"
        "all": the full :func:`~dam_live.train.evaluate.evaluate` (fitting
        Cohen-Massaro and MMM takes minutes on hundreds of utterances);
        "floors": only DAM against the static-pose and mean-pose floors
        (seconds), with the same split, fitting and scores.

    Returns
    -------
    dict
        The report of :func:`~dam_live.train.evaluate.evaluate` (with
        "floors": ``"dam"``, ``"static"``, ``"mean_pose"`` entries as
        :func:`~dam_live.train.evaluate.score_predictions` gives them, and
        the counts), plus ``"reconstruction"`` (the cross-mapping error of
        *frames*).
    """
    if baselines not in ("all", "floors"):
        raise ConfigError(f"baselines must be 'all' or 'floors', got {baselines!r}")
    utterances, weights = signal_utterances(frames, keys, textgrid_folders=textgrid_folders)
    if len(utterances) < 2:
        raise DataError("fewer than two landmark utterances with TextGrids: nothing to evaluate on")
    train, test = split_utterances(utterances)
    if baselines == "all":
        report = evaluate(train, test, model=model, refit=refit, progress=progress, log=log)
    else:
        trained_on = set(((model.metadata or {}).get("training") or {}).get("utterances") or ())
        if not refit and trained_on & {u.uid for u in test}:
            raise TrainingError(
                f"the model was trained on {len(trained_on & {u.uid for u in test})} of the test utterances"
            )
        channels = list(model.channels)
        settings = fit_settings(model)
        dam = fit_dam(train, channels=channels, **settings).model if refit else model
        classes, fallbacks, _ = choose_classes(pack_utterances(train, channels), min_frames=int(settings["min_frames"]))
        floors = {
            "static": fit_static(train, channels=tuple(channels), classes=classes, fallbacks=fallbacks),
            "mean_pose": fit_mean_pose(train, channels=tuple(channels)),
        }
        targets = [u.select(channels).values for u in test]
        report = {"dam": score_predictions([predict_offline(dam, u, channels) for u in test], targets, channels)}
        for name, floor in floors.items():
            report[name] = score_predictions([floor.predict(u.select(channels)) for u in test], targets, channels)
        report.update(
            channels=channels,
            n_train_utterances=len(train),
            n_test_utterances=len(test),
            n_test_frames=int(sum(len(u.times) for u in test)),
            test_uids=sorted(u.uid for u in test),
        )
    report["reconstruction"] = reconstruction_error(frames.lips, reconstruct(weights, keys.lips))
    return report
