import io

import pytest

from dam_live.errors import DataError
from dam_live.events import PhonemeEvent as E
from dam_live.io.jsonl import parse_phoneme_line, read_phoneme_jsonl, write_phoneme_jsonl
from dam_live.phonemes import PhonemeMapper


def test_round_trip(tmp_path):
    events = [E("sil", 0.0, 0.1), E("AA", 0.1, 0.25), E("B", 0.25)]
    path = tmp_path / "p.jsonl"
    write_phoneme_jsonl(path, events)
    assert read_phoneme_jsonl(path) == events


def test_aliases_comments_and_blank_lines():
    text = '# a comment\n\n{"phoneme": "ah1", "start": 0, "end": 0.1}\n{"phoneme": "sp", "start": 0.1, "end": 0.2}\n'
    assert read_phoneme_jsonl(io.StringIO(text)) == [E("AH", 0, 0.1), E("sil", 0.1, 0.2)]


@pytest.mark.parametrize(
    "line, message",
    [
        ("{not json", "not JSON"),
        ("[1, 2]", "expected a JSON object"),
        ('{"start": 0}', "missing field"),
        ('{"phoneme": "AA", "start": "soon"}', "number of seconds"),
        ('{"phoneme": "AA", "start": NaN, "end": 1}', "finite"),
        ('{"phoneme": "AA", "start": 0.5, "end": 0.1}', "after start"),
        ('{"phoneme": "QQ", "start": 0, "end": 0.1}', "unknown phoneme"),
    ],
)
def test_bad_lines_name_file_and_line(tmp_path, line, message):
    path = tmp_path / "bad.jsonl"
    path.write_text('{"phoneme": "AA", "start": 0, "end": 0.1}\n' + line + "\n")
    with pytest.raises(DataError) as info:
        read_phoneme_jsonl(path)
    assert message in str(info.value) and "line 2" in str(info.value) and str(path) in str(info.value)


def test_unknown_phoneme_fallback_is_counted():
    mapper = PhonemeMapper(on_unknown="fallback")
    event = parse_phoneme_line('{"phoneme": "QQ", "start": 0, "end": 0.1}', mapper=mapper)
    assert event == E("sil", 0, 0.1) and mapper.unknown_total == 1


def test_missing_file(tmp_path):
    with pytest.raises(DataError, match="cannot read"):
        read_phoneme_jsonl(tmp_path / "none.jsonl")


def test_binary_and_absurdly_nested_files_name_the_file(tmp_path):
    binary = tmp_path / "take.wav"
    binary.write_bytes(b"RIFF\x24\x08\x00\x00WAVEfmt \x10\x00\x00\x00\x01\x00\xff\xfe\x80")
    with pytest.raises(DataError, match=r"take\.wav: not phoneme JSON Lines \(not UTF-8"):
        read_phoneme_jsonl(binary)
    nested = tmp_path / "nested.jsonl"
    nested.write_text("[" * 100000 + "]" * 100000 + "\n")
    with pytest.raises(DataError, match=r"nested\.jsonl, line 1: .*nested too deeply"):
        read_phoneme_jsonl(nested)
