"""The baselines fit data they generated; Cohen-Massaro is DAM with M = 0."""

from __future__ import annotations

import numpy as np
import pytest

from dam_live.io.capture import Utterance
from dam_live.kernels.baselines import train_cm_loss
from dam_live.model import default_fallbacks
from dam_live.synth import synthesize
from dam_live.timeline import instances_from_events
from dam_live.train.baselines import (
    MMM,
    CohenMassaro,
    fit_cohen_massaro,
    fit_mean_pose,
    fit_mmm,
    fit_static,
)
from factories import SMALL_CLASSES, small_model, small_speech, small_utterance

CLASSES = SMALL_CLASSES
CHANNELS = ("JawOpen", "MouthClose")
K, C = len(CLASSES), len(CHANNELS)
FALLBACKS = default_fallbacks(CLASSES)


def _skeletons(rng, n, *, phones=10, fps=25.0):
    """Utterances with events and times, values zero (to be generated)."""
    return [small_utterance(f"g{q:03d}", small_speech(rng, phones=phones), CHANNELS, fps=fps) for q in range(n)]


def _generated(skeletons, model):
    return [Utterance(u.uid, u.events, u.times, model.predict(u), CHANNELS) for u in skeletons]


def _rmse(model, utterances):
    return float(np.sqrt(np.mean(np.concatenate([model.predict(u) - u.values for u in utterances]) ** 2)))


def test_cohen_massaro_fits_its_own_data(rng):
    true = CohenMassaro(
        CHANNELS, CLASSES, FALLBACKS,
        alpha=rng.uniform(0.5, 2.0, (K, C)), theta_back=rng.uniform(8, 30, (K, C)),
        theta_fwd=rng.uniform(8, 30, (K, C)), offset=rng.uniform(-0.03, 0.03, (K, C)),
        target=rng.uniform(0.0, 0.6, (K, C)),
    )
    train = _generated(_skeletons(rng, 10), true)
    test = _generated(_skeletons(rng, 3), true)
    spread = float(np.std(np.concatenate([u.values for u in test])))
    fitted = fit_cohen_massaro(train, channels=CHANNELS, classes=CLASSES, ridge=1e-8, max_iterations=400, tolerance=1e-9)
    assert _rmse(fitted, test) < 0.02 * spread
    assert fitted.info["train_rmse"] < 0.02 * spread
    np.testing.assert_allclose(fitted.target, true.target, atol=0.05)


def _true_cohen_massaro(rng, channels=CHANNELS):
    n = len(channels)
    return CohenMassaro(
        channels, CLASSES, FALLBACKS,
        alpha=rng.uniform(0.5, 2.0, (K, n)), theta_back=rng.uniform(8, 30, (K, n)),
        theta_fwd=rng.uniform(8, 30, (K, n)), offset=rng.uniform(-0.03, 0.03, (K, n)),
        target=rng.uniform(0.0, 0.6, (K, n)),
    )


def test_cohen_massaro_fit_does_not_depend_on_the_threads(rng):
    """Each channel's search is its own: one thread or several, the same numbers."""
    train = _generated(_skeletons(rng, 6), _true_cohen_massaro(rng))
    settings = {"channels": CHANNELS, "classes": CLASSES, "max_shared_iterations": 10, "max_iterations": 25}
    one = fit_cohen_massaro(train, workers=1, **settings)
    three = fit_cohen_massaro(train, workers=3, **settings)
    for name in ("alpha", "theta_back", "theta_fwd", "offset", "target"):
        np.testing.assert_array_equal(getattr(one, name), getattr(three, name))
    assert {k: v for k, v in one.info.items() if k != "fit_seconds"} == {
        k: v for k, v in three.info.items() if k != "fit_seconds"
    }
    # the kept predictions are the model's own
    assert one.info["train_rmse"] == pytest.approx(_rmse(one, train), rel=1e-9)


def test_cohen_massaro_warm_start_continues_a_fit(rng):
    train = _generated(_skeletons(rng, 8), _true_cohen_massaro(rng))
    settings = {"channels": CHANNELS, "classes": CLASSES, "ridge": 1e-8, "tolerance": 1e-9}
    first = fit_cohen_massaro(train, max_iterations=30, **settings)
    assert first.info["shared_iterations"] > 0 and not first.info["warm_start"]
    again = fit_cohen_massaro(train, max_iterations=30, start=first, **settings)
    assert again.info["warm_start"] and again.info["shared_iterations"] == 0  # the start is complete
    assert again.info["train_rmse"] <= first.info["train_rmse"] * (1 + 1e-9)
    # a start without some channel: the shared stage runs to start that one
    partial = CohenMassaro(
        CHANNELS[:1], first.classes, first.fallbacks, first.alpha[:, :1], first.theta_back[:, :1],
        first.theta_fwd[:, :1], first.offset[:, :1], first.target[:, :1],
    )
    mixed = fit_cohen_massaro(train, max_iterations=1, max_shared_iterations=3, start=partial, **settings)
    assert mixed.info["warm_start"] and mixed.info["shared_iterations"] > 0


def test_cohen_massaro_refuses_a_bad_start_or_thread_count(rng):
    from dam_live.errors import TrainingError

    train = _generated(_skeletons(rng, 2), _true_cohen_massaro(rng))
    with pytest.raises(TrainingError, match="power"):
        fit_cohen_massaro(train, channels=CHANNELS, classes=CLASSES, power=2.0, start=_true_cohen_massaro(rng))
    with pytest.raises(TrainingError, match="fitted CohenMassaro"):
        fit_cohen_massaro(train, channels=CHANNELS, classes=CLASSES, start="cm.npz")
    with pytest.raises(TrainingError, match="workers"):
        fit_cohen_massaro(train, channels=CHANNELS, classes=CLASSES, workers=0)


def test_cohen_massaro_is_dam_with_order_zero():
    """DAM, normalised, M = 0, symmetric Gaussian spans, no truncation == CM with
    c = 2, alpha = 1, no offset, theta = 1 / (2 sigma^2 dspan^2) per instance and
    targets rest + a_0 (models.md)."""
    rng = np.random.default_rng(3)
    dam = small_model(
        rng, CHANNELS, order=0, scale=0.3, sigma_range=(0.3, 1.0), output_form="normalised", truncation=50.0,
        epsilon=1e-12,
    ).replace(rest_pose=rng.uniform(0, 0.2, C))
    (utterance,) = _skeletons(rng, 1, fps=100.0)
    expected = synthesize(dam, utterance.events, utterance.times)
    inst = instances_from_events(dam, utterance.events)
    n = inst.mu.size  # every instance its own CM "class", so theta can follow its duration
    theta = 1.0 / (2.0 * (dam.sigma[inst.cls] * inst.dspan) ** 2)
    _, got, *_ = train_cm_loss(
        utterance.times, [0, utterance.times.size], np.arange(n), inst.mu, [0, n],
        np.ones((n, C)), np.repeat(theta[:, None], C, 1), np.repeat(theta[:, None], C, 1), np.zeros((n, C)),
        dam.rest_pose + dam.coefficients[inst.cls, 0, :], power=2.0, targets=np.zeros((utterance.times.size, C)),
        want_grad=False,
    )
    np.testing.assert_allclose(got, expected, atol=1e-9)


def test_mmm_fits_its_own_data_and_picks_its_smoothing(rng):
    true = MMM(
        CHANNELS, CLASSES, FALLBACKS, means=rng.uniform(0.0, 0.6, (K, C)),
        precision=rng.uniform(20.0, 80.0, (K, C)), smoothing=np.array([100.0, 1000.0]), order=2,
    )
    train = _generated(_skeletons(rng, 16), true)
    test = _generated(_skeletons(rng, 3), true)
    spread = float(np.std(np.concatenate([u.values for u in test])))
    fitted = fit_mmm(
        train, channels=CHANNELS, classes=CLASSES, orders=(1, 2), weightings=("none",),
        smoothing_grid=(10.0, 100.0, 1000.0, 10000.0), refine_iterations=200,
    )
    assert fitted.order == 2
    # lambda is picked for the initial (frame-average) Gaussians; refining the
    # precisions then absorbs any factor (only precision / lambda matters).
    assert set(fitted.smoothing) <= {10.0, 100.0, 1000.0, 10000.0}
    assert _rmse(fitted, test) < 0.01 * spread
    assert fitted.info["validation_rmse_refined"] <= fitted.info["validation_rmse_before_refining"] + 1e-12


def test_mmm_refinement_improves_on_raw_frame_statistics(rng):
    """Data that is not MMM's own: the refined means beat the frame averages."""
    dam = small_model(rng, CHANNELS, sigma_range=(0.5, 1.2), rest_pose=np.full(C, 0.1))
    train = [Utterance(u.uid, u.events, u.times, synthesize(dam, u.events, u.times), CHANNELS)
             for u in _skeletons(rng, 12)]
    fitted = fit_mmm(train, channels=CHANNELS, classes=CLASSES, orders=(2,), weightings=("none", "duration"),
                     refine_iterations=60)
    assert fitted.info["validation_rmse_refined"] < fitted.info["validation_rmse_before_refining"]


def test_floors(rng):
    skeletons = _skeletons(rng, 4)
    utterances = [Utterance(u.uid, u.events, u.times, rng.uniform(0, 1, (u.times.size, C)), CHANNELS)
                  for u in skeletons]
    mean = fit_mean_pose(utterances, channels=CHANNELS)
    np.testing.assert_allclose(mean.pose, np.concatenate([u.values for u in utterances]).mean(axis=0))
    assert mean.predict(utterances[0]).shape == utterances[0].values.shape
    static = fit_static(utterances, channels=CHANNELS, classes=CLASSES)
    u = utterances[1]
    predicted = static.predict(u)
    # frames inside one phone all get that phoneme's training mean pose
    aa = [i for i, t in enumerate(u.times) if any(e.phoneme == "AA" and e.start <= t < e.end for e in u.events)]
    if aa:
        np.testing.assert_allclose(predicted[aa], np.repeat(static.poses[CLASSES.index("AA")][None], len(aa), 0))
    frames = np.concatenate([x.values for x in utterances])
    labels = np.concatenate([
        [CLASSES.index(next(e.phoneme for e in x.events if e.start <= t < e.end or e is x.events[-1]))
         for t in x.times] for x in utterances
    ])
    for k in range(K):
        if np.any(labels == k):
            np.testing.assert_allclose(static.poses[k], frames[labels == k].mean(axis=0), atol=1e-12)



def test_baselines_reject_missing_channels(rng):
    from dam_live.errors import TrainingError

    utterances = _skeletons(rng, 2)
    with pytest.raises(TrainingError, match="not in the data"):
        fit_static(utterances, channels="JawOpen,MouthSmileLeft")


def test_saved_baselines_load_back_and_predict_the_same(rng, tmp_path):
    from dam_live.errors import TrainingError
    from dam_live.train.baselines import load_baselines, save_baselines

    cm = CohenMassaro(
        CHANNELS, CLASSES, FALLBACKS,
        alpha=rng.uniform(0.5, 2.0, (K, C)), theta_back=rng.uniform(8, 30, (K, C)),
        theta_fwd=rng.uniform(8, 30, (K, C)), offset=rng.uniform(-0.03, 0.03, (K, C)),
        target=rng.uniform(0.0, 0.6, (K, C)), info={"iterations": 3},
    )
    mmm = MMM(CHANNELS, CLASSES, FALLBACKS, means=rng.uniform(0, 0.6, (K, C)),
              precision=rng.uniform(20, 80, (K, C)), smoothing=np.array([100.0, 10.0]), order=1,
              weighting="duration")
    utterances = _generated(_skeletons(rng, 3), cm)
    models = {"cohen_massaro": cm, "mmm": mmm, "static": fit_static(utterances, channels=CHANNELS, classes=CLASSES),
              "mean_pose": fit_mean_pose(utterances, channels=CHANNELS)}
    path = tmp_path / "b.npz"
    save_baselines(path, models, train_uids=["b", "a"])
    loaded, uids = load_baselines(path)
    assert uids == ["a", "b"] and set(loaded) == set(models)
    assert loaded["mmm"].order == 1 and loaded["mmm"].weighting == "duration"
    assert loaded["cohen_massaro"].info == {"iterations": 3}
    for name, model in models.items():
        np.testing.assert_array_equal(loaded[name].predict(utterances[0]), model.predict(utterances[0]))
    (tmp_path / "junk.npz").write_bytes(b"not a zip file")
    with pytest.raises(TrainingError, match="not a dam_live baselines file"):
        load_baselines(tmp_path / "junk.npz")
    with pytest.raises(TrainingError, match="no such baselines file"):
        load_baselines(tmp_path / "missing.npz")
