"""Context-dependent animemes: recovering them from the data a context model generates."""

from __future__ import annotations

import numpy as np
import pytest

from dam_live.errors import TrainingError
from dam_live.synth import synthesize
from dam_live.timeline import instances_from_events
from dam_live.train.context import DEFAULT_CONTEXT_GROUPS, context_groups_for, fit_context, settle_distance
from factories import SMALL_CLASSES, small_model, small_speech, small_utterance

CHANNELS = ("JawOpen", "MouthClose", "MouthPucker")


def _base(rng, **fields):
    model = small_model(rng, CHANNELS, order=2, scale=0.3, sigma_range=(0.4, 1.0), output_form="normalised",
                        truncation=4.0, taper=True, **fields)
    return model.replace(rest_pose=rng.uniform(0, 0.2, len(CHANNELS)))


def _with_context(rng, base):
    groups = context_groups_for(base)
    drawn = base.coefficients[None] + rng.normal(0.0, 0.15, (len(groups), *base.coefficients.shape))
    return base.replace(context_groups=groups, context_coefficients=drawn)


def _utterances(rng, model, n, prefix="u"):
    return [small_utterance(f"{prefix}{q:02d}", small_speech(rng, phones=12, durations=(0.05, 0.25), edge=0.3),
                            CHANNELS, fps=50.0, values=model) for q in range(n)]


def test_the_default_groups_split_the_classes_and_the_leading_silence_follows_silence():
    base = small_model(np.random.default_rng(0), CHANNELS, classes=(*SMALL_CLASSES, "sil_lead"))
    groups = context_groups_for(base)
    flat = [k for g in groups for k in g]
    assert sorted(flat) == sorted(base.classes)  # each class in exactly one group
    assert ("sil", "sil_lead") in groups and ("UW",) in groups
    assert context_groups_for(base, groups) == groups  # a model's own layout given back
    with pytest.raises(TrainingError, match="two groups"):
        context_groups_for(base, [("AA",), ("AA", "B")])
    assert any("M" in g for g in DEFAULT_CONTEXT_GROUPS)


def test_a_small_pull_recovers_the_context_model_that_made_the_data(rng):
    base = _base(rng)
    truth = _with_context(rng, base)
    data = _utterances(rng, truth, 30)
    fitted = fit_context(base, data, pulls=(1e-6,), min_instances=1, after_silence=True).model
    assert fitted.context_groups == truth.context_groups
    for u in data[:5]:
        np.testing.assert_allclose(synthesize(fitted, u.events, u.times), u.values, atol=1e-5)
        assert np.abs(synthesize(base, u.events, u.times) - u.values).max() > 0.01  # context mattered
    # Every (group, class) pair the data has is recovered.
    np.testing.assert_allclose(fitted.context_coefficients, truth.context_coefficients, atol=1e-4)


def test_a_huge_pull_gives_back_the_class_animemes_and_the_fit_never_ends_above_the_base(rng):
    base = _base(rng)
    data = _utterances(rng, _with_context(rng, base), 10)
    held = fit_context(base, data, pulls=(1e9,), min_instances=1, after_silence=True).model
    np.testing.assert_allclose(held.context_coefficients, np.stack([base.coefficients] * len(held.context_groups)),
                               atol=1e-6)
    for pull in (0.1, 10.0):
        result = fit_context(base, data, pulls=(pull,), min_instances=1)
        errors = [np.mean((synthesize(m, u.events, u.times) - u.values) ** 2) for m in (base, result.model)
                  for u in data]
        assert np.sum(errors[len(data):]) < np.sum(errors[: len(data)])  # below the model without context


def test_validation_chooses_the_pull_and_every_score_is_recorded(rng):
    base = _base(rng)
    truth = _with_context(rng, base)
    data, held = _utterances(rng, truth, 12), _utterances(rng, truth, 6, prefix="v")
    result = fit_context(base, data, pulls=(0.01, 1e3), validation=held, min_instances=1)
    scores = result.validation_rmse
    assert set(scores) == {"none", "0.01", "1000.0"}
    assert result.pull == min((0.01, 1e3), key=lambda p: scores[str(p)])
    assert scores[str(result.pull)] < scores["none"]  # the data has context: it wins on held-out speech
    record = result.model.metadata["training"]["context"]
    assert record["pull"] == result.pull and record["validation_rmse"] == scores
    assert record["groups"] == [list(g) for g in result.model.context_groups]


def test_a_silence_the_base_held_at_rest_stays_at_rest_in_every_group(rng):
    base = _base(rng, silence_hold=0.3)
    sil = base.class_of("sil")
    coefficients = base.coefficients.copy()
    coefficients[sil, 0] = 0.0
    settings = {"fix_rest": True, "silence_hold": 0.3, "significant_digits": None}
    base = base.replace(coefficients=coefficients, metadata={"training": {"settings": settings}})
    data = _utterances(rng, _with_context(rng, base), 8)
    fitted = fit_context(base, data, pulls=(0.1,), min_instances=1).model
    assert np.all(fitted.context_coefficients[:, sil, 0] == 0.0)
    assert np.any(fitted.context_coefficients[:, sil, 1] != base.coefficients[sil, 1])


def test_rare_pairs_and_phonemes_after_silence_keep_the_class_animeme(rng):
    base = _base(rng)
    truth = _with_context(rng, base)
    data = _utterances(rng, truth, 12)
    fitted = fit_context(base, data, pulls=(1e-3,), min_instances=8)
    record = fitted.model.metadata["training"]["context"]
    K, G = base.n_classes, len(fitted.model.context_groups)
    counts = np.zeros((G, K), int)  # (group of the class before, class) pairs in the data
    group = fitted.model.context_group_of()
    for u in data:
        for a in instances_from_events(fitted.model, u.events).cls:
            counts[a // K, a % K] += 1
    after_silence = group[base.lead_class]
    own = (counts >= 8) & (np.arange(G)[:, None] != after_silence)
    assert 0 < own.sum() < own.size and record["own_animemes"] == own.sum()
    same = np.all(np.abs(fitted.model.context_coefficients - base.coefficients[None]) < 1e-6, axis=(2, 3))
    assert np.all(same[~own]) and not np.any(same[own])  # the rest play the class's own


def test_bad_input_raises_training_errors(rng):
    base = _base(rng)
    data = _utterances(rng, base, 2)
    with pytest.raises(TrainingError, match="no utterances"):
        fit_context(base, [])
    with pytest.raises(TrainingError, match="positive"):
        fit_context(base, data, pulls=(0.0,))
    with pytest.raises(TrainingError, match="already has context"):
        fit_context(_with_context(rng, base), data)


def test_settle_distance_measures_the_face_after_speech_and_breaks_ties(rng):
    base = _base(rng)
    data = _utterances(rng, base, 3)
    assert settle_distance(base.replace(coefficients=np.zeros_like(base.coefficients)), data) == 0.0  # rests
    moved = base.coefficients.copy()
    moved[base.class_of("sil")] += 0.3  # the silence holds a pose away from rest
    assert settle_distance(base.replace(coefficients=moved), data) > 0.2
    truth = _with_context(rng, base)
    fitted = fit_context(base, _utterances(rng, truth, 8), pulls=(1.0, 1.0 + 1e-9), validation=data)
    record = fitted.model.metadata["training"]["context"]
    assert set(record["settle_distance"]) == {"1.0", str(1.0 + 1e-9)}  # a tie: both measured
