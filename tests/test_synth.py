import numpy as np
import pytest

from dam_live.errors import DamLiveError, EventError
from dam_live.events import PhonemeEvent as E
from dam_live.model import load_default_model
from dam_live.reference import evaluate_reference
from dam_live.synth import frame_times, synthesize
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


def test_context_animemes_replace_the_class_animeme_only_after_their_group(rng):
    base = random_model(rng, n_classes=6, output_form="normalised", taper=True, truncation=3.0)
    groups = [["sil"], list(base.classes[1:])]
    same = base.replace(context_groups=groups, context_coefficients=np.stack([base.coefficients] * 2))
    events = [E("sil", 0.0, 0.5), E(base.classes[1], 0.5, 0.7), E(base.classes[2], 0.7, 0.9), E("sil", 0.9, 2.0)]
    times = frame_times(2.0, 100)
    plain = synthesize(base, events, times)
    np.testing.assert_allclose(synthesize(same, events, times), plain, atol=1e-12)  # every group the class's own
    # Change class 2's animeme after speech (group 1): only its instance, which follows class 1, moves.
    changed = same.context_coefficients.copy()
    changed[1, base.class_of(base.classes[2])] += 0.5
    moved = synthesize(same.replace(context_coefficients=changed), events, times) - plain
    span = base.truncation * float(np.max(base.sigma)) * base.duration_cap
    far = (times < 0.8 - span - 1e-9) | (times > 0.8 + span + 1e-9)  # outside that instance's reach
    assert np.abs(moved[~far]).max() > 0.01 and np.abs(moved[far]).max() == 0.0
    # The same class after silence (group 0) keeps the class's own animeme.
    changed = same.context_coefficients.copy()
    changed[0, base.class_of(base.classes[2])] += 0.5
    np.testing.assert_allclose(synthesize(same.replace(context_coefficients=changed), events, times), plain,
                               atol=1e-12)


def test_synthesize_rejects_unsorted_times(rng):
    model = random_model(rng)
    with pytest.raises(EventError):
        synthesize(model, [E("AA", 0, 0.1)], np.array([0.2, 0.1]))


def test_default_model_opens_the_jaw_on_vowels_and_closes_on_bilabials():
    model = load_default_model()
    jaw, close = model.channels.index("JawOpen"), model.channels.index("MouthClose")
    events = [E("sil", 0.0, 0.3), E("AA", 0.3, 0.45), E("M", 0.45, 0.55), E("sil", 0.55, 0.9)]
    out = synthesize(model, events, np.array([0.375, 0.5]))
    # The GRID-trained model moves within the range of its data (JawOpen's
    # standard deviation there is 0.11): the margins are in those units.
    assert out[0, jaw] > out[1, jaw] + 0.05
    assert out[1, close] > out[0, close] + 0.02
