import numpy as np
import pytest

from dam_live.errors import DamLiveError, EventError
from dam_live.events import PhonemeEvent as E
from dam_live.model import load_default_model
from dam_live.reference import evaluate_reference
from dam_live.synth import frame_times, pronounce_word, synthesize, text_to_events
from dam_live.timeline import instances_from_events
from factories import random_events, random_model


def test_frame_times_do_not_accumulate_rounding():
    times = frame_times(3600.0, 60)
    assert times.size == 3600 * 60 + 1
    assert times[-1] == 3600.0
    np.testing.assert_array_equal(times[:3], [0.0, 1 / 60, 2 / 60])
    with pytest.raises(DamLiveError):
        frame_times(1.0, 0)


def test_synthesize_matches_reference(rng):
    model = random_model(rng, output_form="normalised", per_channel=True)
    events = random_events(rng, 25)
    times = frame_times(events[-1].end, 60)
    np.testing.assert_allclose(
        synthesize(model, events, times),
        evaluate_reference(model, instances_from_events(model, events), times),
        atol=1e-9,
    )


def test_synthesize_rejects_unsorted_times(rng):
    model = random_model(rng)
    with pytest.raises(EventError):
        synthesize(model, [E("AA", 0, 0.1)], np.array([0.2, 0.1]))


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


def test_pronounce_word_reads_words_digits_and_spells_the_rest():
    assert pronounce_word("map") == ["M", "AE", "P"]
    assert pronounce_word("Map") == pronounce_word("map")
    assert pronounce_word("42") == ["F", "AO", "R", "T", "UW"]  # digit by digit: four two
    assert pronounce_word("zxq") == ["Z", "IY", "EH", "K", "S", "K", "Y", "UW"]  # letter names
    assert pronounce_word("don't,") == pronounce_word("don't")
    assert pronounce_word("...") == [] and pronounce_word("日本") == []
    # text_to_events reads each word the same way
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


def test_default_model_opens_the_jaw_on_vowels_and_closes_on_bilabials():
    model = load_default_model()
    jaw, close = model.channels.index("JawOpen"), model.channels.index("MouthClose")
    events = [E("sil", 0.0, 0.3), E("AA", 0.3, 0.45), E("M", 0.45, 0.55), E("sil", 0.55, 0.9)]
    out = synthesize(model, events, np.array([0.375, 0.5]))
    # The GRID-trained model moves within the range of its data (JawOpen's
    # standard deviation there is 0.11): the margins are in those units.
    assert out[0, jaw] > out[1, jaw] + 0.05
    assert out[1, close] > out[0, close] + 0.02
