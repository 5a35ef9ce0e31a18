"""Text messages filled in by a kernel: :class:`TextTemplate`.

The WebSocket frames of many streams are one JSON text a tick, some 50,000
numbers between constant pieces; joining that many Python strings cost
about 3 us per stream and tick. A template holds the constant pieces and a
table of the numbers' texts as bytes, and :meth:`TextTemplate.fill` copies
them into one buffer with a numba kernel (:mod:`._text`). The text is the
same, byte for byte, as joining the strings.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from ..errors import DamLiveError
from ._text import _join_text

__all__ = ["TextTable", "TextTemplate", "SEQ", "TIME", "VALUE"]

#: Slot kinds: the sequence number, a stream's time, a value from the table.
SEQ, TIME, VALUE = 0, 1, 2


def _utf8(text: str, what: str) -> bytes:
    try:
        return text.encode("utf-8")
    except UnicodeEncodeError:  # a lone surrogate
        raise DamLiveError(f"{what} is not text that UTF-8 can hold: {text[:40]!r}") from None


class TextTable:
    """The texts a value slot can take, as the kernel reads them (build it
    once and share it: a table of 40,000 texts takes a moment).

    Parameters
    ----------
    texts : sequence of str
        At least one.
    """

    def __init__(self, texts: Sequence[str]) -> None:
        encoded = [_utf8(text, "a table text") for text in texts]
        if not encoded:
            raise DamLiveError("the table of texts is empty")
        self.width = max(len(text) for text in encoded)
        self.lengths = np.array([len(text) for text in encoded], dtype=np.int64)
        # Every text padded to the widest, then reshaped: one row per text.
        padded = b"".join(text.ljust(self.width, b"\0") for text in encoded)
        self.bytes = np.frombuffer(bytearray(padded), dtype=np.uint8).reshape(len(encoded), max(self.width, 1))

    def __len__(self) -> int:
        return len(self.lengths)


class TextTemplate:
    """Constant pieces with slots between them, filled from a table of texts.

    Parameters
    ----------
    pieces : sequence of str
        ``len(slots) + 1`` constant pieces: piece i comes before slot i,
        the last one after every slot.
    slots : sequence of (kind, index)
        :data:`SEQ` (index unused), :data:`TIME` (index: which of the time
        texts given to :meth:`fill`) or :data:`VALUE` (index: which of the
        rows given to :meth:`fill`).
    table : TextTable
        The texts a value slot can take.

    Every text is copied as its UTF-8 bytes, and the whole decoded once.

    Raises
    ------
    DamLiveError
        Pieces and slots that do not fit, an unknown kind, a negative
        index, text UTF-8 cannot hold.
    """

    def __init__(self, pieces: Sequence[str], slots: Sequence[tuple[int, int]], table: TextTable) -> None:
        if len(pieces) != len(slots) + 1:
            raise DamLiveError(f"{len(slots)} slots need {len(slots) + 1} pieces, got {len(pieces)}")
        encoded = [_utf8(piece, "a piece") for piece in pieces]
        self._consts = np.frombuffer(b"".join(encoded), dtype=np.uint8).copy()
        self._const_starts = np.concatenate(([0], np.cumsum([len(p) for p in encoded]))).astype(np.int64)
        self._kinds = np.array([kind for kind, _ in slots], dtype=np.int8).reshape(-1)
        self._indices = np.array([index for _, index in slots], dtype=np.int64).reshape(-1)
        if np.any((self._kinds < SEQ) | (self._kinds > VALUE)) or np.any(self._indices < 0):
            raise DamLiveError("slot kinds must be SEQ, TIME or VALUE, with indices >= 0")
        if not isinstance(table, TextTable):
            raise DamLiveError(f"table must be a TextTable, got {type(table).__name__}")
        self._table, self._lengths, width = table.bytes, table.lengths, table.width
        values = self._kinds == VALUE
        self._n_values = int(np.max(self._indices[values]) + 1) if values.any() else 0
        times = self._kinds == TIME
        self._n_times = int(np.max(self._indices[times]) + 1) if times.any() else 0
        self._time_slots = self._indices[times]
        self._n_seq = int(np.count_nonzero(self._kinds == SEQ))
        self._fixed = int(self._consts.size) + int(np.count_nonzero(values)) * width

    @property
    def n_values(self) -> int:
        """How many rows :meth:`fill` needs (the largest value index + 1)."""
        return self._n_values

    @property
    def n_times(self) -> int:
        """How many time texts :meth:`fill` needs."""
        return self._n_times

    def fill(self, rows: np.ndarray, times: Sequence[str], seq: str) -> str:
        """The text with every slot filled.

        Parameters
        ----------
        rows : np.ndarray [shape=(n_values,), integer]
            Value i's text is ``table[rows[i]]``.
        times : sequence of str [len n_times]
            The time texts.
        seq : str
            The sequence number's text.

        Raises
        ------
        DamLiveError
            Too few rows or times, a row outside the table, text UTF-8 cannot hold.
        """
        rows = np.ascontiguousarray(rows, dtype=np.int64)
        if rows.ndim != 1 or rows.size < self._n_values:
            raise DamLiveError(f"{self._n_values} value rows needed, got shape {rows.shape}")
        if rows.size and not (0 <= int(rows.min()) and int(rows.max()) < len(self._lengths)):
            raise DamLiveError(f"value rows must index the table of {len(self._lengths)} texts")
        if len(times) < self._n_times:
            raise DamLiveError(f"{self._n_times} time texts needed, got {len(times)}")
        joined = "".join(times)
        data = _utf8(joined, "a time text")
        if len(data) == len(joined):  # ASCII (numbers are): a character is a byte
            sizes = [len(text) for text in times]
        else:
            sizes = [len(_utf8(text, "a time text")) for text in times]
        time_starts = np.zeros(len(sizes) + 1, dtype=np.int64)
        np.cumsum(sizes, out=time_starts[1:])
        # bytearrays: the kernel's signature takes writable arrays
        seq_bytes = np.frombuffer(bytearray(_utf8(seq, "the seq text")), dtype=np.uint8)
        spans = time_starts[self._time_slots + 1] - time_starts[self._time_slots]
        size = self._fixed + int(spans.sum()) + self._n_seq * seq_bytes.size
        out = np.empty(size, dtype=np.uint8)
        times_flat = np.frombuffer(bytearray(data), dtype=np.uint8)
        n = _join_text(self._consts, self._const_starts, self._kinds, self._indices, rows, self._table,
                       self._lengths, times_flat, time_starts, seq_bytes, out)
        return out[:n].tobytes().decode("utf-8")
