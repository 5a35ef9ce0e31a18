"""The text front end: words to timed phonemes (dam_live.sources.text)."""

import pytest

from dam_live.errors import DamLiveError
from dam_live.model import load_default_model
from dam_live.sources.lexicon import pronounce_word
from dam_live.sources.text import text_to_events


def test_text_to_events_uses_cmudict_and_mean_durations():
    model = load_default_model()
    events = text_to_events("map, go", model)
    phonemes = [e.phoneme for e in events]
    assert phonemes == ["sil", "M", "AE", "P", "sil", "G", "OW", "sil"]
    for a, b in zip(events, events[1:]):
        assert b.start == pytest.approx(a.end)
    assert events[2].duration == pytest.approx(model.mean_duration("AE"))
    fast = text_to_events("map, go", model, rate=2.0)
    assert fast[2].duration == pytest.approx(model.mean_duration("AE") / 2)


def test_text_to_events_reads_each_word_as_pronounce_word():
    # pronounce_word's own readings are tested in test_sources_lexicon.py
    model = load_default_model()
    phonemes = [e.phoneme for e in text_to_events("map 42 zxq", model) if e.phoneme != "sil"]
    assert phonemes == pronounce_word("map") + pronounce_word("42") + pronounce_word("zxq")


def test_text_with_unknown_word_is_spelled(caplog):
    model = load_default_model()
    with caplog.at_level("WARNING"):
        events = text_to_events("zxqv", model)
    assert len(events) > 2 and "not in the CMU dictionary" in caplog.text
    with pytest.raises(DamLiveError, match="no pronounceable"):
        text_to_events("...", model)
