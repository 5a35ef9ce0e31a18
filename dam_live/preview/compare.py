"""The comparison mode of the preview: recorded capture, DAM and a baseline.

For one utterance of an eval data set, :func:`build_comparison` computes
three weight sequences at the capture's frame times, over the channels the
DAM model, the data and the baseline share:

``recorded``
    the capture itself;
``DAM``
    the model, offline (:func:`dam_live.train.evaluate.predict_offline`);
the baseline
    one of :data:`BASELINE_NAMES` (:mod:`dam_live.train.baselines`), either
    taken from a file of :func:`~dam_live.train.baselines.save_baselines`
    (``dam-live eval --baselines FILE``) or fitted here on at most
    ``max_train`` training utterances.

The utterance must be held out: by default it is the first utterance of the
test part of :func:`dam_live.train.split.split_uids` that neither the
model (``model.metadata["training"]["utterances"]``) nor the baseline was
trained on; a chosen one that either was trained on is refused. Nothing here
renders or writes; call order::

    comparison = build_comparison("../shared/data/grid-s1", model, baseline="static", fit=True)
    comparison = comparison.resampled(30.0).head(90)          # optional
    frames = render_side_by_side(comparison.tiles(), tile_size=(320, 320))
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError, DataError, TrainingError
from ..io.capture import Utterance
from ..io.dataset import find_pairs, load_utterance
from ..model import DamModel
from ..synth import frame_times
from ..train import baselines as fits
from ..train.evaluate import predict_offline, recorded_training_uids
from ..train.fit import choose_classes, common_channels, fit_settings, pack_utterances
from ..train.split import DEFAULT_TEST_FRACTION, hash_split, split_uids

__all__ = [
    "AUDIO_SUFFIXES",
    "BASELINE_LABELS",
    "BASELINE_NAMES",
    "DEFAULT_MAX_TRAIN",
    "Comparison",
    "build_comparison",
    "fit_baseline",
    "model_training_uids",
    "select_utterance",
    "shared_channels",
    "spread_sample",
]

#: Baselines a comparison can show, in :mod:`dam_live.train.baselines`' names.
BASELINE_NAMES = ("cohen_massaro", "mmm", "static", "mean_pose")
#: Tile labels of the baselines.
BASELINE_LABELS = {"cohen_massaro": "Cohen-Massaro", "mmm": "MMM", "static": "static poses", "mean_pose": "mean pose"}
#: Training utterances a baseline is fitted on when no baselines file is given
#: (MMM: under a minute; Cohen-Massaro: minutes; a full-data file is better).
DEFAULT_MAX_TRAIN = 100
#: Audio files looked for beside an utterance's capture CSV, in this order.
AUDIO_SUFFIXES = (".wav", ".flac", ".ogg", ".mp3", ".m4a")

_RECORDED, _DAM = "recorded", "DAM"


@dataclass(frozen=True)
class Comparison:
    """Three weight sequences of one utterance, ready for side-by-side tiles.

    Attributes
    ----------
    uid : str
        The utterance id.
    times : np.ndarray [shape=(T,), float64, seconds]
        Frame times (the capture's, unless :meth:`resampled`).
    channels : tuple of str
        Column names of the three sequences (shared by model, data, baseline).
    recorded, dam, baseline : np.ndarray [shape=(T, C), float64]
        The capture, DAM offline, and the baseline's prediction.
    baseline_name : str
        One of :data:`BASELINE_NAMES`.
    baseline_source : str
        Where the baseline came from (a file, or fitted on how many utterances).
    audio : Path or None
        The utterance's audio file, when one was found.
    split_part : str
        ``"test"`` or ``"training"``: the utterance's side of the split.
    rmse : dict
        ``{"DAM": float, <baseline label>: float}``: root mean square error
        per frame and channel against the capture, at the capture's own
        frames (kept unchanged by :meth:`resampled` and :meth:`head`).
    """

    uid: str
    times: np.ndarray
    channels: tuple[str, ...]
    recorded: np.ndarray
    dam: np.ndarray
    baseline: np.ndarray
    baseline_name: str
    baseline_source: str
    audio: Path | None
    split_part: str
    rmse: dict[str, float]

    @property
    def labels(self) -> tuple[str, str, str]:
        """Tile labels: ``("recorded", "DAM", <baseline label>)``."""
        return (_RECORDED, _DAM, BASELINE_LABELS[self.baseline_name])

    @property
    def fps(self) -> float:
        """Frame rate of :attr:`times` (the median frame step), frames per second."""
        if len(self.times) < 2:
            return 0.0
        return float(1.0 / np.median(np.diff(self.times)))

    @property
    def regular(self) -> bool:
        """Whether the frame steps are equal (within 1 %), so :attr:`fps` plays them true."""
        if len(self.times) < 3:
            return True
        steps = np.diff(self.times)
        return bool(np.ptp(steps) <= 0.01 * np.median(steps))

    def tiles(self) -> list[tuple[str, np.ndarray, tuple[str, ...]]]:
        """``(label, weights, channels)`` per tile, for :func:`render_side_by_side`."""
        return [(label, w, self.channels) for label, w in zip(self.labels, (self.recorded, self.dam, self.baseline))]

    def resampled(self, fps: float) -> Comparison:
        """The sequences at ``times[0] + i / fps`` over the same span, linearly interpolated."""
        if not (math.isfinite(fps) and fps > 0):
            raise ConfigError(f"fps must be a positive number, got {fps!r}")
        start, end = float(self.times[0]), float(self.times[-1])
        times = frame_times(end, fps, start=start)

        def interpolate(values: np.ndarray) -> np.ndarray:
            return np.stack([np.interp(times, self.times, values[:, c]) for c in range(values.shape[1])], axis=1)

        return replace(
            self, times=times, recorded=interpolate(self.recorded), dam=interpolate(self.dam),
            baseline=interpolate(self.baseline),
        )  # fmt: skip

    def head(self, frames: int) -> Comparison:
        """The first *frames* frames only (at least one)."""
        if int(frames) < 1:
            raise ConfigError(f"frame limit must be at least 1, got {frames!r}")
        n = int(frames)
        return replace(self, times=self.times[:n], recorded=self.recorded[:n], dam=self.dam[:n],
                       baseline=self.baseline[:n])  # fmt: skip

    def summary(self) -> str:
        """One line: the utterance, the RMSE of each sequence against the capture."""
        scores = ", ".join(f"{label} {value:.4f}" for label, value in self.rmse.items())
        return (
            f"{self.uid} ({self.split_part} part of the split, {self.times[-1] - self.times[0]:.2f} s, "
            f"{len(self.channels)} channels): "
            f"RMSE vs recorded: {scores} [{BASELINE_LABELS[self.baseline_name]}: {self.baseline_source}]"
        )


# --- pure selection rules ------------------------------------------------------------


def model_training_uids(model: DamModel) -> set[str]:
    """The utterance ids *model* records as its training data (empty if none)."""
    return recorded_training_uids(model) or set()


def _listing(uids: Sequence[str], limit: int = 5) -> str:
    shown = ", ".join(list(uids)[:limit])
    return shown + (", ..." if len(uids) > limit else "")


def select_utterance(
    uids: Sequence[str],
    *,
    uid: str | None = None,
    model_training: Iterable[str] = (),
    baseline_training: Iterable[str] = (),
    test_fraction: float | None = None,
) -> str:
    """The utterance to compare on: *uid*, or the first held-out test utterance.

    Parameters
    ----------
    uids : sequence of str
        Every utterance id of the data, in order.
    uid : str, optional
        The utterance asked for; default: the first id of the test part of
        :func:`~dam_live.train.split.split_uids` that is in neither
        training set.
    model_training, baseline_training : iterable of str
        Ids the DAM model and the baseline were trained on.
    test_fraction : float, optional
        Share of the split's test part (default that of ``dam-live eval``).

    Raises
    ------
    DataError
        *uid* is not in the data.
    TrainingError
        *uid* is training data of the model or the baseline, or every test
        utterance is.
    """
    uids = list(dict.fromkeys(str(u) for u in uids))
    model_training, baseline_training = set(model_training), set(baseline_training)
    fraction = DEFAULT_TEST_FRACTION if test_fraction is None else test_fraction
    if uid is not None:
        if uid not in uids:
            raise DataError(f"utterance {uid!r} is not in the data ({len(uids)} utterances: {_listing(uids)})")
        held_out = [u for u in _test_part(uids, fraction) if u not in model_training | baseline_training]
        hint = f"; held-out ones are e.g. {_listing(held_out, 3)}" if held_out else ""
        if uid in model_training:
            raise TrainingError(
                f"utterance {uid!r} is one the DAM model was trained on: compare on held-out data{hint}"
            )
        if uid in baseline_training:
            raise TrainingError(
                f"utterance {uid!r} is one the baseline was fitted on: compare on held-out data{hint}"
            )
        return uid
    _, test = split_uids(uids, test_fraction=fraction)
    for candidate in test:
        if candidate not in model_training and candidate not in baseline_training:
            return candidate
    raise TrainingError(
        f"all {len(test)} test utterances of the split were used to train the DAM model or the baseline: "
        f"give a model trained with 'dam-live train --holdout' (or --utterance a held-out id)"
    )


def _test_part(uids: Sequence[str], fraction: float) -> list[str]:
    return hash_split(uids, fraction=fraction)[1]


def shared_channels(
    model_channels: Sequence[str], data_channels: Sequence[str], baseline_channels: Sequence[str] | None = None
) -> tuple[str, ...]:
    """Channels of the model that the data (and the baseline, if given) have, in model order."""
    keep = set(data_channels)
    if baseline_channels is not None:
        keep &= set(baseline_channels)
    return tuple(c for c in model_channels if c in keep)


def spread_sample(items: Sequence[Any], limit: int | None) -> list[Any]:
    """At most *limit* of *items*, evenly spread over the sequence, in order.

    GRID's ids sort by sentence pattern, so the first N would all be
    "bin ..." sentences; an even spread sees every pattern.
    """
    items = list(items)
    if limit is None or len(items) <= limit:
        return items
    if limit < 1:
        raise ConfigError(f"the training utterance limit must be at least 1, got {limit!r}")
    index = np.unique(np.linspace(0, len(items) - 1, int(limit)).round().astype(int))
    return [items[i] for i in index]


# --- fitting and predicting ----------------------------------------------------------------


def fit_baseline(
    name: str,
    train: Sequence[Utterance],
    channels: Sequence[str],
    *,
    min_frames: int = 25,
    progress: bool = False,
) -> Any:
    """Fit the one baseline *name* on *train* with DAM's class rule
    (as :func:`dam_live.train.evaluate.fit_baselines` does for all four)."""
    _check_name(name)
    channels = tuple(channels)
    if name == "mean_pose":
        return fits.fit_mean_pose(train, channels=channels)
    classes, fallbacks, _ = choose_classes(pack_utterances(train, channels), min_frames=min_frames)
    common = {"channels": channels, "classes": classes, "fallbacks": fallbacks}
    if name == "static":
        return fits.fit_static(train, **common)
    if name == "mmm":
        return fits.fit_mmm(train, progress=progress, **common)
    return fits.fit_cohen_massaro(train, progress=progress, **common)


def _check_name(name: str) -> None:
    if name not in BASELINE_NAMES:
        raise ConfigError(f"unknown baseline {name!r}: choose one of {', '.join(BASELINE_NAMES)}")


def _rmse(prediction: np.ndarray, target: np.ndarray) -> float:
    return float(np.sqrt(np.mean((np.asarray(prediction, np.float64) - target) ** 2)))


class _Source:
    """Utterances by id, loaded from disk only when asked for (or given loaded)."""

    def __init__(self, data: Any) -> None:
        self._loaded: dict[str, Utterance] = {}
        self._pairs: dict[str, tuple[Path, Path]] = {}
        if isinstance(data, (str, os.PathLike)) or (
            isinstance(data, (list, tuple)) and data and all(isinstance(d, (str, os.PathLike)) for d in data)
        ):
            pairs, _ = find_pairs(data)
            for csv_path, textgrid_path in pairs:
                self._pairs.setdefault(csv_path.stem, (csv_path, textgrid_path))
            self.uids = list(self._pairs)
        else:
            utterances = list(data)
            if not all(isinstance(u, Utterance) for u in utterances):
                raise ConfigError("data must be a path, a list of paths, or a list of Utterance")
            for utterance in utterances:
                self._loaded.setdefault(utterance.uid, utterance)
            self.uids = list(self._loaded)
        if not self.uids:
            raise DataError(f"no utterances in {data!r}")

    def get(self, uid: str) -> Utterance:
        if uid not in self._loaded:
            self._loaded[uid] = load_utterance(*self._pairs[uid])
        return self._loaded[uid]

    def audio(self, uid: str) -> Path | None:
        if uid not in self._pairs:
            return None
        csv_path = self._pairs[uid][0]
        for suffix in AUDIO_SUFFIXES:
            for candidate in (csv_path.with_suffix(suffix), csv_path.with_suffix(suffix.upper())):
                if candidate.is_file():
                    return candidate
        return None


def build_comparison(
    data: Any,
    model: DamModel,
    *,
    baseline: str = "mmm",
    uid: str | None = None,
    baselines: Mapping[str, Any] | None = None,
    baseline_train_uids: Iterable[str] | None = None,
    fit: bool = False,
    max_train: int | None = DEFAULT_MAX_TRAIN,
    test_fraction: float | None = None,
    progress: bool = False,
    log: Callable[[str], None] | None = None,
) -> Comparison:
    """The recorded capture, DAM and a baseline for one held-out utterance.

    Parameters
    ----------
    data : path-like, list of path-like, or sequence of Utterance
        The eval data: folders or files as :func:`dam_live.io.dataset.find_pairs`
        takes (only the utterances needed are loaded, and the audio file
        beside the chosen one's CSV is found), or utterances already loaded
        (then :attr:`Comparison.audio` is None).
    model : DamModel
        The DAM model.
    baseline : str, default "mmm"
        One of :data:`BASELINE_NAMES`.
    uid : str, optional
        The utterance; default: see :func:`select_utterance`.
    baselines : mapping, optional
        Fitted baselines by name, as :func:`~dam_live.train.baselines.load_baselines`
        returns; must hold *baseline*.
    baseline_train_uids : iterable of str, optional
        The ids *baselines* were fitted on (the utterance must not be one).
    fit : bool, default False
        Without *baselines*, fit *baseline* on the training part of the
        split (without the chosen utterance). False raises instead, so a
        long fit never starts unasked.
    max_train : int or None, default DEFAULT_MAX_TRAIN
        Fit on at most this many training utterances, evenly spread
        (:func:`spread_sample`); None: all of them.
    test_fraction : float, optional
        The split's test share (default that of ``dam-live eval``, 0.2).
    progress : bool
        tqdm progress bar of the fit on stderr.
    log : callable, optional
        Receives one line per step (for a CLI's stderr).

    Returns
    -------
    Comparison

    Raises
    ------
    ConfigError
        An unknown baseline, *baselines* without it, or neither *baselines* nor *fit*.
    DataError
        The utterance is not in the data, or shares no channel with the model.
    TrainingError
        The utterance was training data of the model or of the baseline.
    """
    say = log or (lambda line: None)
    _check_name(baseline)
    fraction = DEFAULT_TEST_FRACTION if test_fraction is None else test_fraction
    fitted = None
    if baselines is not None:
        if baseline not in baselines:
            raise ConfigError(
                f"the baselines given hold {', '.join(sorted(baselines)) or 'nothing'}, not {baseline!r}"
            )
        fitted = baselines[baseline]
        baseline_training = set(baseline_train_uids or ())
    elif not fit:
        raise ConfigError(
            f"no fitted {baseline!r} baseline given: pass a file from 'dam-live eval --baselines FILE', "
            f"or allow fitting it here"
        )
    else:
        baseline_training = set()

    source = _Source(data)
    chosen = select_utterance(
        source.uids, uid=uid, model_training=model_training_uids(model),
        baseline_training=baseline_training, test_fraction=fraction,
    )  # fmt: skip
    utterance = source.get(chosen)

    if fitted is None:
        train_part, _ = split_uids(source.uids, test_fraction=fraction)
        pool = [u for u in train_part if u != chosen]
        train_uids = spread_sample(pool, max_train)
        if not train_uids:
            raise TrainingError("no training utterances left to fit the baseline on")
        train = [source.get(u) for u in train_uids]
        channels = shared_channels(model.channels, common_channels([utterance, *train]))
        if not channels:
            raise DataError(f"the data has none of the model's channels ({_listing(model.channels)})")
        of_all = f" of the {len(pool)}" if len(train_uids) < len(pool) else ""
        label = BASELINE_LABELS[baseline]
        say(f"fitting {label} on {len(train)}{of_all} training utterances ({len(channels)} channels)")
        fitted = fit_baseline(
            baseline, train, channels, min_frames=int(fit_settings(model)["min_frames"]), progress=progress
        )
        origin = f"fitted on {len(train)}{of_all} training utterances"
    else:
        missing = [c for c in fitted.channels if c not in utterance.channels]
        if missing:
            raise DataError(f"utterance {chosen!r} lacks the baseline's channel {missing[0]!r}")
        channels = shared_channels(model.channels, utterance.channels, fitted.channels)
        if not channels:
            raise DataError(
                f"the model, the data and the {baseline!r} baseline share no channel "
                f"(model: {_listing(model.channels)}; baseline: {_listing(fitted.channels)})"
            )
        origin = f"fitted on {len(baseline_training)} training utterances" if baseline_training else "given"

    recorded = utterance.select(channels).values.astype(np.float64)
    dam = predict_offline(model, utterance, channels)
    full = np.asarray(fitted.predict(utterance.select(fitted.channels)), np.float64)
    columns = [tuple(fitted.channels).index(c) for c in channels]
    predicted = full[:, columns]
    rmse = {_DAM: _rmse(dam, recorded), BASELINE_LABELS[baseline]: _rmse(predicted, recorded)}
    return Comparison(
        uid=chosen, times=np.asarray(utterance.times, np.float64), channels=channels, recorded=recorded,
        dam=dam, baseline=predicted, baseline_name=baseline, baseline_source=origin,
        audio=source.audio(chosen), split_part="test" if chosen in _test_part([chosen], fraction) else "training",
        rmse=rmse,
    )  # fmt: skip
