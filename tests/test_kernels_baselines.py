"""The baselines' training kernels (Cohen-Massaro, MMM) against NumPy references and finite differences."""

from __future__ import annotations

import numpy as np
import pytest
from factories import packed_slices as _utterances
from factories import random_packed as _packed

from dam_live.errors import TrainingError
from dam_live.kernels import baselines, training

K, C = 4, 3


def _cm_reference(p, alpha, theta_back, theta_fwd, offset, target, power):
    pred = np.zeros((p["times"].size, C))
    for f, j in _utterances(p):
        t = p["times"][f][:, None, None]
        k = p["cls"][j]
        tau = t - p["mu"][j][None, :, None] - offset[k][None]
        theta = np.where(tau < 0, theta_back[k][None], theta_fwd[k][None])
        d = alpha[k][None] * np.exp(-theta * np.abs(tau) ** power)
        pred[f] = (d * target[k][None]).sum(axis=1) / d.sum(axis=1)
    return pred


@pytest.mark.parametrize("power", [1.0, 2.0])
def test_cohen_massaro_loss_matches_reference_and_finite_differences(rng, power):
    p = _packed(rng)
    alpha = rng.uniform(0.5, 2, (K, C))
    theta_back, theta_fwd = rng.uniform(5, 30, (K, C)), rng.uniform(5, 30, (K, C))
    offset = rng.uniform(-0.03, 0.03, (K, C))
    target = rng.normal(0, 0.5, (K, C))
    y = rng.normal(0, 0.3, (p["times"].size, C))

    def run(a, tb, tf, off):
        return baselines.train_cm_loss(
            p["times"], p["frame_offsets"], p["cls"], p["mu"], p["instance_offsets"], a, tb, tf, off,
            target, power=power, targets=y,
        )

    loss, pred, *grads = run(alpha, theta_back, theta_fwd, offset)
    np.testing.assert_allclose(pred, _cm_reference(p, alpha, theta_back, theta_fwd, offset, target, power), atol=1e-12)
    assert loss == pytest.approx(float(np.sum((pred - y) ** 2)), rel=1e-12)
    h = 1e-6
    params = [alpha, theta_back, theta_fwd, offset]
    for which in range(4):
        k, c = [(0, 0), (1, 1), (2, 2), (3, 0)][which]
        e = np.zeros((K, C))
        e[k, c] = h
        up, down = list(params), list(params)
        if which < 3:  # log-parameter
            up[which], down[which] = params[which] * np.exp(e), params[which] * np.exp(-e)
        else:
            up[which], down[which] = params[which] + e, params[which] - e
        numeric = (run(*up)[0] - run(*down)[0]) / (2 * h)
        assert grads[which][k, c] == pytest.approx(numeric, rel=1e-5, abs=1e-7)


def test_cohen_massaro_projected_solves_targets_and_keeps_gradients(rng):
    p = _packed(rng)
    alpha = rng.uniform(0.5, 2, (K, C))
    theta_back, theta_fwd = rng.uniform(5, 30, (K, C)), rng.uniform(5, 30, (K, C))
    offset = rng.uniform(-0.03, 0.03, (K, C))
    y = rng.normal(0, 0.3, (p["times"].size, C))
    ridge = 1e-3
    loss, pred, target, *grads = baselines.train_cm_projected(
        p["times"], p["frame_offsets"], p["cls"], p["mu"], p["instance_offsets"], alpha, theta_back,
        theta_fwd, offset, power=1.0, ridge=ridge, targets=y,
    )
    for c in range(C):  # targets: the dense ridge least-squares solution
        phi = np.zeros((p["times"].size, K))
        for k in range(K):
            unit = np.zeros((K, C))
            unit[k] = 1.0
            phi[:, k] = _cm_reference(p, alpha, theta_back, theta_fwd, offset, unit, 1.0)[:, c]
        expected = np.linalg.solve(phi.T @ phi + ridge * np.eye(K), phi.T @ y[:, c])
        np.testing.assert_allclose(target[:, c], expected, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(pred, _cm_reference(p, alpha, theta_back, theta_fwd, offset, target, 1.0), atol=1e-12)
    assert loss == pytest.approx(float(np.sum((pred - y) ** 2) + ridge * np.sum(target**2)), rel=1e-10)
    # Envelope theorem: the gradients are those of the plain loss at the solved targets.
    _, _, *plain = baselines.train_cm_loss(
        p["times"], p["frame_offsets"], p["cls"], p["mu"], p["instance_offsets"], alpha, theta_back,
        theta_fwd, offset, target, power=1.0, targets=y,
    )
    for got, want in zip(grads, plain):
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)

@pytest.mark.parametrize("order", [1, 2])
def test_mmm_trajectory_matches_dense_solve_and_gradients(rng, order):
    p = _packed(rng, sizes=(3, 5, 2), step=0.04)
    T = p["times"].size
    labels = rng.integers(0, K, T).astype(np.int32)
    weights = rng.uniform(0.5, 1.5, T)
    means = rng.normal(0, 0.5, (K, C))
    precision = rng.uniform(1, 10, (K, C))
    smoothing = rng.uniform(0.5, 5, C)
    y = rng.normal(0, 0.3, (T, C))

    def run(m, s):
        return baselines.train_mmm_loss(
            p["frame_offsets"], labels, weights, m, s, smoothing=smoothing, order=order, targets=y,
        )

    loss, pred, grad_means, grad_log_precision = run(means, precision)
    for f, _ in _utterances(p):
        n = f.stop - f.start
        w = np.diff(np.eye(n), n=order, axis=0)
        for c in range(C):
            b = np.diag(weights[f] ** 2 * precision[labels[f], c])
            expected = np.linalg.solve(b + smoothing[c] * w.T @ w, b @ means[labels[f], c])
            np.testing.assert_allclose(pred[f, c], expected, atol=1e-10)
    assert loss == pytest.approx(float(np.sum((pred - y) ** 2)), rel=1e-12)
    h = 1e-6
    for k, c in [(0, 0), (2, 1), (3, 2)]:
        e = np.zeros((K, C))
        e[k, c] = h
        numeric_m = (run(means + e, precision)[0] - run(means - e, precision)[0]) / (2 * h)
        numeric_s = (run(means, precision * np.exp(e))[0] - run(means, precision * np.exp(-e))[0]) / (2 * h)
        assert grad_means[k, c] == pytest.approx(numeric_m, rel=1e-5, abs=1e-7)
        assert grad_log_precision[k, c] == pytest.approx(numeric_s, rel=1e-5, abs=1e-7)

def test_cohen_massaro_targets_without_ridge_and_an_unseen_class_raise_training_error(rng):
    p = _packed(rng)
    p["cls"][:] = np.minimum(p["cls"], K - 2)  # class K - 1 never occurs: its row of the system is empty
    with pytest.raises(TrainingError, match="positive definite"):
        baselines.train_cm_projected(
            p["times"], p["frame_offsets"], p["cls"], p["mu"], p["instance_offsets"], np.ones((K, C)),
            np.full((K, C), 10.0), np.full((K, C), 10.0), np.zeros((K, C)), power=1.0, ridge=0.0,
            targets=np.zeros((p["times"].size, C)),
        )

def test_mmm_order_is_checked():
    with pytest.raises(TrainingError, match="order"):
        baselines.train_mmm_loss(np.array([0, 2]), np.zeros(2, np.int32), np.ones(2), np.zeros((1, 1)),
                                np.ones((1, 1)), smoothing=1.0, order=3, targets=np.zeros((2, 1)))

def test_cohen_massaro_projected_with_uneven_frame_times(rng):
    """Uneven frames take the plain exp path (not the geometric recurrence)."""
    p = _packed(rng)
    p["times"] = p["times"] + rng.uniform(0, 0.005, p["times"].size)  # still increasing
    alpha = rng.uniform(0.5, 2, (K, C))
    theta_back, theta_fwd = rng.uniform(5, 30, (K, C)), rng.uniform(5, 30, (K, C))
    offset = rng.uniform(-0.03, 0.03, (K, C))
    y = rng.normal(0, 0.3, (p["times"].size, C))
    loss, pred, target, *grads = baselines.train_cm_projected(
        p["times"], p["frame_offsets"], p["cls"], p["mu"], p["instance_offsets"], alpha, theta_back,
        theta_fwd, offset, power=1.0, ridge=1e-3, targets=y,
    )
    np.testing.assert_allclose(pred, _cm_reference(p, alpha, theta_back, theta_fwd, offset, target, 1.0), atol=1e-12)
    _, _, *plain = baselines.train_cm_loss(
        p["times"], p["frame_offsets"], p["cls"], p["mu"], p["instance_offsets"], alpha, theta_back,
        theta_fwd, offset, target, power=1.0, targets=y,
    )
    for got, want in zip(grads, plain):
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)

@pytest.mark.slow  # compiles the parallel training kernels (half a minute without numba's cache)
def test_parallel_kernels_agree_with_the_serial_path(rng, monkeypatch):
    p = _packed(rng, sizes=(6, 9, 4, 7, 5, 8, 3, 6, 5, 4))
    T = p["times"].size
    rest = rng.uniform(0, 0.2, C)
    y = rng.normal(0, 0.3, (T, C))
    alpha = rng.uniform(0.5, 2, (K, C))
    theta = rng.uniform(5, 30, (K, C))
    offset = rng.uniform(-0.03, 0.03, (K, C))
    labels = rng.integers(0, K, T).astype(np.int32)

    def run_all():
        cm = baselines.train_cm_loss(p["times"], p["frame_offsets"], p["cls"], p["mu"], p["instance_offsets"],
                                     alpha, theta, theta, offset, rest[None].repeat(K, 0), power=1.0, targets=y)
        projected = baselines.train_cm_projected(p["times"], p["frame_offsets"], p["cls"], p["mu"],
                                                 p["instance_offsets"], alpha, theta, theta, offset, power=1.0,
                                                 ridge=1e-3, targets=y)
        mmm = baselines.train_mmm_loss(p["frame_offsets"], labels, np.ones(T), alpha, theta, smoothing=2.0,
                                       order=2, targets=y)
        return [cm, projected, mmm]

    serial = run_all()
    monkeypatch.setattr(training, "_PARALLEL_MIN_WORK", 0)
    parallel = run_all()
    for a, b in zip(serial, parallel):
        for x, z in zip(a, b):
            np.testing.assert_allclose(x, z, rtol=1e-10, atol=1e-12)


def _cm_parameters(rng, *, theta=(5, 30)):
    return (rng.uniform(0.5, 2, (K, C)), rng.uniform(*theta, (K, C)), rng.uniform(*theta, (K, C)),
            rng.uniform(-0.03, 0.03, (K, C)))


def _cm_stable_reference(p, alpha, theta_back, theta_fwd, offset, target, power):
    """As _cm_reference, in log space (no underflow far from every segment)."""
    pred = np.zeros((p["times"].size, C))
    for f, j in _utterances(p):
        t = p["times"][f][:, None, None]
        k = p["cls"][j]
        tau = t - p["mu"][j][None, :, None] - offset[k][None]
        theta = np.where(tau < 0, theta_back[k][None], theta_fwd[k][None])
        log_d = np.log(alpha[k])[None] - theta * np.abs(tau) ** power
        d = np.exp(log_d - log_d.max(axis=1, keepdims=True))
        pred[f] = (d * target[k][None]).sum(axis=1) / d.sum(axis=1)
    return pred


@pytest.mark.parametrize("power", [1.0, 2.0])
def test_cohen_massaro_channel_is_a_column_of_the_projected_objective(rng, power):
    p = _packed(rng)
    alpha, theta_back, theta_fwd, offset = _cm_parameters(rng)
    y = rng.normal(0, 0.3, (p["times"].size, C))
    args = (p["times"], p["frame_offsets"], p["cls"], p["mu"], p["instance_offsets"])
    loss, pred, target, *grads = baselines.train_cm_projected(
        *args, alpha, theta_back, theta_fwd, offset, power=power, ridge=1e-3, targets=y,
    )
    total = 0.0
    for c in range(C):
        got = baselines.train_cm_channel(
            *args, alpha[:, c], theta_back[:, c], theta_fwd[:, c], offset[:, c], power=power, ridge=1e-3,
            targets=y[:, c],
        )
        total += got[0]
        np.testing.assert_array_equal(got[1], pred[:, c])
        np.testing.assert_array_equal(got[2], target[:, c])
        for g, want in zip(got[3:], grads):
            np.testing.assert_array_equal(g, want[:, c])
    assert total == pytest.approx(loss, rel=1e-14)


@pytest.mark.parametrize("power", [1.0, 2.0])
def test_cohen_massaro_channel_gradients_match_finite_differences(rng, power):
    p = _packed(rng)
    alpha, theta_back, theta_fwd, offset = (a[:, 0].copy() for a in _cm_parameters(rng))
    y = rng.normal(0, 0.3, p["times"].size)

    def run(a, tb, tf, off):
        return baselines.train_cm_channel(
            p["times"], p["frame_offsets"], p["cls"], p["mu"], p["instance_offsets"], a, tb, tf, off,
            power=power, ridge=1e-3, targets=y,
        )

    _, pred, target, *grads = run(alpha, theta_back, theta_fwd, offset)
    unit = np.eye(K)
    np.testing.assert_allclose(
        pred, _cm_reference(p, *(np.repeat(a[:, None], C, 1) for a in (alpha, theta_back, theta_fwd, offset)),
                            np.repeat(target[:, None], C, 1), power)[:, 0], atol=1e-12,
    )
    h = 1e-6
    params = [alpha, theta_back, theta_fwd, offset]
    for which in range(4):
        for k in range(K):
            up, down = list(params), list(params)
            if which < 3:  # log-parameter
                up[which], down[which] = params[which] * np.exp(h * unit[k]), params[which] * np.exp(-h * unit[k])
            else:
                up[which], down[which] = params[which] + h * unit[k], params[which] - h * unit[k]
            numeric = (run(*up)[0] - run(*down)[0]) / (2 * h)
            assert grads[which][k] == pytest.approx(numeric, rel=1e-5, abs=1e-7)


@pytest.mark.parametrize("uneven", [False, True])
def test_skipping_negligible_segments_agrees_with_the_full_sum(rng, uneven):
    """Steep dominances and unequal weights: most segments are below 1e-12 of
    each frame's largest and are skipped; nothing moves by more than ~1e-12."""
    p = _packed(rng, sizes=(6, 9, 1, 12), step=0.01)
    if uneven:  # the plain exp path instead of the geometric recurrence
        p["times"] = p["times"] + rng.uniform(0, 0.002, p["times"].size)
    alpha, theta_back, theta_fwd, offset = _cm_parameters(rng, theta=(100, 500))
    alpha = alpha * np.exp(rng.uniform(-4, 4, (K, C)))
    y = rng.normal(0, 0.3, (p["times"].size, C))
    args = (p["times"], p["frame_offsets"], p["cls"], p["mu"], p["instance_offsets"], alpha, theta_back,
            theta_fwd, offset)
    full = baselines.train_cm_projected(*args, power=1.0, ridge=1e-3, targets=y, skip=0.0)
    skipped = baselines.train_cm_projected(*args, power=1.0, ridge=1e-3, targets=y)
    assert skipped[0] == pytest.approx(full[0], rel=1e-12)
    for got, want in zip(skipped[1:3], full[1:3]):  # predictions, targets
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    # A skipped weight (< 1e-12) enters a rate's gradient times theta |tau| (~30 there).
    for got, want in zip(skipped[3:], full[3:]):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-10 * np.abs(want).max())
    np.testing.assert_allclose(full[1], _cm_stable_reference(p, *args[5:], full[2], 1.0), atol=1e-12)


def test_skipped_frames_are_exactly_the_negligible_ones(rng):
    """The private weights kernel: each segment keeps a run of frames holding
    every frame where it is within 1e-12 of the frame's largest dominance;
    inside it the weights equal the dense normalised dominances."""
    from dam_live.kernels._baselines import CM_SKIP, _cm_weights

    times = np.arange(0.0, 3.0, 0.04)
    n = 19
    centre = np.sort(rng.uniform(0.0, 3.0, n))
    log_alpha, theta_back, theta_fwd = rng.normal(0, 1, n), rng.uniform(5, 400, n), rng.uniform(5, 400, n)
    tau = times[None] - centre[:, None]
    log_d = log_alpha[:, None] - np.where(tau < 0, theta_back[:, None], theta_fwd[:, None]) * np.abs(tau)
    dense = np.exp(log_d - log_d.max(axis=0))
    dense /= dense.sum(axis=0)
    w = np.zeros((n, times.size))
    lo, hi = np.zeros(n, np.int64), np.zeros(n, np.int64)
    _cm_weights(times, centre, log_alpha, theta_back, theta_fwd, 1.0, -np.log(CM_SKIP), w, lo, hi,
                np.empty(times.size))
    kept = np.zeros_like(w, dtype=bool)
    for a in range(n):
        kept[a, lo[a]:hi[a]] = True
    assert 0.2 < kept.mean() < 0.9  # the case skips many pairs, keeps many
    relative = np.exp(log_d - log_d.max(axis=0))
    assert np.all(relative[~kept] < CM_SKIP)
    np.testing.assert_allclose(w[kept], dense[kept], rtol=1e-11, atol=1e-12)


def test_far_frames_do_not_underflow(rng):
    """Frames seconds away from every segment with steep dominances (exp
    underflows): the weights are scaled per frame and stay finite."""
    p = _packed(rng, sizes=(3, 4))
    last = p["frame_offsets"][1]
    p["times"][last - 1] += 3.0  # a frame 3 s after its utterance's last segment
    alpha, _, _, offset = _cm_parameters(rng)
    theta = np.full((K, C), 400.0)
    y = rng.normal(0, 0.3, (p["times"].size, C))
    _, pred, target, *grads = baselines.train_cm_projected(
        p["times"], p["frame_offsets"], p["cls"], p["mu"], p["instance_offsets"], alpha, theta, theta, offset,
        power=1.0, ridge=1e-3, targets=y,
    )
    assert np.all(np.isfinite(pred)) and all(np.all(np.isfinite(g)) for g in grads)
    np.testing.assert_allclose(pred, _cm_stable_reference(p, alpha, theta, theta, offset, target, 1.0), atol=1e-12)


def test_cohen_massaro_channel_checks_its_inputs(rng):
    p = _packed(rng)
    args = (p["times"], p["frame_offsets"], p["cls"], p["mu"], p["instance_offsets"])
    good = {"power": 1.0, "ridge": 1e-3, "targets": np.zeros(p["times"].size)}
    ones = np.ones(K)
    with pytest.raises(TrainingError, match="must all be"):
        baselines.train_cm_channel(*args, ones, ones, ones, np.zeros(K + 1), **good)
    with pytest.raises(TrainingError, match="targets"):
        baselines.train_cm_channel(*args, ones, ones, ones, np.zeros(K), **{**good, "targets": np.zeros(3)})
    with pytest.raises(TrainingError, match="skip"):
        baselines.train_cm_channel(*args, ones, ones, ones, np.zeros(K), skip=1.0, **good)
    with pytest.raises(TrainingError, match="a class in 0 .. 2"):
        baselines.train_cm_channel(*args, ones[:3], ones[:3], ones[:3], np.zeros(3), **good)
