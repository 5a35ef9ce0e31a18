"""The numba kernels against the plain NumPy reference, to 1e-9."""

import numpy as np
import pytest

from dam_live import kernels
from dam_live.reference import evaluate_reference
from dam_live.synth import evaluate_instances, model_kernel_args
from dam_live.timeline import Instances, instances_from_events
from factories import random_events, random_model

CASES = [
    dict(output_form="sum"),
    dict(output_form="normalised"),
    dict(output_form="sum", per_channel=True),
    dict(output_form="normalised", per_channel=True, asymmetric=True),
    dict(output_form="sum", asymmetric=True, lead=0.03),
    dict(output_form="sum", order=0),
    dict(output_form="normalised", order=5, truncation=4.0),
    dict(output_form="normalised", weighted=True),
    dict(output_form="normalised", per_channel=True, asymmetric=True, weighted=True, hold_ends=True),
    dict(output_form="sum", hold_ends=True),
    dict(output_form="normalised", dominance="exponential", weighted=True, truncation=8.0),
    dict(output_form="sum", per_channel=True, asymmetric=True, dominance="exponential"),
]


@pytest.mark.parametrize("case", CASES)
def test_block_kernel_equals_reference(rng, case):
    for trial in range(3):
        model = random_model(rng, n_channels=int(rng.integers(1, 9)), **case)
        events = random_events(rng, int(rng.integers(1, 40)))
        instances = instances_from_events(model, events)
        times = np.sort(rng.uniform(-0.5, events[-1].end + 0.5, 300))
        expected = evaluate_reference(model, instances, times)
        got = evaluate_instances(model, instances, times)
        np.testing.assert_allclose(got, expected, rtol=0, atol=1e-9)


def test_block_kernel_fades_like_reference(rng):
    model = random_model(rng, output_form="normalised")
    events = random_events(rng, 20)
    base = instances_from_events(model, events)
    fade = np.where(rng.random(base.mu.size) < 0.5, rng.uniform(0, events[-1].end, base.mu.size), np.inf)
    instances = base._replace(fade=fade)
    times = np.linspace(0, events[-1].end, 400)
    np.testing.assert_allclose(
        evaluate_instances(model, instances, times, fade_length=0.1),
        evaluate_reference(model, instances, times, fade_length=0.1),
        atol=1e-9,
    )


@pytest.mark.parametrize("case", CASES[:4] + CASES[-5:])
def test_many_streams_kernel_equals_reference(rng, case):
    model = random_model(rng, n_channels=7, **case)
    n_streams, capacity = 9, 48
    a = model_kernel_args(model)
    arrays = {k: np.zeros((n_streams, capacity)) for k in ("mu", "dur", "dspan", "fade")}
    cls = np.zeros((n_streams, capacity), np.int32)
    counts = np.zeros(n_streams, np.int32)
    times = rng.uniform(0, 3, n_streams)
    expected = np.empty((n_streams, model.n_channels))
    for s in range(n_streams):
        inst = instances_from_events(model, random_events(rng, int(rng.integers(0, 30)) or 1))
        n = min(inst.mu.size, capacity)
        counts[s] = n
        cls[s, :n] = inst.cls[:n]
        for name in arrays:
            arrays[name][s, :n] = getattr(inst, name)[:n]
        sub = Instances(*(np.asarray(x)[:n] for x in inst))
        expected[s] = evaluate_reference(model, sub, times[s : s + 1])[0]
    out = np.empty_like(expected)
    kernels.evaluate_streams(
        times, counts, cls, arrays["mu"], arrays["dur"], arrays["dspan"], arrays["fade"], 0.1,
        a["coef"], a["span_before"], a["span_after"], a["weight"], a["truncation"], a["epsilon"], a["reach"], a["normalised"],
        a["shared_span"], a["hold_ends"], a["laplace"], a["rest"], out,
    )
    np.testing.assert_allclose(out, expected, atol=1e-9)


def test_no_instances_gives_rest_pose(rng):
    model = random_model(rng)
    out = evaluate_instances(model, Instances.empty(), np.linspace(0, 1, 5))
    np.testing.assert_array_equal(out, np.tile(model.rest_pose, (5, 1)))


def test_truncation_is_exact(rng):
    """Outside K spans an instance adds nothing; inside it does."""
    model = random_model(rng, n_classes=3, order=0, output_form="sum")
    from dam_live.events import PhonemeEvent

    instances = instances_from_events(model, [PhonemeEvent("sil", 1.0, 1.2)])
    span = model.sigma[model.class_of("sil")] * min(0.2, model.duration_cap)
    edge = 1.1 + model.truncation * span
    out = evaluate_instances(model, instances, np.array([edge - 1e-6, edge + 1e-6]))
    assert np.any(out[0] != model.rest_pose)
    np.testing.assert_array_equal(out[1], model.rest_pose)


def test_warm_up_runs():
    kernels.warm_up()
