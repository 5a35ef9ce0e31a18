"""Live Link Face CSV captures and plain ``time, channel...`` CSV files.

Live Link Face (Epic's iPhone app) exports one row per captured frame::

    Timecode,BlendShapeCount,EyeBlinkLeft,EyeLookDownLeft,...,HeadYaw,...
    00:00:00:00.000,61,0.0123,0.0,...

- ``Timecode`` is ``HH:MM:SS:FF.mmm``: FF is the frame number within the
  second at the capture's timecode rate (60 on an iPhone, 25 in the GRID
  data) and ``.mmm`` the sub-frame, in thousandths of a frame. The rate is
  inferred from the frame numbers or given as ``fps=``.
- Blend-shape columns are read **by name**: the app's column order is not
  the ARKit enum order (JawRight comes before JawLeft). Names are
  normalised on input (``jawOpen``, ``JawOpen`` and ``jaw_open`` are the
  same channel; ``mouthSmile_L`` is ``MouthSmileLeft``).

A plain frames CSV has a first column ``time`` (seconds; ``time_ms`` for
milliseconds) followed by one column per channel; its times are used as
they are. :func:`read_capture_csv` tells the two layouts apart by the
header.

Every reader raises :class:`~dam_live.errors.DataError` naming the file and
the problem (missing columns, a bad timecode, NaN, times going backwards).
"""

from __future__ import annotations

import csv
import io
import logging
import math
import os
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..errors import DataError
from ..retarget import ARKIT_NAMES, normalise_channel_name

__all__ = [
    "parse_timecode",
    "read_livelink_csv",
    "read_time_csv",
    "read_capture_csv",
    "write_livelink_csv",
    "is_livelink_header",
]

logger = logging.getLogger(__name__)

_ARKIT_SET = frozenset(ARKIT_NAMES)

_TIMECODE = re.compile(r"^\s*(\d+):(\d{1,2}):(\d{1,2})[:;](\d+)(?:\.(\d+))?\s*$")
_COUNT_COLUMNS = frozenset({"blendshapecount"})
_TIME_COLUMNS = {"time": 1.0, "t": 1.0, "time_s": 1.0, "seconds": 1.0, "time_ms": 1e-3}
# Timecode rates cameras and phones use; a guess picks the smallest above
# the largest frame number when no second boundary is seen.
_STANDARD_RATES = (24, 25, 30, 48, 50, 60, 72, 90, 100, 120, 240)
#: Largest |cell| a capture may hold: blend weights are 0-1 (head angles a few radians); a
#: cell of 1e308 trained a model with coefficients near 1e306.
MAX_CAPTURE_VALUE = 1e3


def parse_timecode(text: str, fps: float) -> float:
    """Seconds of a ``HH:MM:SS:FF[.mmm]`` timecode at *fps* frames a second.

    ``.mmm`` is the sub-frame in thousandths of a frame (Live Link Face).

    Raises
    ------
    DataError
        If *text* is not a timecode or its frame number is not below *fps*.
    """
    match = _TIMECODE.match(text)
    if match is None:
        raise DataError(f"bad timecode {text!r}: expected HH:MM:SS:FF.mmm")
    hours, minutes, seconds, frame = (int(g) for g in match.group(1, 2, 3, 4))
    sub = match.group(5)
    subframe = int(sub) / 10 ** len(sub) if sub else 0.0
    if minutes > 59 or seconds > 59 or frame >= fps:
        raise DataError(f"bad timecode {text!r} at {fps:g} fps")
    return hours * 3600.0 + minutes * 60.0 + seconds + (frame + subframe) / fps


def is_livelink_header(header: Sequence[str]) -> bool:
    """True if a CSV header row is a Live Link Face one (first column Timecode)."""
    return bool(header) and header[0].strip().lower() == "timecode"


def read_livelink_csv(
    path: str | os.PathLike,
    *,
    channels: Sequence[str] | None = None,
    fps: float | None = None,
) -> tuple[np.ndarray, np.ndarray, tuple[str, ...]]:
    """Read a Live Link Face CSV export.

    Parameters
    ----------
    path : path-like
        The CSV file (header ``Timecode,BlendShapeCount,<names>...``).
    channels : sequence of str, optional
        Channels to return, in this order, in any spelling
        :func:`normalise_channel_name` accepts (head and eye rotations such
        as ``"HeadYaw"`` allowed). Default: every ARKit blend shape in the
        file, in :data:`ARKIT_NAMES` order.
    fps : float, optional
        The timecode rate. Default: inferred from the frame numbers (the
        largest frame number plus one, when the capture crosses a second;
        otherwise the smallest common rate above it, with a warning).

    Returns
    -------
    times : np.ndarray [shape=(T,), float64, seconds]
        Frame times relative to the first row, increasing.
    values : np.ndarray [shape=(T, C), float64]
        Channel values (blend-shape weights, normally in [0, 1]).
    channels : tuple of str
        The names of the columns of ``values`` (ARKit PascalCase).

    Raises
    ------
    DataError
        Missing or duplicate columns, a bad timecode, a non-numeric or
        non-finite value, times that do not increase, an empty file.
    """
    path = Path(path)
    table = _read_rows(path)
    header = table.header
    if not is_livelink_header(header):
        raise DataError(
            f"{path}: not a Live Link Face CSV: the first column is {header[0]!r}, "
            f"expected 'Timecode'"
        )
    names = [normalise_channel_name(h) for h in header]
    data_columns = [
        i for i, n in enumerate(names) if i > 0 and n.lower() not in _COUNT_COLUMNS
    ]
    columns, selected = _select_columns(path, names, data_columns, channels, arkit_default=True)
    timecodes = [line.split(",", 1)[0].strip().strip('"') for line in table.lines]
    times = _timecodes_to_seconds(path, timecodes, table.numbers, fps)
    values = _parse_values(path, table, columns, selected)
    return times, values, selected


def read_time_csv(
    path: str | os.PathLike,
    *,
    channels: Sequence[str] | None = None,
) -> tuple[np.ndarray, np.ndarray, tuple[str, ...]]:
    """Read a plain frames CSV: a ``time`` column then one column per channel.

    The first column is ``time`` (or ``t``, ``time_s``, ``seconds``) in
    seconds, or ``time_ms`` in milliseconds. Times are kept as they are
    (not made relative to the first row). Channel names are normalised
    with :func:`normalise_channel_name`; non-ARKit names are kept.

    Parameters
    ----------
    path : path-like
    channels : sequence of str, optional
        Channels to return, in this order. Default: every column after the
        time, in file order.

    Returns
    -------
    times : np.ndarray [shape=(T,), float64, seconds]
    values : np.ndarray [shape=(T, C), float64]
    channels : tuple of str

    Raises
    ------
    DataError
        As :func:`read_livelink_csv`.
    """
    path = Path(path)
    table = _read_rows(path)
    header = table.header
    scale = _TIME_COLUMNS.get(header[0].strip().lower())
    if scale is None:
        raise DataError(
            f"{path}: the first column is {header[0]!r}: expected 'time' (seconds) or "
            f"'time_ms', or a Live Link Face 'Timecode'"
        )
    names = [normalise_channel_name(h) for h in header]
    columns, selected = _select_columns(
        path, names, list(range(1, len(names))), channels, arkit_default=False
    )
    times = _parse_values(path, table, [0], (header[0].strip(),))[:, 0] * scale
    _check_increasing(path, times, table.numbers)
    values = _parse_values(path, table, columns, selected)
    return times, values, selected


def read_capture_csv(
    path: str | os.PathLike,
    *,
    channels: Sequence[str] | None = None,
    fps: float | None = None,
) -> tuple[np.ndarray, np.ndarray, tuple[str, ...]]:
    """Read either a Live Link Face CSV or a plain ``time`` CSV, by its header.

    Same returns as :func:`read_livelink_csv`; *fps* only applies to Live
    Link Face files.
    """
    path = Path(path)
    header = _read_header(path)
    if is_livelink_header(header):
        return read_livelink_csv(path, channels=channels, fps=fps)
    return read_time_csv(path, channels=channels)


def write_livelink_csv(
    path: str | os.PathLike,
    times: np.ndarray,
    values: np.ndarray,
    channels: Sequence[str],
    *,
    fps: float,
) -> None:
    """Write a Live Link Face CSV (for round trips and tests).

    Parameters
    ----------
    path : path-like
    times : np.ndarray [shape=(T,), seconds]
        Frame times, increasing, from 0; written as timecodes at *fps*
        (the sub-frame keeps times that fall between frames).
    values : np.ndarray [shape=(T, C)]
    channels : sequence of str
        Column names (normalised to ARKit PascalCase on writing).
    fps : float
        Timecode rate; a whole number of frames a second.
    """
    times = np.asarray(times, dtype=np.float64)
    values = np.asarray(values, dtype=np.float64)
    if values.ndim != 2 or times.shape != (values.shape[0],) or values.shape[1] != len(channels):
        raise DataError(
            f"{path}: times {times.shape}, values {values.shape} and {len(channels)} channels "
            f"do not match"
        )
    if not float(fps).is_integer() or fps <= 0:
        raise DataError(f"{path}: fps must be a positive whole number, got {fps!r}")
    rate = int(fps)
    out = io.StringIO()
    names = [normalise_channel_name(c) for c in channels]
    out.write(",".join(["Timecode", "BlendshapeCount", *names]) + "\n")
    count = str(len(names))
    for t, row in zip(times, values):
        # Work in thousandths of a frame so that rounding never yields
        # a sub-frame of 1000.
        milli = int(round(float(t) * rate * 1000.0))
        frames_total, sub = divmod(milli, 1000)
        seconds_total, frame = divmod(frames_total, rate)
        minutes_total, seconds = divmod(seconds_total, 60)
        hours, minutes = divmod(minutes_total, 60)
        code = f"{hours:02d}:{minutes:02d}:{seconds:02d}:{frame:02d}.{sub:03d}"
        out.write(",".join([code, count, *(f"{v:.6f}" for v in row)]) + "\n")
    Path(path).write_text(out.getvalue(), encoding="utf-8")


# --- helpers -----------------------------------------------------------------


def _read_text(path: Path) -> str:
    try:
        return path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise DataError(f"{path}: no such file") from None
    except UnicodeDecodeError as error:
        raise DataError(f"{path}: not a UTF-8 text file ({error.reason})") from None
    except OSError as error:
        raise DataError(f"{path}: cannot read: {error.strerror or error}") from None


def _read_header(path: Path) -> list[str]:
    try:
        with path.open(encoding="utf-8-sig", newline="") as handle:
            header = next(csv.reader(handle), None)
    except FileNotFoundError:
        raise DataError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError, csv.Error) as error:
        raise DataError(f"{path}: cannot read the header: {error}") from None
    if not header:
        raise DataError(f"{path}: empty file (no header row)")
    return header


class _Table:
    """A CSV file split into its header and data lines (blank lines dropped)."""

    __slots__ = ("header", "lines", "numbers")

    def __init__(self, header: list[str], lines: list[str], numbers: list[int]) -> None:
        self.header = header
        self.lines = lines  # data lines, text
        self.numbers = numbers  # their 1-based line numbers in the file


def _read_rows(path: Path) -> _Table:
    text = _read_text(path)
    all_lines = text.splitlines()
    numbered = [(n, line) for n, line in enumerate(all_lines, start=1) if line.strip()]
    if not numbered:
        raise DataError(f"{path}: empty file (no header row)")
    try:
        header = next(csv.reader([numbered[0][1]]))
        rows = [next(csv.reader([line])) for _, line in numbered[1:]] if '"' in text else None
    except csv.Error as error:
        raise DataError(f"{path}: malformed CSV: {error}") from None
    body = numbered[1:]
    if not body:
        raise DataError(f"{path}: no data rows after the header")
    width = len(header)
    # Without quotes a field count is a comma count: cheap enough for every row.
    widths = [len(r) for r in rows] if rows is not None else [l.count(",") + 1 for _, l in body]
    for (number, _), found in zip(body, widths):
        if found != width:
            raise DataError(
                f"{path}: line {number} has {found} fields, the header has {width} "
                f"(truncated or malformed row)"
            )
    return _Table(header, [l for _, l in body], [n for n, _ in body])


def _select_columns(
    path: Path,
    names: list[str],
    data_columns: list[int],
    channels: Sequence[str] | None,
    *,
    arkit_default: bool,
) -> tuple[list[int], tuple[str, ...]]:
    index: dict[str, int] = {}
    for i in data_columns:
        if names[i] in index:
            raise DataError(f"{path}: column {names[i]!r} appears twice (after normalising names)")
        index[names[i]] = i
    if channels is None:
        if arkit_default:
            selected = tuple(n for n in ARKIT_NAMES if n in index)
            ignored = [n for n in index if n not in _ARKIT_SET]
            if ignored:
                logger.debug("%s: not blend shapes, not read: %s", path, ", ".join(ignored))
        else:
            selected = tuple(names[i] for i in data_columns)
        if not selected:
            raise DataError(f"{path}: no channel columns in the header")
    else:
        if isinstance(channels, str):
            raise DataError(f"channels must be a sequence of names, not the string {channels!r}")
        selected = tuple(normalise_channel_name(c) for c in channels)
        missing = [c for c in selected if c not in index]
        if missing:
            raise DataError(
                f"{path}: missing columns {', '.join(missing)} "
                f"(the file has {len(index)} channels: {', '.join(list(index)[:8])}"
                f"{', ...' if len(index) > 8 else ''})"
            )
    return [index[c] for c in selected], selected


def _parse_values(
    path: Path, table: _Table, columns: list[int], names: Sequence[str]
) -> np.ndarray:
    try:
        # numpy's C parser: several times faster than float() per cell.
        values = np.loadtxt(
            table.lines,
            delimiter=",",
            usecols=columns,
            dtype=np.float64,
            ndmin=2,
            comments=None,
            quotechar='"',
        )
    except ValueError:
        values = None
    if values is None or not (np.isfinite(values).all() and np.abs(values).max(initial=0.0) <= MAX_CAPTURE_VALUE):
        # Slow path only to name the first bad cell.
        for k, number in enumerate(table.numbers):
            row = next(csv.reader([table.lines[k]]))
            for i, name in zip(columns, names):
                try:
                    value = float(row[i])
                except ValueError:
                    raise DataError(
                        f"{path}: line {number}, column {name!r}: not a number: {row[i]!r}"
                    ) from None
                if not math.isfinite(value):
                    raise DataError(f"{path}: line {number}, column {name!r}: value is {row[i]!r}")
                if abs(value) > MAX_CAPTURE_VALUE:
                    raise DataError(
                        f"{path}: line {number}, column {name!r}: {row[i]!r} is not a blend weight "
                        f"(|value| <= {MAX_CAPTURE_VALUE:g}; weights are 0-1)"
                    )
        raise DataError(f"{path}: cannot parse the values")  # pragma: no cover
    return values.reshape(len(table.lines), len(columns))


def _infer_rate(path: Path, whole_seconds: np.ndarray, frames: np.ndarray) -> float:
    largest = int(frames.max())
    # A second boundary inside the capture shows the rate: the frame number
    # restarts while the seconds advance.
    if (np.diff(whole_seconds) != 0).any():
        return float(largest + 1)
    guess = next((r for r in _STANDARD_RATES if r > largest), largest + 1)
    logger.warning(
        "%s: the capture does not cross a second boundary, so its timecode rate is a "
        "guess (%d fps); pass fps= if it is wrong",
        path,
        guess,
    )
    return float(guess)


def _timecode_fields(
    path: Path, timecodes: list[str], numbers: list[int]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(whole seconds of the day without the SS part, SS, frame + sub-frame)."""
    fields = None
    try:
        # "HH:MM:SS:FF.mmm" -> "HH,MM,SS,FF.mmm": numpy's parser then reads
        # FF.mmm as frame plus sub-frame fraction, far faster than a regex.
        fields = np.loadtxt(
            [t.replace(":", ",").replace(";", ",") for t in timecodes],
            delimiter=",",
            dtype=np.float64,
            ndmin=2,
            comments=None,
        )
    except ValueError:
        fields = None
    if fields is not None and fields.shape[1] == 4:
        hms = fields[:, :3]
        ok = (
            np.isfinite(fields).all()
            and (hms == np.floor(hms)).all()
            and (fields >= 0).all()
            and (fields[:, 1:3] < 60).all()
        )
        if ok:
            return fields[:, 0] * 3600.0 + fields[:, 1] * 60.0, fields[:, 2], fields[:, 3]
    for number, text in zip(numbers, timecodes):
        match = _TIMECODE.match(text)
        if match is None or int(match.group(2)) > 59 or int(match.group(3)) > 59:
            raise DataError(
                f"{path}: line {number}: bad timecode {text!r}: expected HH:MM:SS:FF.mmm"
            )
    raise DataError(f"{path}: bad timecodes")  # pragma: no cover - the loop names the line


def _timecodes_to_seconds(
    path: Path, timecodes: list[str], numbers: list[int], fps: float | None
) -> np.ndarray:
    whole, seconds, frames = _timecode_fields(path, timecodes, numbers)
    frame_numbers = np.floor(frames)
    if fps is None:
        rate = _infer_rate(path, whole + seconds, frame_numbers)
    else:
        rate = float(fps)
        if not math.isfinite(rate) or rate <= 0:
            raise DataError(f"fps must be a positive number, got {fps!r}")
    too_big = np.flatnonzero(frame_numbers >= rate)
    if too_big.size:
        k = int(too_big[0])
        raise DataError(
            f"{path}: line {numbers[k]}: timecode {timecodes[k]!r} has frame "
            f"{int(frame_numbers[k])}, not below the rate of {rate:g} fps"
        )
    seconds_of_day = whole + seconds + frames / rate
    # A capture running past midnight: the timecode wraps to 00:00:00:00.
    wraps = np.diff(seconds_of_day) < -12 * 3600
    if wraps.any():
        seconds_of_day[1:] += np.cumsum(wraps) * 86400.0
    times = seconds_of_day - seconds_of_day[0]
    _check_increasing(path, times, numbers, timecodes)
    return times


def _check_increasing(
    path: Path, times: np.ndarray, numbers: list[int], labels: list[str] | None = None
) -> None:
    steps = np.diff(times)
    bad = np.flatnonzero(~(steps > 0))
    if bad.size:
        k = int(bad[0]) + 1
        shown = labels[k] if labels is not None else repr(float(times[k]))
        raise DataError(
            f"{path}: line {numbers[k]}: time {shown} does not come after the previous row's "
            f"(times must increase)"
        )
