"""DAM fitting: recovering known models from the data they generate."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from dam_live.errors import TrainingError
from dam_live.io.capture import Utterance
from dam_live.model import DamModel, default_fallbacks, load_model
from dam_live.synth import synthesize
from dam_live.train.fit import (
    FIT_DEFAULTS,
    fit_dam,
    fit_settings,
    mean_durations,
    pack_utterances,
    round_significant,
)
from factories import SMALL_CLASSES, small_model, small_speech, small_utterance

CLASSES = SMALL_CLASSES
CHANNELS = ("JawOpen", "MouthClose", "MouthPucker")


def _true_model(rng, *, form="sum", separate=False, per_channel=False, lead=0.0, order=2, weighted=False):
    model = small_model(
        rng, CHANNELS, order=order, scale=0.3, sigma_range=(0.4, 1.0), sigma_shape="channel" if per_channel else "class",
        output_form=form, truncation=4.0, lead=lead,
    )
    if separate:
        model = model.replace(sigma_after=rng.uniform(0.4, 1.0, model.sigma.shape))
    model = model.replace(rest_pose=rng.uniform(0, 0.2, len(CHANNELS)))
    return model.replace(weight=np.exp(rng.normal(0, 0.8, len(CLASSES)))) if weighted else model


def _utterances(rng, model, *, n=12, phones=12, fps=50.0):
    return [
        small_utterance(f"u{q:02d}", small_speech(rng, phones=phones, durations=(0.05, 0.25), edge=0.3), CHANNELS,
                        fps=fps, values=model)
        for q in range(n)
    ]


def _fit(utterances, model, **settings):
    base = dict(
        order=model.order, output_form=model.output_form, ridge=1e-9, truncation=model.truncation,
        duration_cap=model.duration_cap, min_frames=1, significant_digits=None,
        separate_spans=model.sigma_after is not None,
    )
    base.update(settings)
    return fit_dam(utterances, channels=list(CHANNELS), **base)


def _by_class(true: DamModel, fitted: DamModel, array):
    return np.asarray(array)[[true.classes.index(c) for c in fitted.classes]]


def test_sum_form_recovers_spans_coefficients_and_rest(rng):
    true = _true_model(rng)
    result = _fit(_utterances(rng, true), true)
    fitted = result.model
    assert fitted.classes == CLASSES
    np.testing.assert_allclose(fitted.sigma, _by_class(true, fitted, true.sigma), rtol=1e-4)
    np.testing.assert_allclose(fitted.coefficients, _by_class(true, fitted, true.coefficients), atol=1e-5)
    np.testing.assert_allclose(fitted.rest_pose, true.rest_pose, atol=1e-5)
    assert result.train_rmse < 1e-5
    assert result.converged
    assert all(b <= a * (1 + 1e-9) for a, b in zip(result.history, result.history[1:]))  # E never rises


def test_normalised_form_recovers_spans_and_outputs(rng):
    true = _true_model(rng, form="normalised")
    utterances = _utterances(rng, true)
    fitted = _fit(utterances, true).model
    np.testing.assert_allclose(fitted.sigma, _by_class(true, fitted, true.sigma), rtol=1e-3)
    # rest and every a_0 trade off along a direction only epsilon breaks: compare their sum
    np.testing.assert_allclose(
        fitted.coefficients[:, 0] + fitted.rest_pose,
        _by_class(true, fitted, true.coefficients)[:, 0] + true.rest_pose, atol=1e-3,
    )
    np.testing.assert_allclose(fitted.coefficients[:, 1:], _by_class(true, fitted, true.coefficients)[:, 1:], atol=1e-3)
    for u in utterances[:3]:
        np.testing.assert_allclose(synthesize(fitted, u.events, u.times), u.values, atol=1e-4)


def test_separate_spans_and_lead_are_recovered(rng):
    true = _true_model(rng, separate=True, lead=0.03)
    fitted = _fit(_utterances(rng, true), true, separate_spans=True, learn_lead=True).model
    assert fitted.lead == pytest.approx(0.03, abs=1e-4)
    np.testing.assert_allclose(fitted.sigma, _by_class(true, fitted, true.sigma), rtol=1e-3)
    np.testing.assert_allclose(fitted.sigma_after, _by_class(true, fitted, true.sigma_after), rtol=1e-3)


def test_per_channel_spans_are_recovered(rng):
    true = _true_model(rng, per_channel=True)
    fitted = _fit(_utterances(rng, true, n=8), true, per_channel_spans=True).model
    assert fitted.sigma.shape == (len(CLASSES), len(CHANNELS))
    np.testing.assert_allclose(fitted.sigma, _by_class(true, fitted, true.sigma), rtol=1e-3)


def test_dominance_weights_are_recovered(rng):
    true = _true_model(rng, form="normalised", weighted=True)
    utterances = _utterances(rng, true)
    result = _fit(utterances, true, learn_weights=True)
    fitted = result.model
    assert fitted.weight.shape == (len(CLASSES),)
    # Normalised outputs do not change when every weight is scaled alike
    # (up to epsilon): compare the weights relative to their geometric mean.
    relative = lambda w: np.log(w) - np.log(w).mean()  # noqa: E731
    np.testing.assert_allclose(relative(fitted.weight), relative(_by_class(true, fitted, true.weight)), atol=1e-2)
    np.testing.assert_allclose(fitted.sigma, _by_class(true, fitted, true.sigma), rtol=1e-2)
    for u in utterances[:3]:
        np.testing.assert_allclose(synthesize(fitted, u.events, u.times), u.values, atol=1e-3)
    # Without weights the same data is fitted worse: the weights carry information.
    unweighted = _fit(utterances, true).model
    assert unweighted.weight is None and result.train_rmse < 0.2 * unweighted.metadata["training"]["train_rmse"]


def test_fixed_rest_is_the_silence_pose_and_the_fit_still_matches(rng):
    true = _true_model(rng, form="normalised")
    utterances = _utterances(rng, true, n=8)
    fitted = _fit(utterances, true, fix_rest=True).model
    silence = np.concatenate([
        u.values[[any(e.phoneme == "sil" and e.start <= t < e.end for e in u.events) for t in u.times]]
        for u in utterances
    ])
    np.testing.assert_allclose(fitted.rest_pose, silence.mean(axis=0), atol=1e-12)
    assert fitted.metadata["training"]["settings"]["fix_rest"] is True
    # The animemes absorb the fixed rest: the outputs still match the data.
    for u in utterances[:2]:
        np.testing.assert_allclose(synthesize(fitted, u.events, u.times), u.values, atol=2e-3)


def test_weights_need_the_normalised_form(rng):
    true = _true_model(rng)
    with pytest.raises(TrainingError, match="normalised"):
        _fit(_utterances(rng, true, n=2), true, learn_weights=True)


def test_alternating_method_also_descends_to_the_truth(rng):
    true = _true_model(rng)
    result = _fit(_utterances(rng, true, n=8), true, method="alternating", max_rounds=60)
    np.testing.assert_allclose(result.model.sigma, _by_class(true, result.model, true.sigma), rtol=2e-2)
    assert result.history[-1] < 0.01 * result.history[0]


def test_classes_fallbacks_and_metadata_come_from_the_data(rng):
    true = _true_model(rng)
    utterances = _utterances(rng, true, n=6)
    # The rarest phoneme is put just below min_frames: it gets no class and falls back.
    counts = pack_utterances(utterances, CHANNELS).phoneme_frames()
    from dam_live.phonemes import PHONEMES

    frames = {p: int(counts[PHONEMES.index(p)]) for p in CLASSES}
    rarest = min(frames, key=frames.get)
    result = _fit(utterances, true, min_frames=frames[rarest] + 1)
    model = result.model
    assert rarest not in model.classes and rarest in model.fallbacks
    assert set(model.classes) == {p for p in CLASSES if frames[p] > frames[rarest]}
    assert result.info["fallback_reasons"][rarest].startswith(f"only {frames[rarest]} frames")
    assert "ZH" in model.fallbacks and model.fallbacks["ZH"] in model.classes
    assert "unseen" in result.info["fallback_reasons"]["ZH"]
    training = model.metadata["training"]
    assert training["n_utterances"] == 6
    assert training["utterances"] == sorted(u.uid for u in utterances)
    assert training["settings"]["order"] == true.order
    assert training["train_rmse"] == pytest.approx(result.train_rmse, abs=1e-6)
    assert set(model.mean_durations) >= {"sil", "AA"}
    packed = pack_utterances(utterances, CHANNELS)
    assert model.mean_durations["AA"] == pytest.approx(mean_durations(packed)["AA"])


def test_fit_is_deterministic_and_round_trips_exactly(rng, tmp_path):
    true = _true_model(rng)
    utterances = _utterances(rng, true, n=5)
    a = _fit(utterances, true, ridge=1e-3, significant_digits=7).model
    b = _fit(utterances, true, ridge=1e-3, significant_digits=7).model
    strip = lambda m: {k: v for k, v in m.to_dict().items() if k != "metadata"}  # noqa: E731
    assert json.dumps(strip(a)) == json.dumps(strip(b))
    path = tmp_path / "m.json"
    a.save(path)
    loaded = load_model(path)
    for name in ("coefficients", "sigma", "rest_pose"):
        assert np.array_equal(getattr(loaded, name), getattr(a, name))
    assert loaded.lead == a.lead
    # every saved number has at most 7 significant digits
    assert np.array_equal(round_significant(a.coefficients, 7), a.coefficients)


def test_fit_settings_reproduce_the_recorded_settings(rng):
    true = _true_model(rng)
    model = _fit(_utterances(rng, true, n=4), true, output_form="normalised", separate_spans=True).model
    settings = fit_settings(model)
    assert settings["output_form"] == "normalised" and settings["separate_spans"] is True
    assert set(settings) == set(FIT_DEFAULTS)
    from dam_live.train.handset import handset_model

    hand_model = handset_model()
    hand = fit_settings(hand_model)  # no training metadata: defaults with the model's own form
    assert hand["order"] == hand_model.order and hand["output_form"] == hand_model.output_form
    assert hand["ridge"] == FIT_DEFAULTS["ridge"]


def test_round_significant():
    values = np.array([0.123456789, -1234567.891, 3e-12, 0.0])
    np.testing.assert_array_equal(round_significant(values, 3), [0.123, -1230000.0, 3e-12, 0.0])
    np.testing.assert_array_equal(round_significant(values, None), values)


def test_bad_input_raises_training_errors(rng):
    true = _true_model(rng)
    utterances = _utterances(rng, true, n=2)
    with pytest.raises(TrainingError, match="no utterances"):
        fit_dam([])
    with pytest.raises(TrainingError, match="unknown fit setting"):
        fit_dam(utterances, channels=list(CHANNELS), orderr=3)
    with pytest.raises(TrainingError, match="output_form"):
        fit_dam(utterances, channels=list(CHANNELS), output_form="mean")
    with pytest.raises(TrainingError, match="not in the data"):
        fit_dam(utterances, channels="JawOpen,EyeBlinkLeft")
    bad = Utterance("bad", utterances[0].events, utterances[0].times,
                    np.full_like(utterances[0].values, np.nan), CHANNELS)
    with pytest.raises(TrainingError, match="NaN"):
        fit_dam([bad], channels=list(CHANNELS))
    with pytest.raises(TrainingError, match="min_frames|no phoneme"):
        fit_dam(utterances, channels=list(CHANNELS), min_frames=10**9)


# -- the general dominance: offsets, shape exponents, tapers, a Cohen-Massaro start, a lookahead --------------


def test_offsets_and_shape_exponents_are_recovered(rng):
    true = _true_model(rng, form="normalised").replace(
        offset=rng.uniform(-0.03, 0.03, len(CLASSES)), power=rng.uniform(1.2, 2.6, len(CLASSES)), taper=True
    )
    utterances = _utterances(rng, true)
    result = _fit(utterances, true, offsets="class", learn_power=True, taper=True, power_bounds=(0.8, 3.0))
    fitted = result.model
    assert fitted.taper and fitted.offset.shape == (len(CLASSES),) and np.shape(fitted.power) == (len(CLASSES),)
    for u in utterances[:3]:
        np.testing.assert_allclose(synthesize(fitted, u.events, u.times), u.values, atol=2e-3)
    np.testing.assert_allclose(fitted.offset, _by_class(true, fitted, true.offset), atol=5e-3)
    # Without offsets and shapes the same data is fitted worse: they carry information.
    plain = _fit(utterances, true, taper=True).model
    assert result.train_rmse < 0.5 * plain.metadata["training"]["train_rmse"]


def test_a_fit_from_cohen_massaro_ends_at_or_below_it(rng):
    from dam_live.train.baselines import CohenMassaro, fit_cohen_massaro

    K, C = len(CLASSES), len(CHANNELS)
    truth = CohenMassaro(
        CHANNELS, CLASSES, default_fallbacks(CLASSES), alpha=rng.uniform(0.5, 2.0, (K, C)),
        theta_back=rng.uniform(8, 30, (K, C)), theta_fwd=rng.uniform(8, 30, (K, C)),
        offset=rng.uniform(-0.03, 0.03, (K, C)), target=rng.uniform(0.0, 0.6, (K, C)),
    )
    skeletons = _utterances(rng, _true_model(rng), n=10, fps=25.0)
    noise = lambda u: rng.normal(0, 0.02, u.values.shape)  # noqa: E731
    data = [Utterance(u.uid, u.events, u.times, truth.predict(u) + noise(u), CHANNELS) for u in skeletons]
    cm = fit_cohen_massaro(data, channels=CHANNELS, classes=CLASSES, fallbacks=default_fallbacks(CLASSES),
                           max_iterations=60, max_shared_iterations=30)
    cm_loss = sum(float(np.sum((cm.predict(u) - u.values) ** 2)) for u in data)
    settings = dict(order=0, output_form="normalised", ridge=1e-9, truncation=12.0, epsilon=1e-9, taper=True,
                    duration_exponent=0.0, power=1.0, per_channel_spans=True, per_channel_weights=True,
                    offsets="channel", sigma_bounds=(0.01, 20.0), min_frames=1, significant_digits=None,
                    max_rounds=2)
    result = fit_dam(data, channels=list(CHANNELS), start=cm, **settings)
    info = result.model.metadata["training"]
    assert info["start"] == "cohen_massaro"
    # at its start the DAM family is Cohen-Massaro (up to the taper at 12 spans and epsilon) ...
    assert info["start_objective"] == pytest.approx(cm_loss, rel=1e-3)
    # ... and the search only goes down from there
    dam_loss = sum(float(np.sum((synthesize(result.model, u.events, u.times) - u.values) ** 2)) for u in data)
    assert dam_loss <= cm_loss * (1 + 1e-6)
    # with polynomial animemes it does better than Cohen-Massaro's constant targets
    richer = fit_dam(data, channels=list(CHANNELS), start=cm, **{**settings, "order": 2, "hold_ends": 1.5})
    assert richer.train_rmse < math.sqrt(cm_loss / sum(u.values.size for u in data))
    # the leading silence's own class starts with the silence's dominance (its own target is
    # solved for): at the start it is Cohen-Massaro or better
    lead = fit_dam(data, channels=list(CHANNELS), start=cm, **{**settings, "lead_silence": True})
    assert lead.model.classes[-1] == "sil_lead"
    assert lead.model.metadata["training"]["start_objective"] <= cm_loss * (1 + 1e-3)
    lead_loss = sum(float(np.sum((synthesize(lead.model, u.events, u.times) - u.values) ** 2)) for u in data)
    assert lead_loss <= cm_loss * (1 + 1e-6)


def test_a_fit_for_a_lookahead_streams_exactly_its_offline_output(rng):
    from dam_live.stream import StreamingEvaluator

    true = _true_model(rng, form="normalised")
    utterances = _utterances(rng, true, n=6)
    fitted = _fit(utterances, true, anticipation_limit=0.08, taper=True, max_rounds=3).model
    assert fitted.anticipation_limit == 0.08 and fitted.anticipation() <= 0.08
    u = utterances[0]
    stream = StreamingEvaluator(fitted)
    frames, pushed = [], 0
    for t in u.times:
        while pushed < len(u.events) and u.events[pushed].start - 0.08 <= t:
            stream.push(u.events[pushed])
            pushed += 1
        frames.append(stream.frame(t))
    np.testing.assert_allclose(np.array(frames), synthesize(fitted, u.events, u.times), atol=1e-9)
    assert stream.stats["late"] == 0


def test_validation_stops_the_search_where_held_out_error_is_lowest(rng):
    true = _true_model(rng, form="normalised")
    noisy = lambda us: [Utterance(u.uid, u.events, u.times, u.values + rng.normal(0, 0.05, u.values.shape), CHANNELS)  # noqa: E731
                        for u in us]
    train, held = noisy(_utterances(rng, true, n=4)), noisy(_utterances(rng, true, n=4))
    result = _fit(train, true, per_channel_spans=True, per_channel_weights=True, ridge=1e-6, validation=held,
                  validation_patience=3)
    record = result.model.metadata["training"]["validation"]
    assert record["n_utterances"] == 4 and record["rmse"][record["best_iteration"]] == min(record["rmse"])
    # it stopped after 3 iterations without a better held-out score
    assert len(record["rmse"]) - 1 - record["best_iteration"] == 3 and "validation" in result.info["stop_reason"]
    # the model is the best-scoring iterate: its held-out error is that minimum
    from dam_live.train.evaluate import predict_offline

    error = np.concatenate([predict_offline(result.model, u, CHANNELS) - u.values for u in held])
    assert float(np.sqrt(np.mean(error**2))) == pytest.approx(min(record["rmse"]), rel=1e-3)


def test_the_pose_prior_pulls_each_class_toward_its_recorded_pose(rng):
    from dam_live.train.baselines import fit_static

    true = _true_model(rng, form="normalised")
    utterances = _utterances(rng, true, n=6)
    static = fit_static(utterances, channels=CHANNELS, classes=CLASSES, min_frames=1)
    for fix_rest in (False, True):
        free = _fit(utterances, true, order=0, fix_rest=fix_rest, max_rounds=2).model
        held = _fit(utterances, true, order=0, fix_rest=fix_rest, max_rounds=2, pose_prior=1e7).model
        pose = lambda m: m.rest_pose + m.coefficients[:, 0, :]  # noqa: E731
        far = np.abs(pose(free) - static.poses).max()
        assert np.abs(pose(held) - static.poses).max() < 1e-3 < far


def test_silence_at_rest_holds_the_silence_animeme_at_zero(rng):
    true = _true_model(rng, form="normalised")
    utterances = _utterances(rng, true, n=6)
    fitted = _fit(utterances, true, fix_rest=True, silence_at_rest=True, max_rounds=2).model
    np.testing.assert_array_equal(fitted.coefficients[fitted.classes.index("sil")], 0.0)
    assert np.abs(fitted.coefficients[fitted.classes.index("AA")]).max() > 0


def test_the_leading_silence_gets_its_own_class_and_holds(rng):
    true = _true_model(rng, form="normalised")
    utterances = _utterances(rng, true, n=6)
    fitted = _fit(utterances, true, lead_silence=True, silence_hold=0.2, hold_ends=True, max_rounds=2).model
    assert fitted.classes[-1] == "sil_lead" and fitted.silence_hold == 0.2
    holds = fitted.hold_array()
    assert holds[fitted.classes.index("sil")] == 0.2 and holds[-1] == -0.2
    # the two silences learn different animemes (the data's leading silence is not the trailing one)
    assert not np.allclose(fitted.coefficients[-1], fitted.coefficients[fitted.classes.index("sil")])
    # the fit's saved model reproduces its recorded training error (classes assigned as the fit assigned them)
    loss = sum(float(np.sum((synthesize(fitted, u.events, u.times) - u.values) ** 2)) for u in utterances)
    size = sum(u.values.size for u in utterances)
    assert math.sqrt(loss / size) == pytest.approx(fitted.metadata["training"]["train_rmse"], rel=1e-4, abs=1e-6)
    speech_first = [Utterance(u.uid, u.events[1:], u.times, u.values, u.channels) for u in utterances]
    with pytest.raises(TrainingError, match="lead_silence"):
        _fit(speech_first, true, lead_silence=True)


def test_with_silence_holds_the_fixed_rest_is_the_face_settled_after_speech(rng):
    true = _true_model(rng, form="normalised")
    utterances = _utterances(rng, true, n=6)
    fitted = _fit(utterances, true, lead_silence=True, silence_hold=0.1, fix_rest=True, max_rounds=2).model
    silence = fitted.classes.index("sil")
    assert fitted.coefficients[silence, 0].tolist() == [0.0] * len(CHANNELS)  # A_sil(0) is the rest pose
    settled = []
    for u in utterances:
        last = u.events[-1]  # the trailing silence, 0.3 s long
        settled.append(u.values[(u.times >= last.start + 0.1) & (u.times < last.end)])
    np.testing.assert_allclose(fitted.rest_pose, np.concatenate(settled).mean(axis=0), atol=1e-6)


def test_a_fit_with_a_carry_over_limit_keeps_it_and_is_the_model_s_own_output(rng):
    # The fit sees the window the synthesis applies: its training error is the model's.
    true = _true_model(rng, form="normalised")
    utterances = _utterances(rng, true, n=6)
    fitted = _fit(utterances, true, carryover_limit=0.1, taper=True, max_rounds=3)
    model = fitted.model
    assert model.carryover_limit == 0.1
    error = np.concatenate([synthesize(model, u.events, u.times) - u.values for u in utterances])
    assert fitted.train_rmse == pytest.approx(float(np.sqrt(np.mean(error**2))), rel=1e-6)
    u = utterances[0]  # nothing left of any phoneme once the last has ended by more than the limit
    np.testing.assert_allclose(synthesize(model, u.events, np.array([u.events[-1].end + 0.11]))[0],
                               model.rest_pose, atol=1e-12)
