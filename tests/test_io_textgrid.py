"""Tests of dam_live.io.textgrid: reading and writing Praat TextGrids."""

from __future__ import annotations

import logging
from pathlib import Path

import pytest

from dam_live.errors import DataError
from dam_live.events import PhonemeEvent
from dam_live.io.textgrid import phones_from_intervals, read_phones, read_textgrid, write_textgrid
from dam_live.phonemes import PHONEMES, PhonemeMapper

GRID = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "grid-s1"

LONG = '''File type = "ooTextFile"
Object class = "TextGrid"

xmin = 0
xmax = 1.5
tiers? <exists>
size = 2
item []:
    item [1]:
        class = "IntervalTier"
        name = "words"
        xmin = 0
        xmax = 1.5
        intervals: size = 3
        intervals [1]:
            xmin = 0
            xmax = 0.4
            text = ""
        intervals [2]:
            xmin = 0.4
            xmax = 1.1
            text = "say ""hi"""
        intervals [3]:
            xmin = 1.1
            xmax = 1.5
            text = ""
    item [2]:
        class = "IntervalTier"
        name = "phones"
        xmin = 0
        xmax = 1.5
        intervals: size = 6
        intervals [1]:
            xmin = 0
            xmax = 0.4
            text = ""
        intervals [2]:
            xmin = 0.4
            xmax = 0.6
            text = "S"
        intervals [3]:
            xmin = 0.6
            xmax = 0.8
            text = "EY1"
        intervals [4]:
            xmin = 0.8
            xmax = 0.9
            text = "hh"
        intervals [5]:
            xmin = 0.9
            xmax = 1.1
            text = "AY1"
        intervals [6]:
            xmin = 1.1
            xmax = 1.5
            text = "sp"
'''

# The same grid in Praat's short text format.
SHORT = '''File type = "ooTextFile"
Object class = "TextGrid"

0
1.5
<exists>
2
"IntervalTier"
"words"
0
1.5
3
0
0.4
""
0.4
1.1
"say ""hi"""
1.1
1.5
""
"IntervalTier"
"phones"
0
1.5
6
0
0.4
""
0.4
0.6
"S"
0.6
0.8
"EY1"
0.8
0.9
"hh"
0.9
1.1
"AY1"
1.1
1.5
"sp"
'''

EXPECTED_WORDS = [(0.0, 0.4, ""), (0.4, 1.1, 'say "hi"'), (1.1, 1.5, "")]


def write(tmp_path: Path, text: str, name: str = "x.TextGrid", encoding: str = "utf-8") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding=encoding)
    return path


def test_long_and_short_formats_read_the_same(tmp_path):
    long_tiers = read_textgrid(write(tmp_path, LONG, "long.TextGrid"))
    short_tiers = read_textgrid(write(tmp_path, SHORT, "short.TextGrid"))
    assert long_tiers == short_tiers
    assert list(long_tiers) == ["words", "phones"]
    assert long_tiers["words"] == EXPECTED_WORDS
    assert [t for _, _, t in long_tiers["phones"]] == ["", "S", "EY1", "hh", "AY1", "sp"]


def test_read_phones_makes_labels_canonical(tmp_path):
    events = read_phones(write(tmp_path, SHORT))
    assert events == [
        PhonemeEvent("sil", 0.0, 0.4),
        PhonemeEvent("S", 0.4, 0.6),
        PhonemeEvent("EY", 0.6, 0.8),
        PhonemeEvent("HH", 0.8, 0.9),
        PhonemeEvent("AY", 0.9, 1.1),
        PhonemeEvent("sil", 1.1, 1.5),
    ]


def test_utf16_file_with_byte_order_mark(tmp_path):
    path = write(tmp_path, LONG.replace('say ""hi""', "café"), encoding="utf-16")
    assert read_textgrid(path)["words"][1] == (0.4, 1.1, "café")


def mfa_grid(labels: list[str], speaker: str = "s1") -> str:
    step = 0.1
    rows = "".join(
        f"{k * step:.1f}\n{(k + 1) * step:.1f}\n\"{label}\"\n" for k, label in enumerate(labels)
    )
    end = len(labels) * step
    return (
        'File type = "ooTextFile"\nObject class = "TextGrid"\n\n'
        f'0\n{end:.1f}\n<exists>\n2\n"IntervalTier"\n"{speaker} - words"\n0\n{end:.1f}\n1\n'
        f'0\n{end:.1f}\n"hello"\n"IntervalTier"\n"{speaker} - phones"\n0\n{end:.1f}\n'
        f"{len(labels)}\n{rows}"
    )


def test_montreal_forced_aligner_arpabet_output(tmp_path):
    path = write(tmp_path, mfa_grid(["", "HH", "AH0", "L", "OW1", "sp", "spn", ""]))
    events = read_phones(path)  # the "s1 - phones" tier, found by suffix
    assert [e.phoneme for e in events] == ["sil", "HH", "AH", "L", "OW", "sil"]
    # Adjacent silences merge into one event.
    assert events[-1].start == pytest.approx(0.5) and events[-1].end == pytest.approx(0.8)


def test_montreal_forced_aligner_ipa_output(tmp_path):
    path = write(tmp_path, mfa_grid(["", "h", "ə", "l", "ow", "", "tʃ", "aj", "ɡ", "ɹ", "iː"]))
    events = read_phones(path)
    assert [e.phoneme for e in events] == [
        "sil", "HH", "AH", "L", "OW", "sil", "CH", "AY", "G", "R", "IY",
    ]  # fmt: skip


def test_ipa_label_spelling_two_phonemes_shares_its_interval(tmp_path):
    events = phones_from_intervals([(0.0, 0.2, "ɪə"), (0.2, 0.3, "")])
    assert [(e.phoneme, e.start, e.end) for e in events] == [
        ("IH", 0.0, 0.1),
        ("AH", 0.1, 0.2),
        ("sil", 0.2, 0.3),
    ]


def test_unknown_phoneme_names_the_file_and_interval(tmp_path):
    path = write(tmp_path, mfa_grid(["", "HH", "xx", "L"]), name="bad.TextGrid")
    with pytest.raises(DataError, match=r"bad\.TextGrid: interval 3 .*unknown phoneme 'xx'"):
        read_phones(path)
    mapper = PhonemeMapper(on_unknown="fallback")
    events = read_phones(path, mapper=mapper)
    assert [e.phoneme for e in events] == ["sil", "HH", "sil", "L"]
    assert mapper.unknown == {"xx": 1}


def test_gaps_become_silence_and_zero_length_intervals_are_dropped_loudly(caplog):
    with caplog.at_level(logging.WARNING, logger="dam_live.io.textgrid"):
        events = phones_from_intervals(
            [(0.1, 0.2, "B"), (0.2, 0.2, "IH"), (0.3, 0.4, "N")], source="test grid"
        )
    assert [(e.phoneme, e.start, e.end) for e in events] == [
        ("B", 0.1, 0.2),
        ("sil", 0.2, 0.3),
        ("N", 0.3, 0.4),
    ]
    assert "test grid: dropped 1 zero-length" in caplog.text


def test_missing_tier(tmp_path):
    with pytest.raises(DataError, match=r"no tier named 'segments' \(tiers: 'words', 'phones'\)"):
        read_phones(write(tmp_path, LONG), tier="segments")


@pytest.mark.parametrize("cut", [40, 200, len(LONG) // 2, len(LONG) - 30])
def test_truncated_file(tmp_path, cut):
    path = write(tmp_path, LONG[:cut], name="cut.TextGrid")
    with pytest.raises(DataError, match=r"cut\.TextGrid: truncated: the file ends before"):
        read_textgrid(path)


@pytest.mark.parametrize(
    "text, message",
    [
        ("hello", "not a Praat text file"),
        ('File type = "ooTextFile"\nObject class = "Pitch 1"\n', "object class is 'Pitch 1'"),
        (LONG.replace("xmax = 0.6", "xmax = oops", 1), "expected a number for xmax of interval 2"),
        (LONG.replace("            xmin = 0.6\n", "            xmin = 0.5\n", 1), "intervals overlap"),
        (LONG.replace("            xmax = 0.6\n", "            xmax = 0.3\n", 1), "ends .* before it starts"),
        (LONG.replace('name = "phones"', 'name = "words"'), "two tiers are named 'words'"),
        (LONG.replace('class = "IntervalTier"', 'class = "Spline"', 1), "unknown class 'Spline'"),
    ],
)
def test_malformed_files(tmp_path, text, message):
    path = write(tmp_path, text, name="bad.TextGrid")
    with pytest.raises(DataError, match=r"bad\.TextGrid: .*" + message):
        read_textgrid(path)


def test_missing_file(tmp_path):
    with pytest.raises(DataError, match="no such file"):
        read_textgrid(tmp_path / "none.TextGrid")


def test_point_tier(tmp_path):
    text = (
        'File type = "ooTextFile"\nObject class = "TextGrid"\n\n0\n1\n<exists>\n1\n'
        '"TextTier"\n"marks"\n0\n1\n2\n0.25\n"a"\n0.75\n"b"\n'
    )
    assert read_textgrid(write(tmp_path, text)) == {"marks": [(0.25, 0.25, "a"), (0.75, 0.75, "b")]}


def test_write_then_read_round_trip_fills_gaps(tmp_path):
    path = tmp_path / "out.TextGrid"
    tiers = {
        "words": [(0.2, 0.9, 'say "hi"')],
        "phones": [(0.2, 0.5, "S"), (0.5, 0.9, "EY"), (1.0, 1.2, "sil")],
    }
    write_textgrid(path, tiers, xmin=0.0, xmax=1.25)
    back = read_textgrid(path)
    assert back["words"] == [(0.0, 0.2, ""), (0.2, 0.9, 'say "hi"'), (0.9, 1.25, "")]
    assert back["phones"] == [
        (0.0, 0.2, ""),
        (0.2, 0.5, "S"),
        (0.5, 0.9, "EY"),
        (0.9, 1.0, ""),
        (1.0, 1.2, "sil"),
        (1.2, 1.25, ""),
    ]
    assert path.read_text().startswith('File type = "ooTextFile"\nObject class = "TextGrid"\n')


def test_write_rejects_overlaps_and_bad_spans(tmp_path):
    with pytest.raises(DataError, match="overlaps the previous"):
        write_textgrid(tmp_path / "x.TextGrid", {"p": [(0, 0.5, "A"), (0.4, 0.6, "B")]}, xmin=0, xmax=1)
    with pytest.raises(DataError, match="outside 0-1"):
        write_textgrid(tmp_path / "x.TextGrid", {"p": [(0.5, 1.5, "A")]}, xmin=0, xmax=1)
    with pytest.raises(DataError, match="xmin < xmax"):
        write_textgrid(tmp_path / "x.TextGrid", {}, xmin=1, xmax=1)


@pytest.mark.data
def test_shared_grid_textgrids():
    path = GRID / "bbaf3s.TextGrid"
    if not path.is_file():
        pytest.skip(f"shared data missing: {path}")
    tiers = read_textgrid(path)
    assert [w for _, _, w in tiers["words"] if w] == "bin blue at f three soon".split()
    assert tiers["phones"][0] == (0.0, 0.7, "sil")
    assert tiers["phones"][-2:] == [(1.86, 2.97, "sil"), (2.97, 3.0, "sil")]
    events = read_phones(path)
    assert all(e.phoneme in PHONEMES for e in events)
    assert events[-1] == PhonemeEvent("sil", 1.86, 3.0)  # the two trailing sils merged
    assert [e.phoneme for e in events[1:4]] == ["B", "IH", "N"]
    assert all(a.end == b.start for a, b in zip(events, events[1:]))
