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
        # weights below dam_live.kernels._baselines._CM_WEIGHT_CUT (1e-7) are left out of the normal equations
        np.testing.assert_allclose(target[:, c], expected, rtol=1e-5, atol=1e-6)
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
