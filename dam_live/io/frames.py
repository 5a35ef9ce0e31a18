"""Frame files: the output of ``dam-live synth``.

- CSV: a header ``time,<channel>,...`` then one row per frame; time in
  seconds.
- JSON Lines: one object per frame, ``{"time": t, "weights": {name: value}}``.

The format is chosen by the file extension (``.csv``, ``.jsonl`` / ``.ndjson``
/ ``.json``).
"""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import IO, Sequence

import numpy as np

from ..errors import DataError
from .livelink import read_time_csv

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
    """Read a ``time,<channel>...`` CSV: returns (times (T,), values (T, C), channels).

    The reader is :func:`dam_live.io.livelink.read_time_csv` (one parser for
    every capture CSV); this name is the inverse of :func:`write_frames`.
    """
    return read_time_csv(path)
