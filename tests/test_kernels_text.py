"""The text kernel (dam_live.kernels.text) against joining the strings in Python."""

from __future__ import annotations

import numpy as np
import pytest

from dam_live.errors import DamLiveError
from dam_live.kernels.text import SEQ, TIME, VALUE, TextTable, TextTemplate


def _joined(pieces, slots, table, rows, times, seq):
    """The reference: the same text, by str.join."""
    texts = [seq if kind == SEQ else times[index] if kind == TIME else table[rows[index]] for kind, index in slots]
    out = [pieces[0]]
    for text, piece in zip(texts, pieces[1:]):
        out += [text, piece]
    return "".join(out)


def test_fill_equals_joining_the_strings(rng):
    table = ["0.0", "-1.5", "0.25", "あ", ""]  # any texts, UTF-8 and empty ones too
    for trial in range(20):
        n_values, n_times = int(rng.integers(0, 30)), int(rng.integers(0, 4))
        slots = [(SEQ, 0)] + [(TIME, int(k)) for k in rng.integers(0, max(n_times, 1), n_times)]
        slots += [(VALUE, int(k)) for k in rng.permutation(n_values)] + [(SEQ, 0)]
        pieces = [rng.choice(["", ",", '"k":', "ストリーム", '{"x":['], 1)[0] for _ in range(len(slots) + 1)]
        rows = rng.integers(0, len(table), n_values)
        times = [repr(float(t)) for t in rng.normal(0, 100, n_times)]
        template = TextTemplate(pieces, slots, TextTable(table))
        assert template.fill(rows, times, str(trial)) == _joined(pieces, slots, table, rows, times, str(trial))


def test_no_slots_is_the_one_piece():
    assert TextTemplate(["{}"], [], TextTable(["0"])).fill(np.zeros(0, np.int64), [], "0") == "{}"


def test_bad_templates_and_fills_are_refused_before_the_kernel_runs():
    table = TextTable(["0", "1"])
    with pytest.raises(DamLiveError, match="pieces"):
        TextTemplate(["a"], [(VALUE, 0)], table)
    with pytest.raises(DamLiveError, match="kinds"):
        TextTemplate(["a", "b"], [(7, 0)], table)
    with pytest.raises(DamLiveError, match="indices"):
        TextTemplate(["a", "b"], [(VALUE, -1)], table)
    with pytest.raises(DamLiveError, match="TextTable"):
        TextTemplate(["a", "b"], [(VALUE, 0)], ["0", "1"])
    with pytest.raises(DamLiveError, match="UTF-8"):
        TextTemplate(["a\ud800", "b"], [(VALUE, 0)], table)  # a lone surrogate
    with pytest.raises(DamLiveError, match="empty"):
        TextTable([])
    template = TextTemplate(["[", ",", "]"], [(VALUE, 1), (TIME, 0)], table)
    assert (template.n_values, template.n_times) == (2, 1)
    assert template.fill(np.array([0, 1]), ["2.5"], "0") == "[1,2.5]"
    with pytest.raises(DamLiveError, match="rows"):
        template.fill(np.array([0]), ["2.5"], "0")  # too few rows
    for rows in ([0, 2], [-1, 0]):  # outside the table: never read past it
        with pytest.raises(DamLiveError, match="table"):
            template.fill(np.array(rows), ["2.5"], "0")
    with pytest.raises(DamLiveError, match="time"):
        template.fill(np.array([0, 1]), [], "0")
