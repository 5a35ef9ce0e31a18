"""Training data on disk: capture CSVs paired with phone-aligned TextGrids.

A dataset is a folder of pairs ``<id>.csv`` + ``<id>.TextGrid`` (in the
order of ``dataset.json``'s ``"utterances"`` list when there is one, else
sorted by id), or a list of such folders and files. The capture is a Live
Link Face CSV or a plain ``time, channel...`` CSV (told apart by the
header, see :mod:`dam_live.io.livelink`); the TextGrid's ``phones`` tier
gives the phonemes (:func:`dam_live.io.textgrid.read_phones`).

Every utterance is checked: the CSV must parse with no NaN, the phones must
be known and must cover the capture's time span (within a tolerance). A
bad utterance raises :class:`~dam_live.errors.DataError` naming the file
and the problem, or, with ``skip_bad=True``, is skipped and counted in the
:class:`LoadReport` — never dropped silently.
"""

from __future__ import annotations

import json
import logging
import os
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import DataError, PhonemeError
from ..events import PhonemeEvent
from ..phonemes import PhonemeMapper
from .capture import Utterance
from .livelink import read_capture_csv
from .textgrid import read_phones

__all__ = ["LoadReport", "load_utterance", "load_dataset", "find_pairs", "check_coverage"]

logger = logging.getLogger(__name__)

_CSV_SUFFIXES = (".csv",)
_TEXTGRID_SUFFIXES = (".textgrid",)  # compared in lower case

#: Default tolerance, seconds, between the phones' time span and the
#: capture's (frame times plus one frame period).
DEFAULT_TOLERANCE = 0.1


@dataclass
class LoadReport:
    """What :func:`load_dataset` loaded and what it skipped, and why.

    Attributes
    ----------
    loaded : int
        Utterances loaded.
    skipped : int
        Utterances (or unpaired files) skipped.
    reasons : Counter
        Skipped count by kind: ``"unpaired"`` (a CSV without a TextGrid or
        the reverse), ``"capture"`` (malformed CSV, NaN, missing columns),
        ``"alignment"`` (malformed TextGrid), ``"phoneme"`` (unknown
        phoneme label), ``"coverage"`` (phones outside the capture or not
        covering it).
    problems : list of (str, str)
        ``(path, message)`` for every skipped item, in the order met.
    """

    loaded: int = 0
    skipped: int = 0
    reasons: Counter = field(default_factory=Counter)
    problems: list[tuple[str, str]] = field(default_factory=list)

    def add_problem(self, kind: str, path: str | os.PathLike, message: str) -> None:
        self.skipped += 1
        self.reasons[kind] += 1
        self.problems.append((str(path), message))

    def summary(self) -> str:
        """One line, e.g. ``"loaded 787, skipped 2 (coverage: 1, phoneme: 1)"``."""
        text = f"loaded {self.loaded}, skipped {self.skipped}"
        if self.reasons:
            text += " (" + ", ".join(f"{k}: {n}" for k, n in sorted(self.reasons.items())) + ")"
        return text


def check_coverage(
    events: Sequence[PhonemeEvent],
    times: np.ndarray,
    *,
    tolerance: float = DEFAULT_TOLERANCE,
) -> str | None:
    """Why *events* do not fit the capture's time span, or ``None`` if they do.

    The capture spans ``times[0]`` to ``times[-1]`` plus one frame period
    (the median frame step). The phones must start and end within
    *tolerance* seconds of it: not beyond (times outside the capture) and
    not short of it (frames without phonemes).

    Parameters
    ----------
    events : sequence of PhonemeEvent
        In time order, each with an end.
    times : np.ndarray [shape=(T,), seconds]
    tolerance : float, default 0.1
        Seconds.
    """
    if not events:
        return "the phone tier is empty"
    frame = float(np.median(np.diff(times))) if len(times) > 1 else 0.0
    capture_start, capture_end = float(times[0]), float(times[-1]) + frame
    start = events[0].start
    end = events[-1].end if events[-1].end is not None else events[-1].start
    span = f"phones {start:.3f}-{end:.3f} s, capture {capture_start:.3f}-{capture_end:.3f} s"
    if start < capture_start - tolerance or end > capture_end + tolerance:
        return f"phone times lie outside the capture ({span})"
    if start > capture_start + tolerance or end < capture_end - tolerance:
        return f"the phones do not cover the capture ({span}); trim the capture or align it all"
    return None


def load_utterance(
    csv_path: str | os.PathLike,
    textgrid_path: str | os.PathLike,
    *,
    channels: Sequence[str] | None = None,
    mapper: PhonemeMapper | None = None,
    tolerance: float = DEFAULT_TOLERANCE,
    fps: float | None = None,
) -> Utterance:
    """Load one utterance: a capture CSV and its TextGrid.

    Parameters
    ----------
    csv_path : path-like
        Live Link Face CSV or plain ``time, channel...`` CSV.
    textgrid_path : path-like
        TextGrid with a ``phones`` tier.
    channels : sequence of str, optional
        Channels to read, in this order (any spelling). Default: all ARKit
        blend shapes in the file (Live Link Face) or all columns (plain).
    mapper : PhonemeMapper, optional
        Policy for unknown phoneme labels; default: raise.
    tolerance : float, default 0.1
        Seconds allowed between the phones' and the capture's time spans.
    fps : float, optional
        Live Link Face timecode rate; default: inferred.

    Returns
    -------
    Utterance
        ``uid`` is the CSV's file stem.

    Raises
    ------
    DataError
        Naming the file and the problem.
    """
    result = _load(Path(csv_path), Path(textgrid_path), channels, mapper, tolerance, fps)
    if isinstance(result, Utterance):
        return result
    raise result[1]


def find_pairs(
    paths: str | os.PathLike | Iterable[str | os.PathLike],
) -> tuple[list[tuple[Path, Path]], list[tuple[str, Path, str]]]:
    """Find ``(csv, TextGrid)`` pairs in folders and files.

    Parameters
    ----------
    paths : path-like or iterable of path-like
        Folders (pairs ``<id>.csv`` + ``<id>.TextGrid``, in ``dataset.json``
        order if present, else sorted by id) or single files (a CSV or a
        TextGrid; its partner is the file next to it with the same stem).

    Returns
    -------
    pairs : list of (Path, Path)
        In order, without duplicates.
    unpaired : list of (kind, Path, message)
        Files without a partner (kind ``"unpaired"``).

    Raises
    ------
    DataError
        A path that does not exist, a file that is neither CSV nor
        TextGrid, or a malformed ``dataset.json``.
    """
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    pairs: list[tuple[Path, Path]] = []
    unpaired: list[tuple[str, Path, str]] = []
    seen: set[Path] = set()

    def add(csv_path: Path, textgrid_path: Path) -> None:
        key = csv_path.resolve()
        if key not in seen:
            seen.add(key)
            pairs.append((csv_path, textgrid_path))

    for raw in paths:
        path = Path(raw)
        if path.is_dir():
            folder_pairs, folder_unpaired = _pairs_in_folder(path)
            for csv_path, textgrid_path in folder_pairs:
                add(csv_path, textgrid_path)
            unpaired.extend(folder_unpaired)
        elif path.is_file():
            suffix = path.suffix.lower()
            if suffix in _CSV_SUFFIXES:
                partner = _sibling(path, _TEXTGRID_SUFFIXES)
                if partner is None:
                    message = f"{path}: no {path.stem}.TextGrid next to it"
                    unpaired.append(("unpaired", path, message))
                else:
                    add(path, partner)
            elif suffix in _TEXTGRID_SUFFIXES:
                partner = _sibling(path, _CSV_SUFFIXES)
                if partner is None:
                    message = f"{path}: no {path.stem}.csv next to it"
                    unpaired.append(("unpaired", path, message))
                else:
                    add(partner, path)
            else:
                raise DataError(f"{path}: not a .csv or .TextGrid file")
        else:
            raise DataError(f"{path}: no such file or folder")
    return pairs, unpaired


def load_dataset(
    paths: str | os.PathLike | Iterable[str | os.PathLike],
    *,
    channels: Sequence[str] | None = None,
    skip_bad: bool = False,
    limit: int | None = None,
    progress: bool = False,
    mapper: PhonemeMapper | None = None,
    tolerance: float = DEFAULT_TOLERANCE,
    fps: float | None = None,
) -> tuple[list[Utterance], LoadReport]:
    """Load every utterance under *paths*.

    Parameters
    ----------
    paths : path-like or iterable of path-like
        Folders and files, as :func:`find_pairs` takes.
    channels : sequence of str, optional
        Channels to read, in this order. Default: those of the first
        utterance loaded; every later one must have them too.
    skip_bad : bool, default False
        False: the first bad utterance raises DataError. True: bad ones are
        skipped, logged and counted in the report.
    limit : int, optional
        Stop after this many utterances have loaded.
    progress : bool, default False
        Show a tqdm progress bar on stderr.
    mapper : PhonemeMapper, optional
        Policy for unknown phoneme labels (a fallback mapper counts them
        in ``mapper.unknown`` instead of failing the utterance).
    tolerance : float, default 0.1
        Seconds allowed between the phones' and the capture's time spans.
    fps : float, optional
        Live Link Face timecode rate; default: inferred per file.

    Returns
    -------
    utterances : list of Utterance
    report : LoadReport

    Raises
    ------
    DataError
        A bad utterance (unless *skip_bad*), a missing path, or nothing
        loaded at all.
    """
    if limit is not None and limit < 1:
        raise DataError(f"limit must be at least 1, got {limit!r}")
    paths = [paths] if isinstance(paths, (str, os.PathLike)) else list(paths)
    pairs, unpaired = find_pairs(paths)
    report = LoadReport()
    for kind, path, message in unpaired:
        if not skip_bad:
            raise DataError(message + " (pass skip_bad=True to skip unpaired files)")
        logger.warning("skipped: %s", message)
        report.add_problem(kind, path, message)
    selected = tuple(channels) if channels is not None else None
    utterances: list[Utterance] = []
    iterator: Iterable[tuple[Path, Path]] = pairs
    bar = None
    if progress:
        try:
            from tqdm import tqdm
        except ImportError:  # pragma: no cover - tqdm is in the train extra
            logger.info("tqdm is not installed: no progress bar")
        else:
            bar = tqdm(pairs, desc="loading", unit="utt", leave=False)
            iterator = bar
    try:
        for csv_path, textgrid_path in iterator:
            result = _load(csv_path, textgrid_path, selected, mapper, tolerance, fps)
            if isinstance(result, Utterance):
                utterances.append(result)
                report.loaded += 1
                if selected is None:
                    selected = result.channels
                if limit is not None and report.loaded >= limit:
                    break
                continue
            kind, error = result
            if not skip_bad:
                raise error
            logger.warning("skipped: %s", error)
            report.add_problem(kind, csv_path, str(error))
    finally:
        if bar is not None:
            bar.close()
    if not utterances:
        where = ", ".join(str(p) for p in paths)
        raise DataError(f"no utterance loaded from {where}: {report.summary()}")
    if report.skipped:
        logger.warning("dataset: %s", report.summary())
    return utterances, report


# --- helpers -----------------------------------------------------------------


def _load(
    csv_path: Path,
    textgrid_path: Path,
    channels: Sequence[str] | None,
    mapper: PhonemeMapper | None,
    tolerance: float,
    fps: float | None,
) -> Utterance | tuple[str, DataError]:
    """The utterance, or (kind, error) saying why it could not be loaded."""
    try:
        times, values, names = read_capture_csv(csv_path, channels=channels, fps=fps)
    except DataError as error:
        return "capture", error
    try:
        events = read_phones(textgrid_path, mapper=mapper)
    except DataError as error:
        kind = "phoneme" if isinstance(error.__cause__, PhonemeError) else "alignment"
        return kind, error
    problem = check_coverage(events, times, tolerance=tolerance)
    if problem is not None:
        return "coverage", DataError(f"{textgrid_path}: {problem} ({csv_path.name})")
    return Utterance(csv_path.stem, tuple(events), times, values, names)


def _sibling(path: Path, suffixes: tuple[str, ...]) -> Path | None:
    for candidate in sorted(path.parent.glob(path.stem + ".*")):
        if candidate.suffix.lower() in suffixes and candidate.is_file():
            return candidate
    return None


def _pairs_in_folder(folder: Path) -> tuple[list[tuple[Path, Path]], list[tuple[str, Path, str]]]:
    csvs: dict[str, Path] = {}
    grids: dict[str, Path] = {}
    for entry in folder.iterdir():
        suffix = entry.suffix.lower()
        if suffix in _CSV_SUFFIXES and entry.is_file():
            csvs[entry.stem] = entry
        elif suffix in _TEXTGRID_SUFFIXES and entry.is_file():
            grids[entry.stem] = entry
    listing = folder / "dataset.json"
    unpaired: list[tuple[str, Path, str]] = []
    if listing.is_file():
        ids = _read_listing(listing)
        pairs = []
        for uid in ids:
            if uid in csvs and uid in grids:
                pairs.append((csvs[uid], grids[uid]))
            else:
                missing = " and ".join(
                    f"{uid}{suffix}"
                    for suffix, present in ((".csv", csvs), (".TextGrid", grids))
                    if uid not in present
                )
                message = f"{listing}: lists {uid!r} but {missing} is missing"
                unpaired.append(("unpaired", folder / uid, message))
        unlisted = (set(csvs) | set(grids)) - set(ids)
        if unlisted:
            logger.info("%s: %d file stem(s) not listed, not loaded", listing, len(unlisted))
        return pairs, unpaired
    pairs = [(csvs[uid], grids[uid]) for uid in sorted(csvs) if uid in grids]
    for uid in sorted(set(csvs) ^ set(grids)):
        lonely = csvs.get(uid) or grids[uid]
        other = ".TextGrid" if uid in csvs else ".csv"
        unpaired.append(("unpaired", lonely, f"{lonely}: no {uid}{other} next to it"))
    return pairs, unpaired


def _read_listing(path: Path) -> list[str]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise DataError(f"{path}: cannot read: {error}") from None
    ids = data.get("utterances") if isinstance(data, dict) else None
    if not isinstance(ids, list) or not all(isinstance(u, str) and u for u in ids):
        raise DataError(f"{path}: expected {{\"utterances\": [\"<id>\", ...]}}")
    return ids
