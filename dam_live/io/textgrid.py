"""Praat TextGrid files: the phone alignments of aligners and annotators.

Reads the long ("text file") and short ("short text file") formats Praat
writes, as produced by Montreal Forced Aligner, pocketsphinx's
``pocketsphinx_to_textgrid`` and :mod:`dam_live.sources.align`; UTF-8 (with or
without a byte order mark) and Praat's UTF-16. Writes the long format.

Both formats are the same token stream — numbers, quoted strings (``""``
escapes a quote) and flags such as ``<exists>`` — the long format adds
``name =`` labels and ``[n]`` indices, which the reader skips, as Praat's
own reader does.
"""

from __future__ import annotations

import logging
import math
import os
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Literal

from ..errors import DataError, PhonemeError
from ..events import PhonemeEvent
from ..phonemes import SILENCE, PhonemeMapper, canonical, ipa_to_phonemes

__all__ = ["read_textgrid", "read_phones", "write_textgrid", "phones_from_intervals"]

logger = logging.getLogger(__name__)

Interval = tuple[float, float, str]
PhoneSet = Literal["auto", "arpabet", "ipa"]

# The value tokens of a Praat text file: a quoted string, a flag such as
# <exists>, or a number that is not part of a word or a [n] index. Labels
# ("xmin =", "intervals [1]:") match nothing and are skipped by the scan.
_TOKEN = re.compile(
    r'"((?:[^"]|"")*)"'  # 1: string
    r"|(<[A-Za-z]+>)"  # 2: flag
    r"|(?<![\w\[.])([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)(?![\w\]])"  # 3: number
)
_STRING, _FLAG, _NUMBER = 1, 2, 3
_TIME_TOLERANCE = 1e-6  # seconds: rounding in files written with few digits

# MFA's English IPA model writes a few symbols the generic IPA table reads
# as two phonemes or does not know.
_MFA_IPA = {
    "aj": "AY", "aw": "AW", "ej": "EY", "ow": "OW", "ɔj": "OY", "c": "K",
    "ɟ": "G", "ʋ": "V", "cʰ": "K", "ɑː": "AA", "iː": "IY", "uː": "UW", "ɜː": "ER",
}  # fmt: skip


def read_textgrid(path: str | os.PathLike) -> dict[str, list[Interval]]:
    """Read a TextGrid in long or short text format.

    Parameters
    ----------
    path : path-like

    Returns
    -------
    dict
        Tier name -> list of ``(start, end, text)`` in seconds, in file
        order. Point tiers (TextTier) give ``(time, time, mark)``.

    Raises
    ------
    DataError
        The file is not a TextGrid, is truncated, has a non-number where a
        time belongs, two tiers of the same name, or intervals that run
        backwards or overlap.
    """
    path = Path(path)
    text = _read_text(path)
    if "ooTextFile" not in text[:200]:
        raise DataError(f"{path}: not a Praat text file (no 'File type = \"ooTextFile\"')")
    tokens = _Tokens(path, text)
    if tokens.string("the file type") != "ooTextFile":
        raise DataError(f"{path}: not a Praat text file (no 'File type = \"ooTextFile\"')")
    object_class = tokens.string("the object class")
    if object_class != "TextGrid":
        raise DataError(f"{path}: object class is {object_class!r}, not 'TextGrid'")
    tokens.number("xmin")
    tokens.number("xmax")
    if tokens.flag("tiers? <exists>") != "<exists>":
        return {}
    size = tokens.count("the number of tiers")
    tiers: dict[str, list[Interval]] = {}
    for tier_index in range(1, size + 1):
        kind = tokens.string(f"the class of tier {tier_index}")
        name = tokens.string(f"the name of tier {tier_index}")
        if name in tiers:
            raise DataError(f"{path}: two tiers are named {name!r}")
        tokens.number(f"xmin of tier {name!r}")
        tokens.number(f"xmax of tier {name!r}")
        n = tokens.count(f"the size of tier {name!r}")
        items: list[Interval] = []
        if kind == "IntervalTier":
            for k in range(1, n + 1):
                where = f"interval {k} of {n} of tier {name!r}"
                start = tokens.number(f"xmin of {where}")
                end = tokens.number(f"xmax of {where}")
                label = tokens.string(f"the text of {where}")
                if end < start - _TIME_TOLERANCE:
                    raise DataError(f"{path}: {where} ends ({end}) before it starts ({start})")
                if items and start < items[-1][1] - _TIME_TOLERANCE:
                    raise DataError(
                        f"{path}: {where} starts at {start}, before the previous one ends "
                        f"({items[-1][1]}): intervals overlap or are out of order"
                    )
                items.append((start, end, label))
        elif kind == "TextTier":
            for k in range(1, n + 1):
                where = f"point {k} of {n} of tier {name!r}"
                time = tokens.number(f"the time of {where}")
                items.append((time, time, tokens.string(f"the mark of {where}")))
        else:
            raise DataError(f"{path}: tier {name!r} has unknown class {kind!r}")
        tiers[name] = items
    return tiers


def read_phones(
    path: str | os.PathLike,
    *,
    tier: str = "phones",
    mapper: PhonemeMapper | None = None,
    phone_set: PhoneSet = "auto",
) -> list[PhonemeEvent]:
    """Read the phone tier of a TextGrid as canonical phoneme events.

    Labels may be ARPAbet in any case with or without stress digits (MFA's
    ARPA models, pocketsphinx, ours) or IPA (MFA's ``english_mfa`` model);
    an IPA label that spells several phonemes shares its interval equally.
    A tier is read as IPA when any label has a non-ASCII character
    (``phone_set="auto"``), so a stray ASCII label such as ``"xx"`` in an
    ARPAbet tier is an error, not IPA.
    Silence labels (``""``, ``sil``, ``sp``, ``spn``, ``<sil>``) become
    ``"sil"``, gaps between intervals are silence, and adjacent silences
    are merged. Zero-length intervals are dropped with a logged warning.

    Parameters
    ----------
    path : path-like
    tier : str, default "phones"
        The tier name. If absent, a single tier whose name ends with it
        (MFA's ``"speaker - phones"``) is used.
    mapper : PhonemeMapper, optional
        Policy for unknown labels. Default: an unknown label raises.
    phone_set : {"auto", "arpabet", "ipa"}, default "auto"
        How labels are read (see above).

    Returns
    -------
    list of PhonemeEvent
        In time order, each with an end.

    Raises
    ------
    DataError
        The file is malformed, has no such tier, or (without a fallback
        mapper) has an unknown phoneme label.
    """
    path = Path(path)
    tiers = read_textgrid(path)
    intervals = _find_tier(path, tiers, tier)
    try:
        return phones_from_intervals(
            intervals, mapper=mapper, phone_set=phone_set, source=str(path)
        )
    except PhonemeError as error:
        raise DataError(f"{path}: {error}") from error


def phones_from_intervals(
    intervals: Sequence[Interval],
    *,
    mapper: PhonemeMapper | None = None,
    phone_set: PhoneSet = "auto",
    source: str = "intervals",
) -> list[PhonemeEvent]:
    """Canonical phoneme events from ``(start, end, label)`` intervals.

    The pure core of :func:`read_phones` (same rules); *source* names the
    origin in messages.

    Raises
    ------
    PhonemeError
        An unknown label (without a fallback *mapper*); the message names
        the interval.
    """
    if phone_set not in ("auto", "arpabet", "ipa"):
        raise PhonemeError(f"phone_set must be 'auto', 'arpabet' or 'ipa', got {phone_set!r}")
    ipa = phone_set == "ipa" or (phone_set == "auto" and _is_ipa(intervals))
    events: list[PhonemeEvent] = []
    dropped = 0
    previous_end: float | None = None

    def push(phoneme: str, start: float, end: float) -> None:
        if events and phoneme == SILENCE and events[-1].phoneme == SILENCE:
            events[-1] = PhonemeEvent(SILENCE, events[-1].start, end)
        else:
            events.append(PhonemeEvent(phoneme, start, end))

    for k, (start, end, label) in enumerate(intervals, start=1):
        if not end > start:
            dropped += 1
            continue
        if previous_end is not None and start > previous_end + _TIME_TOLERANCE:
            push(SILENCE, previous_end, start)
        elif previous_end is not None:
            start = previous_end  # close rounding gaps so events abut
            if not end > start:
                dropped += 1
                continue
        try:
            phones = _label_to_phonemes(label, mapper, ipa)
        except PhonemeError as error:
            raise PhonemeError(
                f"interval {k} ({start:g}-{end:g} s): unknown phoneme {label!r}: {error}"
            ) from None
        step = (end - start) / len(phones)
        for j, phoneme in enumerate(phones):
            push(phoneme, start + j * step, end if j == len(phones) - 1 else start + (j + 1) * step)
        previous_end = end
    if dropped:
        logger.warning("%s: dropped %d zero-length phone interval(s)", source, dropped)
    return events


def write_textgrid(
    path: str | os.PathLike,
    tiers: Mapping[str, Sequence[Interval]],
    *,
    xmin: float,
    xmax: float,
) -> None:
    """Write interval tiers as a TextGrid in Praat's long text format.

    Parameters
    ----------
    path : path-like
    tiers : mapping
        Tier name -> ``(start, end, text)`` intervals in seconds, in time
        order. Gaps (and the spans before the first and after the last
        interval) are filled with empty intervals, as Praat requires.
    xmin, xmax : float
        The time span of the grid, seconds.

    Raises
    ------
    DataError
        Intervals out of order, overlapping, or outside [xmin, xmax].
    """
    path = Path(path)
    if not (math.isfinite(xmin) and math.isfinite(xmax) and xmax > xmin):
        raise DataError(f"{path}: xmin ({xmin!r}) and xmax ({xmax!r}) must be finite, xmin < xmax")
    lines = [
        'File type = "ooTextFile"',
        'Object class = "TextGrid"',
        "",
        f"xmin = {_number(xmin)}",
        f"xmax = {_number(xmax)}",
        "tiers? <exists>",
        f"size = {len(tiers)}",
        "item []:",
    ]
    for tier_index, (name, intervals) in enumerate(tiers.items(), start=1):
        filled = _fill_gaps(path, name, intervals, xmin, xmax)
        lines += [
            f"    item [{tier_index}]:",
            '        class = "IntervalTier"',
            f"        name = {_quote(name)}",
            f"        xmin = {_number(xmin)}",
            f"        xmax = {_number(xmax)}",
            f"        intervals: size = {len(filled)}",
        ]
        for k, (start, end, label) in enumerate(filled, start=1):
            lines += [
                f"        intervals [{k}]:",
                f"            xmin = {_number(start)}",
                f"            xmax = {_number(end)}",
                f"            text = {_quote(label)}",
            ]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


# --- helpers -----------------------------------------------------------------


class _Tokens:
    """The values of a Praat text file in order, labels and indices skipped."""

    def __init__(self, path: Path, text: str) -> None:
        self.path = path
        self._tokens = [(m.lastindex, m.group(m.lastindex)) for m in _TOKEN.finditer(text)]
        self._next_index = 0

    def _next(self, what: str, kind: int, expected: str) -> str:
        index = self._next_index
        if index >= len(self._tokens):
            raise DataError(f"{self.path}: truncated: the file ends before {what}")
        found_kind, value = self._tokens[index]
        if found_kind != kind:
            shown = f'"{value}"' if found_kind == _STRING else value
            raise DataError(f"{self.path}: expected {expected} for {what}, got {shown}")
        self._next_index = index + 1
        return value

    def string(self, what: str) -> str:
        return self._next(what, _STRING, "a quoted string").replace('""', '"')

    def number(self, what: str) -> float:
        return float(self._next(what, _NUMBER, "a number"))

    def count(self, what: str) -> int:
        value = self.number(what)
        if value < 0 or not value.is_integer():
            raise DataError(f"{self.path}: {what} must be a whole number, got {value!r}")
        return int(value)

    def flag(self, what: str) -> str:
        return self._next(what, _FLAG, "a flag such as <exists>")


def _read_text(path: Path) -> str:
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise DataError(f"{path}: no such file") from None
    except OSError as error:
        raise DataError(f"{path}: cannot read: {error.strerror or error}") from None
    # Praat writes UTF-16 (with a byte order mark) when a label is not ASCII.
    if raw.startswith((b"\xff\xfe", b"\xfe\xff")):
        encoding = "utf-16"
    else:
        encoding = "utf-8-sig"
    try:
        return raw.decode(encoding)
    except UnicodeDecodeError as error:
        raise DataError(f"{path}: not a UTF-8 or UTF-16 text file ({error.reason})") from None


def _find_tier(path: Path, tiers: dict[str, list[Interval]], name: str) -> list[Interval]:
    if name in tiers:
        return tiers[name]
    suffixed = [t for t in tiers if t.lower().endswith(name.lower())]
    if len(suffixed) == 1:
        return tiers[suffixed[0]]
    raise DataError(
        f"{path}: no tier named {name!r} (tiers: {', '.join(map(repr, tiers)) or 'none'})"
    )


def _is_ipa(intervals: Sequence[Interval]) -> bool:
    # ARPAbet and the silence aliases are ASCII; MFA's IPA phone sets are
    # not (ɪ, ə, ɹ, ...). A whole tier is one or the other.
    return any(not label.isascii() for _, _, label in intervals)


def _label_to_phonemes(label: str, mapper: PhonemeMapper | None, ipa: bool) -> list[str]:
    try:
        return [canonical(label)]
    except PhonemeError:
        pass
    if ipa:
        stripped = label.strip()
        if stripped in _MFA_IPA:
            return [_MFA_IPA[stripped]]
        try:
            phones = ipa_to_phonemes(stripped)
        except PhonemeError:
            phones = []
        if phones:
            return phones
    if mapper is None:
        return [canonical(label)]  # raises the standard message
    return [mapper.canonical(label)]


def _fill_gaps(
    path: Path, name: str, intervals: Sequence[Interval], xmin: float, xmax: float
) -> list[Interval]:
    filled: list[Interval] = []
    cursor = xmin
    for k, item in enumerate(intervals, start=1):
        try:
            start, end, label = float(item[0]), float(item[1]), str(item[2])
        except (TypeError, ValueError, IndexError):
            raise DataError(f"{path}: tier {name!r} item {k} is not (start, end, text): {item!r}")
        if not (math.isfinite(start) and math.isfinite(end) and end > start):
            raise DataError(f"{path}: tier {name!r} interval {k}: bad times {start!r}-{end!r}")
        if start < cursor - _TIME_TOLERANCE or end > xmax + _TIME_TOLERANCE:
            raise DataError(
                f"{path}: tier {name!r} interval {k} ({start:g}-{end:g}) overlaps the previous "
                f"one or lies outside {xmin:g}-{xmax:g}"
            )
        if start > cursor + _TIME_TOLERANCE:
            filled.append((cursor, start, ""))
        filled.append((max(start, cursor), min(end, xmax), label))
        cursor = min(end, xmax)
    if cursor < xmax - _TIME_TOLERANCE:
        filled.append((cursor, xmax, ""))
    return filled


def _number(value: float) -> str:
    text = f"{value:.6f}".rstrip("0").rstrip(".")
    return "0" if text in ("-0", "") else text


def _quote(text: str) -> str:
    return '"' + text.replace('"', '""') + '"'
