"""The training kernels against plain NumPy references and finite differences."""

from __future__ import annotations

import numpy as np
import pytest
from factories import packed_slices as _utterances
from factories import random_packed as _packed
from factories import small_model

from dam_live.errors import TrainingError
from dam_live.kernels import training
from dam_live.phonemes import PHONEMES
from dam_live.reference import evaluate_reference
from dam_live.timeline import Instances

K, C, M = 4, 3, 3
#: Class 0 (silence) plays its animeme's first half over 0.2 s after its start, then holds A(0).
HOLD = np.array([0.2, 0.0, 0.0, 0.0])


def _assert_matches_reference(pred, model, p):
    """pred (T, C) of packed utterances p equals the NumPy reference evaluator's."""
    for f, j in _utterances(p):
        n = j.stop - j.start
        instances = Instances(p["cls"][j], p["mu"][j], p["dur"][j], p["dspan"][j], np.full(n, np.inf))
        np.testing.assert_allclose(pred[f], evaluate_reference(model, instances, p["times"][f]), atol=1e-12)


def _model(coef, rest, before, after, *, normalised, truncation):
    return small_model(
        None, [f"c{i}" for i in range(C)], classes=PHONEMES[:K], order=coef.shape[1] - 1, coefficients=coef,
        sigma=before, sigma_after=after, rest_pose=rest, truncation=truncation,
        output_form="normalised" if normalised else "sum", epsilon=1e-4,
    )


def _dam_design(p, before, after, channel, *, normalised, truncation, order=M, epsilon=1e-4, weight=None):
    """Dense design matrix Phi (T, 1 + K (M+1)) for one channel's spans (and dominance weights)."""
    phi = np.zeros((p["times"].size, 1 + K * (order + 1)))
    phi[:, 0] = 1.0
    for f, j in _utterances(p):
        t = p["times"][f][:, None]
        dt = t - p["mu"][j][None, :]
        k = p["cls"][j]
        span = np.where(dt <= 0, before[k, channel], after[k, channel]) * p["dspan"][j]
        d = np.where(np.abs(dt) <= truncation * span, np.exp(-(dt**2) / (2 * span**2)), 0.0)
        if weight is not None:
            d = weight[k, channel] * d
        if normalised:
            d = d / (epsilon + d.sum(axis=1, keepdims=True))
        u = dt / p["dur"][j]
        rows = np.arange(f.start, f.stop)
        for a in range(k.size):
            for m in range(order + 1):
                phi[rows, 1 + k[a] * (order + 1) + m] += d[:, a] * u[:, a] ** m
    return phi


@pytest.mark.parametrize("normalised", [False, True])
@pytest.mark.parametrize("per_channel", [False, True])
def test_dam_gram_matches_dense_design(rng, normalised, per_channel):
    p = _packed(rng)
    before = rng.uniform(0.3, 1.2, (K, C))
    after = rng.uniform(0.3, 1.2, (K, C))
    if not per_channel:
        before[:] = before[:, :1]
        after[:] = after[:, :1]
    y = rng.normal(0, 0.3, (p["times"].size, C))
    gram, rhs = training.train_dam_gram(
        p["times"], p["frame_offsets"], p["cls"], p["mu"], p["dur"], p["dspan"], p["instance_offsets"],
        before, after, order=M, truncation=3.0, epsilon=1e-4, normalised=normalised, targets=y,
        channel_shared=not per_channel,
    )
    assert gram.shape == ((C if per_channel else 1), 1 + K * (M + 1), 1 + K * (M + 1))
    for c in range(C):
        phi = _dam_design(p, before, after, c, normalised=normalised, truncation=3.0)
        g = gram[c if per_channel else 0]
        np.testing.assert_allclose(g, phi.T @ phi, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(rhs[:, c], phi.T @ y[:, c], rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("normalised", [False, True])
def test_dam_loss_prediction_matches_reference_evaluator(rng, normalised):
    p = _packed(rng)
    coef = rng.normal(0, 0.3, (K, M + 1, C))
    rest = rng.uniform(0, 0.2, C)
    before, after = rng.uniform(0.3, 1.2, (K, C)), rng.uniform(0.3, 1.2, (K, C))
    y = rng.normal(0, 0.3, (p["times"].size, C))
    loss, pred, *_ = training.train_dam_loss(
        p["times"], p["frame_offsets"], p["cls"], p["mu"], p["dur"], p["dspan"], p["instance_offsets"],
        coef, before, after, rest, truncation=3.0, epsilon=1e-4, normalised=normalised, targets=y,
    )
    model = _model(coef, rest, before, after, normalised=normalised, truncation=3.0)
    _assert_matches_reference(pred, model, p)
    assert loss == pytest.approx(float(np.sum((pred - y) ** 2)), rel=1e-12)


@pytest.mark.parametrize("normalised", [False, True])
def test_dam_loss_gradient_matches_finite_differences(rng, normalised):
    p = _packed(rng)
    coef = rng.normal(0, 0.3, (K, M + 1, C))
    rest = rng.uniform(0, 0.2, C)
    before, after = rng.uniform(0.3, 1.0, (K, C)), rng.uniform(0.3, 1.0, (K, C))
    y = rng.normal(0, 0.3, (p["times"].size, C))
    lead = 0.013

    def loss(b, a, shift):
        # truncation 30: the support edge (not differentiated) never moves in range
        return training.train_dam_loss(
            p["times"], p["frame_offsets"], p["cls"], p["mu"] - shift, p["dur"], p["dspan"],
            p["instance_offsets"], coef, b, a, rest, truncation=30.0, epsilon=1e-4,
            normalised=normalised, targets=y,
        )

    result = loss(before, after, lead)
    grad_before, grad_after, grad_lead = result.grad_before, result.grad_after, result.grad_lead
    h = 1e-6
    for k, c in [(0, 0), (1, 2), (3, 1)]:
        e = np.zeros((K, C))
        e[k, c] = h
        numeric_b = (loss(before * np.exp(e), after, lead)[0] - loss(before * np.exp(-e), after, lead)[0]) / (2 * h)
        numeric_a = (loss(before, after * np.exp(e), lead)[0] - loss(before, after * np.exp(-e), lead)[0]) / (2 * h)
        assert grad_before[k, c] == pytest.approx(numeric_b, rel=1e-5, abs=1e-6)
        assert grad_after[k, c] == pytest.approx(numeric_a, rel=1e-5, abs=1e-6)
    numeric_lead = (loss(before, after, lead + h)[0] - loss(before, after, lead - h)[0]) / (2 * h)
    assert grad_lead == pytest.approx(numeric_lead, rel=1e-5, abs=1e-6)
    assert abs(grad_lead) > 1e-3  # the check is not vacuous


def test_weighted_gram_matches_dense_design(rng):
    p = _packed(rng)
    before, after = rng.uniform(0.3, 1.2, (K, C)), rng.uniform(0.3, 1.2, (K, C))
    weight = np.exp(rng.normal(0, 1, (K, C)))
    y = rng.normal(0, 0.3, (p["times"].size, C))
    gram, rhs = training.train_dam_gram(
        p["times"], p["frame_offsets"], p["cls"], p["mu"], p["dur"], p["dspan"], p["instance_offsets"],
        before, after, order=M, truncation=3.0, epsilon=1e-4, normalised=True, targets=y,
        channel_shared=False, weight=weight,
    )
    for c in range(C):
        # A weight scales each instance's dominance, spans unchanged.
        phi = _dam_design(p, before, after, c, normalised=True, truncation=3.0, weight=weight)
        np.testing.assert_allclose(gram[c], phi.T @ phi, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(rhs[:, c], phi.T @ y[:, c], rtol=1e-10, atol=1e-10)


def test_weighted_loss_matches_reference_and_finite_differences(rng):
    p = _packed(rng)
    coef = rng.normal(0, 0.3, (K, M + 1, C))
    rest = rng.uniform(0, 0.2, C)
    before, after = rng.uniform(0.3, 1.0, (K, C)), rng.uniform(0.3, 1.0, (K, C))
    weight = np.exp(rng.normal(0, 0.7, (K, C)))
    y = rng.normal(0, 0.3, (p["times"].size, C))

    def loss(w, truncation=30.0):
        return training.train_dam_loss(
            p["times"], p["frame_offsets"], p["cls"], p["mu"], p["dur"], p["dspan"],
            p["instance_offsets"], coef, before, after, rest, truncation=truncation, epsilon=1e-4,
            normalised=True, targets=y, weight=w,
        )

    _, pred, *_ = loss(weight, truncation=3.0)
    model = _model(coef, rest, before, after, normalised=True, truncation=3.0).replace(weight=weight)
    _assert_matches_reference(pred, model, p)
    grad_weight = loss(weight).grad_weight
    h = 1e-6
    for k, c in [(0, 0), (1, 2), (3, 1), (2, 0)]:
        e = np.zeros((K, C))
        e[k, c] = h
        numeric = (loss(weight * np.exp(e))[0] - loss(weight * np.exp(-e))[0]) / (2 * h)
        assert grad_weight[k, c] == pytest.approx(numeric, rel=1e-5, abs=1e-7)
    assert np.abs(grad_weight).max() > 1e-3  # the check is not vacuous
    # No weights are ones as weights.
    plain = training.train_dam_loss(
        p["times"], p["frame_offsets"], p["cls"], p["mu"], p["dur"], p["dspan"], p["instance_offsets"],
        coef, before, after, rest, truncation=3.0, epsilon=1e-4, normalised=True, targets=y,
    )
    ones = loss(np.ones((K, C)), truncation=3.0)
    assert plain.loss == ones.loss


def test_held_ends_gram_loss_and_lead_gradient(rng):
    p = _packed(rng)
    coef = rng.normal(0, 0.3, (K, M + 1, C))
    rest = rng.uniform(0, 0.2, C)
    before, after = rng.uniform(0.3, 1.0, (K, C)), rng.uniform(0.3, 1.0, (K, C))
    y = rng.normal(0, 0.3, (p["times"].size, C))

    def loss(shift, truncation=30.0):
        return training.train_dam_loss(
            p["times"], p["frame_offsets"], p["cls"], p["mu"] - shift, p["dur"], p["dspan"],
            p["instance_offsets"], coef, before, after, rest, truncation=truncation, epsilon=1e-4,
            normalised=True, targets=y, clamp=0.5,
        )

    _, pred, *_ = loss(0.0, truncation=3.0)
    model = _model(coef, rest, before, after, normalised=True, truncation=3.0).replace(hold_ends=True)
    _assert_matches_reference(pred, model, p)
    unclamped = training.train_dam_loss(
        p["times"], p["frame_offsets"], p["cls"], p["mu"], p["dur"], p["dspan"], p["instance_offsets"],
        coef, before, after, rest, truncation=3.0, epsilon=1e-4, normalised=True, targets=y,
    )[1]
    assert np.abs(pred - unclamped).max() > 1e-3  # clamping changes the output
    lead, h = 0.011, 1e-6
    grad_lead = loss(lead).grad_lead
    numeric = (loss(lead + h)[0] - loss(lead - h)[0]) / (2 * h)
    assert grad_lead == pytest.approx(numeric, rel=1e-5, abs=1e-6)
    # The design matrix holds the clamped powers of u.
    gram, _ = training.train_dam_gram(
        p["times"], p["frame_offsets"], p["cls"], p["mu"], p["dur"], p["dspan"], p["instance_offsets"],
        before, after, order=M, truncation=3.0, epsilon=1e-4, normalised=True, targets=y,
        channel_shared=False, clamp=0.5,
    )
    coef_flat = np.concatenate([[0.0], coef[:, :, 0].ravel()])
    fitted = pred[:, 0] - rest[0]
    # Phi a = the model's offsets from rest for channel 0: check a^T G a = |Phi a|^2.
    assert coef_flat @ gram[0] @ coef_flat == pytest.approx(float(fitted @ fitted), rel=1e-9)


def test_exponential_dominance_gram_loss_and_gradients(rng):
    p = _packed(rng)
    coef = rng.normal(0, 0.3, (K, M + 1, C))
    rest = rng.uniform(0, 0.2, C)
    before, after = rng.uniform(0.3, 1.0, (K, C)), rng.uniform(0.3, 1.0, (K, C))
    weight = np.exp(rng.normal(0, 0.5, (K, C)))
    y = rng.normal(0, 0.3, (p["times"].size, C))

    def loss(b, a, shift, truncation=60.0):
        return training.train_dam_loss(
            p["times"], p["frame_offsets"], p["cls"], p["mu"] - shift, p["dur"], p["dspan"],
            p["instance_offsets"], coef, b, a, rest, truncation=truncation, epsilon=1e-4,
            normalised=True, targets=y, weight=weight, power=1.0,
        )

    _, pred, *_ = loss(before, after, 0.0, truncation=8.0)
    model = _model(coef, rest, before, after, normalised=True, truncation=8.0).replace(
        weight=weight, dominance="exponential"
    )
    _assert_matches_reference(pred, model, p)
    lead, h = 0.013, 1e-6
    result = loss(before, after, lead)
    grad_before, grad_after, grad_lead = result.grad_before, result.grad_after, result.grad_lead
    for k, c in [(0, 0), (1, 2), (3, 1)]:
        e = np.zeros((K, C))
        e[k, c] = h
        numeric_b = (loss(before * np.exp(e), after, lead)[0] - loss(before * np.exp(-e), after, lead)[0]) / (2 * h)
        numeric_a = (loss(before, after * np.exp(e), lead)[0] - loss(before, after * np.exp(-e), lead)[0]) / (2 * h)
        assert grad_before[k, c] == pytest.approx(numeric_b, rel=1e-5, abs=1e-6)
        assert grad_after[k, c] == pytest.approx(numeric_a, rel=1e-5, abs=1e-6)
    numeric_lead = (loss(before, after, lead + h)[0] - loss(before, after, lead - h)[0]) / (2 * h)
    assert grad_lead == pytest.approx(numeric_lead, rel=1e-5, abs=1e-6)
    # The design matrix reproduces the prediction: a^T G a = |Phi a|^2 per channel.
    gram, _ = training.train_dam_gram(
        p["times"], p["frame_offsets"], p["cls"], p["mu"], p["dur"], p["dspan"], p["instance_offsets"],
        before, after, order=M, truncation=8.0, epsilon=1e-4, normalised=True, targets=y,
        channel_shared=False, weight=weight, power=1.0,
    )
    for c in range(C):
        a = np.concatenate([[0.0], coef[:, :, c].ravel()])
        offset = pred[:, c] - rest[c]
        assert a @ gram[c] @ a == pytest.approx(float(offset @ offset), rel=1e-9)


def test_cholesky_solve_matches_numpy_and_rejects_indefinite(rng):
    a = rng.normal(size=(7, 7))
    a = a @ a.T + 0.1 * np.eye(7)
    b = rng.normal(size=(7, 3))
    np.testing.assert_allclose(training.cholesky_solve(a, b), np.linalg.solve(a, b), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(training.cholesky_solve(a, b[:, 0]), np.linalg.solve(a, b[:, 0]), rtol=1e-10)
    with pytest.raises(TrainingError, match="positive definite"):
        training.cholesky_solve(-np.eye(3), np.ones(3))


def test_packing_offsets_are_checked(rng):
    p = _packed(rng)
    bad = p["frame_offsets"].copy()
    bad[-1] += 1
    with pytest.raises(TrainingError, match="frame_offsets"):
        training.train_dam_gram(
            p["times"], bad, p["cls"], p["mu"], p["dur"], p["dspan"], p["instance_offsets"],
            np.ones((K, C)), np.ones((K, C)), order=M, truncation=3.0, epsilon=1e-4, normalised=False,
            targets=np.zeros((p["times"].size, C)), channel_shared=True,
        )


@pytest.mark.slow  # compiles the parallel training kernels (half a minute without numba's cache)
def test_parallel_kernels_agree_with_the_serial_path(rng, monkeypatch):
    p = _packed(rng, sizes=(6, 9, 4, 7, 5, 8, 3, 6, 5, 4))
    T = p["times"].size
    coef = rng.normal(0, 0.3, (K, M + 1, C))
    rest = rng.uniform(0, 0.2, C)
    before, after = rng.uniform(0.3, 1.0, (K, C)), rng.uniform(0.3, 1.0, (K, C))
    y = rng.normal(0, 0.3, (T, C))

    def run_all():
        packed = (p["times"], p["frame_offsets"], p["cls"], p["mu"], p["dur"], p["dspan"], p["instance_offsets"])
        gram = training.train_dam_gram(*packed, before, after, order=M, truncation=3.0, epsilon=1e-4,
                                      normalised=True, targets=y, channel_shared=False)
        loss = training.train_dam_loss(*packed, coef, before, after, rest, truncation=3.0, epsilon=1e-4,
                                      normalised=False, targets=y)
        return [gram, loss]

    serial = run_all()
    monkeypatch.setattr(training, "_PARALLEL_MIN_WORK", 0)
    parallel = run_all()
    for a, b in zip(serial, parallel):
        for x, z in zip(a, b):
            np.testing.assert_allclose(x, z, rtol=1e-10, atol=1e-12)


def _general_dominance(rng, *, taper):
    """Random spans, weights, centre offsets and shape exponents (one a Gaussian, one exponential)."""
    before, after = rng.uniform(0.3, 1.0, (K, C)), rng.uniform(0.3, 1.0, (K, C))
    weight = np.exp(rng.normal(0, 0.5, (K, C)))
    offset = rng.uniform(-0.04, 0.04, (K, C))
    power = np.array([2.0, 1.0, *rng.uniform(0.8, 3.0, K - 2)])
    return dict(before=before, after=after, weight=weight, offset=offset, power=power, taper=taper)


@pytest.mark.parametrize("taper", [False, True])
def test_general_dominance_gram_and_loss_match_the_reference_model(rng, taper):
    p = _packed(rng)
    g = _general_dominance(rng, taper=taper)
    coef = rng.normal(0, 0.3, (K, M + 1, C))
    rest = rng.uniform(0, 0.2, C)
    y = rng.normal(0, 0.3, (p["times"].size, C))
    options = dict(weight=g["weight"], offset=g["offset"], power=g["power"], taper=taper, clamp=1.5,
                   window=(0.08, 0.05), lead=0.01, min_duration=0.1, duration_cap=0.3, plateau=0.2, hold=HOLD)
    packed = (p["times"], p["frame_offsets"], p["cls"], p["mu"], p["dur"], p["dspan"], p["instance_offsets"])
    packed = (p["times"], p["frame_offsets"], p["cls"], p["mu"] - 0.01, p["dur"], p["dspan"], p["instance_offsets"])
    result = training.train_dam_loss(*packed, coef, g["before"], g["after"], rest, truncation=4.0, epsilon=1e-3,
                                     normalised=True, targets=y, **options)
    model = _model(coef, rest, g["before"], g["after"], normalised=True, truncation=4.0).replace(
        weight=g["weight"], offset=g["offset"], power=g["power"], taper=taper, hold_ends=1.5, epsilon=1e-3,
        anticipation_limit=0.08, carryover_limit=0.05, lead=0.01, min_duration=0.1, plateau=0.2,
        silence_hold=float(HOLD[0]),
    )
    _assert_matches_reference(result.pred, model, {**p, "mu": p["mu"] - 0.01})
    gram, _ = training.train_dam_gram(*packed, g["before"], g["after"], order=M, truncation=4.0, epsilon=1e-3,
                                      normalised=True, targets=y, channel_shared=False, **options)
    for c in range(C):  # the design reproduces the prediction: a^T G a = |Phi a|^2
        a = np.concatenate([[0.0], coef[:, :, c].ravel()])
        mix = result.pred[:, c] - rest[c]
        assert a @ gram[c] @ a == pytest.approx(float(mix @ mix), rel=1e-9)


@pytest.mark.parametrize("taper", [False, True])
def test_general_dominance_gradients_match_finite_differences(rng, taper):
    p = _packed(rng)
    g = _general_dominance(rng, taper=taper)
    coef = rng.normal(0, 0.3, (K, M + 1, C))
    rest = rng.uniform(0, 0.2, C)
    y = rng.normal(0, 0.3, (p["times"].size, C))
    # Without a taper the truncation edge is not differentiated: put it out of reach.
    truncation = 4.0 if taper else 40.0

    def loss(before=g["before"], after=g["after"], weight=g["weight"], offset=g["offset"], power=g["power"],
             shift=0.013):
        return training.train_dam_loss(
            p["times"], p["frame_offsets"], p["cls"], p["mu"] - shift, p["dur"], p["dspan"],
            p["instance_offsets"], coef, before, after, rest, truncation=truncation, epsilon=1e-3,
            normalised=True, targets=y, weight=weight, offset=offset, power=power, taper=taper, clamp=1.5,
            window=(0.08, 0.05), lead=shift, min_duration=0.1, duration_cap=0.3, plateau=0.2, hold=HOLD,
            want_power=True,
        )

    result = loss()
    h = 1e-6
    for k, c in [(0, 0), (1, 2), (3, 1), (2, 0)]:
        e = np.zeros((K, C))
        e[k, c] = h
        for name, grad, up, down in [
            ("before", result.grad_before, dict(before=g["before"] * np.exp(e)), dict(before=g["before"] * np.exp(-e))),
            ("after", result.grad_after, dict(after=g["after"] * np.exp(e)), dict(after=g["after"] * np.exp(-e))),
            ("weight", result.grad_weight, dict(weight=g["weight"] * np.exp(e)), dict(weight=g["weight"] * np.exp(-e))),
            ("offset", result.grad_offset, dict(offset=g["offset"] + e), dict(offset=g["offset"] - e)),
        ]:
            numeric = (loss(**up).loss - loss(**down).loss) / (2 * h)
            assert grad[k, c] == pytest.approx(numeric, rel=1e-4, abs=1e-6), (name, k, c)
    for k in range(K):
        e = np.zeros(K)
        e[k] = h
        numeric = (loss(power=g["power"] + e).loss - loss(power=g["power"] - e).loss) / (2 * h)
        assert result.grad_power[k] == pytest.approx(numeric, rel=1e-4, abs=1e-6), k
    numeric = (loss(shift=0.013 + h).loss - loss(shift=0.013 - h).loss) / (2 * h)
    assert result.grad_lead == pytest.approx(numeric, rel=1e-4, abs=1e-6)
    # the checks are not vacuous
    assert min(np.abs(result.grad_offset).max(), np.abs(result.grad_power).max(), abs(result.grad_lead)) > 1e-3


def test_taper_makes_every_dominance_reach_zero_at_the_truncation(rng):
    times = np.arange(0.0, 2.0, 0.001)
    one = dict(cls=np.array([1], np.int32), mu=np.array([1.0]), dur=np.array([0.2]), dspan=np.array([0.2]))
    coef = np.zeros((K, M + 1, C))
    coef[:, 0, :] = 1.0  # the sum form with a constant animeme shows the dominance itself
    spans = rng.uniform(0.5, 1.0, (K, C))
    largest_step = {}
    for taper in (False, True):
        result = training.train_dam_loss(
            times, [0, times.size], one["cls"], one["mu"], one["dur"], one["dspan"], [0, 1], coef, spans, spans,
            np.zeros(C), truncation=3.0, epsilon=1e-3, normalised=False, targets=np.zeros((times.size, C)),
            power=1.0, taper=taper,
        )
        assert result.pred.max() > 0.99 and result.pred[0].max() == result.pred[-1].max() == 0.0
        largest_step[taper] = np.abs(np.diff(result.pred, axis=0)).max()
    assert largest_step[False] > 0.04  # exp(-3): the cut at the truncation is a jump
    assert largest_step[True] < 0.02  # with the taper the dominance reaches zero there
