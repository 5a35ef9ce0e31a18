"""The text kernel: a message's bytes from its constant pieces and its slots.

Private: :class:`dam_live.kernels.text.TextTemplate` checks every index it
is given before calling it (numba does not check bounds).
"""

from __future__ import annotations

from numba import njit

_JOIN_SIGNATURE = (
    "int64(uint8[::1], int64[::1], int8[::1], int64[::1], int64[::1], uint8[:, ::1], int64[::1], "
    "uint8[::1], int64[::1], uint8[::1], uint8[::1])"
)


@njit(_JOIN_SIGNATURE, cache=True)
def _join_text(consts, const_starts, kinds, indices, rows, table, lengths, times, time_starts, seq, out):
    """Write constant piece i, then slot i, for every slot, then the last
    piece, into *out*; return the bytes written. A slot of kind 2 is value
    ``rows[indices[i]]`` of *table* (``lengths`` bytes of its row), kind 1
    the time text ``indices[i]`` (``times[time_starts[k]:time_starts[k + 1]]``),
    kind 0 the *seq* text."""
    n = 0
    n_slots = kinds.shape[0]
    for i in range(n_slots + 1):
        for b in range(const_starts[i], const_starts[i + 1]):
            out[n] = consts[b]
            n += 1
        if i == n_slots:
            break
        kind = kinds[i]
        if kind == 2:
            r = rows[indices[i]]
            for b in range(lengths[r]):
                out[n] = table[r, b]
                n += 1
        elif kind == 1:
            k = indices[i]
            for b in range(time_starts[k], time_starts[k + 1]):
                out[n] = times[b]
                n += 1
        else:
            for b in range(seq.shape[0]):
                out[n] = seq[b]
                n += 1
    return n
