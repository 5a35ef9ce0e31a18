"""Phoneme JSON Lines: the input format of ``dam-live synth``.

One object per line, times in seconds::

    {"phoneme": "AA", "start": 0.12, "end": 0.20}

``end`` may be omitted for onset-only streams. Blank lines and lines
starting with ``#`` are ignored. Phonemes are converted to the canonical
inventory (ARPAbet with stress digits and silence aliases are accepted).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import IO, Iterable

from ..errors import DamLiveError, DataError
from ..events import PhonemeEvent
from ..phonemes import PhonemeMapper

__all__ = ["parse_phoneme_line", "read_phoneme_jsonl", "write_phoneme_jsonl"]


def parse_phoneme_line(line: str, *, mapper: PhonemeMapper | None = None) -> PhonemeEvent | None:
    """Parse one JSON Lines record; ``None`` for a blank or comment line.

    Raises
    ------
    DataError
        If the line is not a JSON object with a phoneme and valid times.
    """
    text = line.strip()
    if not text or text.startswith("#"):
        return None
    try:
        record = json.loads(text)
    except json.JSONDecodeError as error:
        raise DataError(f"not JSON ({error.msg} at column {error.colno})") from None
    except RecursionError:
        raise DataError("not a phoneme event (JSON nested too deeply)") from None
    if not isinstance(record, dict):
        raise DataError(f"expected a JSON object, got {type(record).__name__}")
    missing = [key for key in ("phoneme", "start") if key not in record]
    if missing:
        raise DataError(f"missing field(s) {', '.join(missing)} in {text[:80]!r}")
    mapper = mapper or _STRICT
    try:
        return PhonemeEvent(mapper.canonical(record["phoneme"]), record["start"], record.get("end"))
    except DamLiveError as error:
        raise DataError(str(error)) from None


_STRICT = PhonemeMapper()


def read_phoneme_jsonl(
    source: str | Path | IO[str], *, mapper: PhonemeMapper | None = None
) -> list[PhonemeEvent]:
    """Read phoneme events from a path, ``"-"`` (stdin) or an open text file.

    Raises
    ------
    DataError
        Naming the file and line of the first bad record.
    """
    if isinstance(source, (str, Path)) and str(source) == "-":
        return _read_lines(sys.stdin, "<stdin>", mapper)
    if isinstance(source, (str, Path)):
        path = Path(source)
        try:
            with path.open(encoding="utf-8") as handle:
                return _read_lines(handle, str(path), mapper)
        except OSError as error:
            raise DataError(f"{path}: cannot read ({error.strerror})") from None
        except UnicodeDecodeError as error:
            raise DataError(f"{path}: not phoneme JSON Lines (not UTF-8 text at byte {error.start})") from None
    return _read_lines(source, getattr(source, "name", "<stream>"), mapper)


def _read_lines(handle: Iterable[str], name: str, mapper: PhonemeMapper | None) -> list[PhonemeEvent]:
    events = []
    for number, line in enumerate(handle, start=1):
        try:
            event = parse_phoneme_line(line, mapper=mapper)
        except DataError as error:
            raise DataError(f"{name}, line {number}: {error}") from None
        if event is not None:
            events.append(event)
    return events


def write_phoneme_jsonl(destination: str | Path | IO[str], events: Iterable[PhonemeEvent]) -> None:
    """Write events as JSON Lines (the inverse of :func:`read_phoneme_jsonl`)."""
    lines = []
    for event in events:
        record: dict[str, object] = {"phoneme": event.phoneme, "start": round(event.start, 6)}
        if event.end is not None:
            record["end"] = round(event.end, 6)
        lines.append(json.dumps(record) + "\n")
    if isinstance(destination, (str, Path)):
        Path(destination).write_text("".join(lines), encoding="utf-8")
    else:
        destination.writelines(lines)
