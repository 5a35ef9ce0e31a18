"""Frame files: the output of ``dam-live synth``.

- CSV: a header ``time,<channel>,...`` then one row per frame; time in
  seconds.
- JSON Lines: one object per frame, ``{"time": t, "weights": {name: value}}``.

The format is chosen by the file extension (``.csv``, ``.jsonl`` / ``.ndjson``
/ ``.json``).
"""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path
from typing import IO, Sequence

import numpy as np

from ..errors import DataError

__all__ = ["frame_format_for", "write_frames", "read_frames_csv"]

_JSONL_SUFFIXES = {".jsonl", ".ndjson", ".json"}


def frame_format_for(path: str | Path) -> str:
    """``"csv"`` or ``"jsonl"`` for an output path, by extension."""
    suffix = Path(path).suffix.lower()
    if suffix == ".csv":
        return "csv"
    if suffix in _JSONL_SUFFIXES:
        return "jsonl"
    raise DataError(f"{path}: unknown frame file extension {suffix!r}; use .csv or .jsonl")


def write_frames(
    destination: str | Path | IO[str],
    times: np.ndarray,
    values: np.ndarray,
    channels: Sequence[str],
    *,
    fmt: str = "csv",
    decimals: int = 6,
) -> None:
    """Write frames.

    Parameters
    ----------
    destination : path or text file
    times : np.ndarray [shape=(T,), seconds]
    values : np.ndarray [shape=(T, C)]
    channels : sequence of C names
    fmt : {"csv", "jsonl"}
    decimals : int
        Digits after the point for the weights.
    """
    values = np.asarray(values, dtype=np.float64)
    if values.shape != (len(times), len(channels)):
        raise DataError(
            f"frames: values shape {values.shape} does not match {len(times)} times x {len(channels)} channels"
        )
    if isinstance(destination, (str, Path)):
        with Path(destination).open("w", encoding="utf-8", newline="") as handle:
            _write(handle, times, values, channels, fmt, decimals)
    else:
        _write(destination, times, values, channels, fmt, decimals)


def _write(handle: IO[str], times, values, channels, fmt: str, decimals: int) -> None:
    if fmt == "csv":
        buffer = io.StringIO()
        buffer.write(",".join(["time", *channels]) + "\n")
        table = np.column_stack([np.asarray(times, dtype=np.float64), np.round(values, decimals)])
        np.savetxt(buffer, table, delimiter=",", fmt=["%.6f"] + [f"%.{decimals}f"] * len(channels))
        handle.write(buffer.getvalue())
    elif fmt == "jsonl":
        rounded = np.round(values, decimals)
        for t, row in zip(times, rounded):
            record = {"time": round(float(t), 6), "weights": dict(zip(channels, row.tolist()))}
            handle.write(json.dumps(record) + "\n")
    else:
        raise DataError(f"unknown frame format {fmt!r}; use 'csv' or 'jsonl'")


def read_frames_csv(path: str | Path) -> tuple[np.ndarray, np.ndarray, tuple[str, ...]]:
    """Read a ``time,<channel>...`` CSV: returns (times (T,), values (T, C), channels)."""
    path = Path(path)
    try:
        with path.open(encoding="utf-8", newline="") as handle:
            rows = list(csv.reader(handle))
    except OSError as error:
        raise DataError(f"{path}: cannot read ({error.strerror})") from None
    if not rows or not rows[0] or rows[0][0].strip().lower() != "time":
        raise DataError(f"{path}: the first column of the header must be 'time'")
    channels = tuple(name.strip() for name in rows[0][1:])
    try:
        table = np.array([[float(x) for x in row] for row in rows[1:] if row], dtype=np.float64)
    except ValueError as error:
        raise DataError(f"{path}: non-numeric value ({error})") from None
    if table.size == 0:
        raise DataError(f"{path}: no frames")
    if table.shape[1] != len(channels) + 1:
        raise DataError(f"{path}: rows have {table.shape[1]} columns, header has {len(channels) + 1}")
    if not np.all(np.isfinite(table)):
        raise DataError(f"{path}: NaN or infinite values")
    if np.any(np.diff(table[:, 0]) <= 0):
        raise DataError(f"{path}: times must increase")
    return table[:, 0], table[:, 1:], channels
