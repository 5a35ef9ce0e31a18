import numpy as np
import pytest

from dam_live.errors import EventError
from dam_live.events import PhonemeEvent as E
from dam_live.timeline import instances_from_events, resolve_segments
from factories import random_model


@pytest.fixture
def model(rng):
    return random_model(rng, lead=0.01)


def test_gap_is_filled_with_silence(model):
    segments, counters = resolve_segments(model, [E("AA", 0.0, 0.1), E("B", 0.3, 0.4)])
    assert segments == [("AA", 0.0, 0.1), ("sil", 0.1, 0.3), ("B", 0.3, 0.4)]
    assert counters["gaps_filled"] == 1


def test_tiny_gaps_and_overlaps_are_closed(model):
    segments, _ = resolve_segments(model, [E("AA", 0.0, 0.1), E("B", 0.1005, 0.2), E("P", 0.1995, 0.3)])
    assert segments == [("AA", 0.0, 0.1), ("B", 0.1, 0.2), ("P", 0.2, 0.3)]


def test_onset_only_events_end_at_next_onset(model):
    segments, _ = resolve_segments(model, [E("AA", 0.0), E("sil", 0.25)])
    assert segments[0] == ("AA", 0.0, 0.25)
    assert segments[1] == ("sil", 0.25, 0.25 + model.mean_duration("sil"))


def test_overlap_is_an_error_when_strict_and_clipped_otherwise(model):
    events = [E("AA", 0.0, 0.2), E("B", 0.1, 0.3), E("P", 0.05, 0.15)]
    with pytest.raises(EventError, match="before the previous event ends"):
        resolve_segments(model, events)
    segments, counters = resolve_segments(model, events, strict=False)
    assert segments == [("AA", 0.0, 0.2), ("B", 0.2, 0.3)]
    assert counters == {"clipped": 1, "dropped_overlap": 1, "gaps_filled": 0}


def test_instances_use_lead_and_duration_cap(model):
    inst = instances_from_events(model, [E("sil", 0.0, 2.0), E("AA", 2.0, 2.1)])
    np.testing.assert_allclose(inst.mu, [1.0 - model.lead, 2.05 - model.lead])
    np.testing.assert_allclose(inst.dur, [2.0, 0.1])
    np.testing.assert_allclose(inst.dspan, [min(2.0, model.duration_cap), min(0.1, model.duration_cap)])
    assert inst.cls.dtype == np.int32 and np.all(np.isinf(inst.fade))


def test_silences_before_the_first_speech_take_the_leading_silence_class():
    model = random_model(np.random.default_rng(3), lead_silence=True)
    lead, silence = model.classes.index("sil_lead"), model.classes.index("sil")
    speech = next(k for k in model.classes if k not in ("sil", "sil_lead"))
    events = [E("sil", 0.0, 0.5), E("sil", 0.5, 0.7), E(speech, 0.9, 1.0), E("sil", 1.0, 1.5), E(speech, 1.5, 1.6)]
    instances = instances_from_events(model, events)
    # the gap 0.7-0.9 is a silence before speech too; the pause after speech is sil
    assert instances.cls.tolist() == [lead, lead, lead, model.class_of(speech), silence, model.class_of(speech)]
    plain = random_model(np.random.default_rng(3))  # no sil_lead class: every silence is sil
    assert set(instances_from_events(plain, events).cls.tolist()) == {plain.class_of("sil"), plain.class_of(speech)}


def test_with_context_animemes_an_instance_plays_the_animeme_of_the_class_before():
    rng = np.random.default_rng(5)
    model = random_model(rng, n_classes=10, lead_silence=True, context=4)
    events = [E("sil", 0.0, 0.3), E("AA", 0.3, 0.4), E("M", 0.5, 0.6), E("sil", 0.6, 0.9)]
    instances = instances_from_events(model, events)  # the gap 0.4-0.5 becomes a silence
    K, group = model.n_classes, model.context_group_of()
    classes = [model.lead_class, model.class_of("AA"), model.class_of("sil"), model.class_of("M"),
               model.class_of("sil")]
    previous = [model.lead_class, *classes[:-1]]  # the first follows the leading silence's group
    assert instances.cls.tolist() == [k + K * group[p] for k, p in zip(classes, previous)]
