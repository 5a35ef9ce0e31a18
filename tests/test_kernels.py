"""The numba kernels against the plain NumPy reference, to 1e-9."""

import subprocess
import sys

import numpy as np
import pytest

from dam_live import kernels
from dam_live.errors import EventError, ModelError
from dam_live.reference import evaluate_reference, limit_speed_reference
from dam_live.synth import evaluate_instances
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
    # the general dominance: centre offsets, shape exponents, tapers, clamps, duration exponents
    dict(output_form="normalised", offsets=True, weighted=True),
    dict(output_form="normalised", per_channel=True, asymmetric=True, offsets=True, power="class"),
    dict(output_form="normalised", power=1.0, taper=True, truncation=8.0, hold_ends=1.5),
    dict(output_form="sum", power=1.5, taper=True, duration_exponent=0.0),
    dict(output_form="normalised", per_channel=True, weighted=True, offsets=True, taper=True,
         duration_exponent=0.5, hold_ends=0.8),
    dict(output_form="normalised", asymmetric=True, offsets=True, taper=True, anticipation_limit=0.1, lead=0.02),
    dict(output_form="sum", per_channel=True, power="class", anticipation_limit=0.05),
    dict(output_form="normalised", offsets=True, taper=True, anticipation_limit=0.1, min_duration=0.06),
    dict(output_form="normalised", per_channel=True, offsets=True, taper=True, plateau=1.0, duration_exponent=0.0),
    dict(output_form="normalised", power=1.0, taper=True, hold_ends=True, min_duration=0.06, silence_hold=0.3),
    dict(output_form="sum", per_channel=True, offsets=True, silence_hold=0.1, plateau=1.0, min_duration=0.06),
    dict(output_form="normalised", per_channel=True, weighted=True, taper=True, silence_hold=0.3, lead_silence=True),
    # context animemes: the animeme depends on the class before
    dict(output_form="normalised", per_channel=True, offsets=True, taper=True, silence_hold=0.3, lead_silence=True,
         context=3),
    dict(output_form="sum", asymmetric=True, context=1),
    dict(output_form="normalised", power=1.0, taper=True, hold_ends=True, context=5),
    # exponential spans per channel: the vectorised path (with a plateau), and
    # past its reach of 16 spans, libm's exp
    dict(output_form="normalised", per_channel=True, asymmetric=True, offsets=True, power=1.0, taper=True,
         plateau=1.0, duration_exponent=0.0, truncation=8.0, anticipation_limit=0.1),
    dict(output_form="sum", per_channel=True, offsets=True, power=1.0, truncation=20.0),
    # carry-over limits: alone, with the anticipation limit and a lead, on the vectorised path
    dict(output_form="normalised", offsets=True, taper=True, carryover_limit=0.1),
    dict(output_form="sum", asymmetric=True, anticipation_limit=0.1, carryover_limit=0.05, lead=0.02, plateau=1.0),
    dict(output_form="normalised", per_channel=True, asymmetric=True, offsets=True, power=1.0, taper=True,
         plateau=1.0, duration_exponent=0.0, truncation=8.0, anticipation_limit=0.1, carryover_limit=0.3,
         silence_hold=0.3, lead_silence=True),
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


@pytest.mark.parametrize("case", CASES[:4] + CASES[-14:])
def test_many_streams_kernel_equals_reference(rng, case):
    model = random_model(rng, n_channels=7, **case)
    n_streams, capacity = 9, 48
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
        model.kernel_args(), times, counts, cls, arrays["mu"], arrays["dur"], arrays["dspan"], arrays["fade"], 0.1, out
    )
    np.testing.assert_allclose(out, expected, atol=1e-9)


def test_vectorised_exp_matches_libm():
    """The arithmetic exp of the vectorised path, over its whole range."""
    from dam_live.kernels._shared import _FAST_REACH, _exp_neg

    r = np.linspace(0.0, _FAST_REACH, 20001)
    got = np.array([_exp_neg(x) for x in r])
    np.testing.assert_allclose(got, np.exp(-r), rtol=2e-14, atol=0)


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


def _block_inputs(rng):
    model = random_model(rng, n_channels=3)
    inst = instances_from_events(model, random_events(rng, 10))
    times = np.linspace(0, 1, 7)
    return model, times, inst, np.empty((times.size, model.n_channels))


def test_block_wrapper_takes_kernel_args_and_fills_out(rng):
    model, times, inst, out = _block_inputs(rng)
    kernels.evaluate_block(model.kernel_args(), times, *inst, 0.0, out)
    np.testing.assert_allclose(out, evaluate_reference(model, inst, times), atol=1e-9)


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda a: a.update(mu=a["mu"][:-1]), "differ in shape"),
        (lambda a: a.update(cls=a["cls"].astype(np.int64)), "cls: expected a 1-D int32"),
        (lambda a: a.update(dur=a["dur"].tolist()), "dur: expected a numpy array"),
        (lambda a: a.update(fade=np.repeat(a["fade"], 2)[::2]), "fade: expected a C-contiguous"),
        (lambda a: a.update(out=a["out"][:, :2]), "out"),
        (lambda a: a.update(out=np.empty((a["out"].shape[0] + 1, a["out"].shape[1]))), "frame/stream counts"),
        (lambda a: a.update(times=a["times"].astype(np.float32)), "times: expected a 1-D float64"),
    ],
)
def test_block_wrapper_names_the_bad_argument(rng, change, message):
    model, times, inst, out = _block_inputs(rng)
    a = dict(times=times, **inst._asdict(), out=out)
    change(a)
    with pytest.raises(EventError, match=message):
        kernels.evaluate_block(model.kernel_args(), a["times"], a["cls"], a["mu"], a["dur"], a["dspan"],
                               a["fade"], 0.0, a["out"])


def test_wrappers_reject_anything_but_kernel_args(rng):
    model, times, inst, out = _block_inputs(rng)
    with pytest.raises(ModelError, match="KernelArgs"):
        kernels.evaluate_block(tuple(model.kernel_args()), times, *inst, 0.0, out)
    frozen = model.kernel_args()._replace(coef=model.coefficients)  # the model's read-only array
    with pytest.raises(ModelError, match="KernelArgs.coef: the kernels take writable arrays"):
        kernels.evaluate_block(frozen, times, *inst, 0.0, out)


def test_streams_wrapper_checks_shapes(rng):
    model = random_model(rng, n_channels=2)
    rows = np.zeros((3, 8))
    with pytest.raises(EventError, match="frame/stream counts"):
        kernels.evaluate_streams(model.kernel_args(), np.zeros(4), np.zeros(3, np.int32), np.zeros((3, 8), np.int32),
                                 rows, rows, rows, rows, 0.1, np.empty((3, 2)))
    with pytest.raises(EventError, match="counts: expected a 1-D int32"):
        kernels.evaluate_streams(model.kernel_args(), np.zeros(3), np.zeros(3), np.zeros((3, 8), np.int32),
                                 rows, rows, rows, rows, 0.1, np.empty((3, 2)))


def test_kernel_args_are_made_once_per_model(rng):
    model = random_model(rng, per_channel=True)
    args = model.kernel_args()
    assert model.kernel_args() is args
    assert args.coef.flags.c_contiguous and args.coef.flags.writeable and not args.shared_span
    assert model.replace(sigma=model.sigma[:, 0]).kernel_args().shared_span


@pytest.mark.slow  # a subprocess
def test_importing_the_streaming_kernels_leaves_training_alone():
    code = "import sys, dam_live.kernels; print(sorted(m for m in sys.modules if 'training' in m))"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[]"


# -- the output speed limit (DamModel.max_speed) ------------------------------


def test_speed_limit_kernel_equals_reference(rng):
    times = np.cumsum(rng.uniform(0.0, 0.02, 200))
    raw = rng.normal(0.0, 0.3, (200, 5))
    out = raw.copy()
    last_time, last_frame = np.full(1, np.nan), np.zeros(5)
    kernels.limit_block(times, out, 4.0, last_time, last_frame)
    np.testing.assert_allclose(out, limit_speed_reference(times, raw, 4.0), atol=1e-12)
    steps = np.abs(np.diff(out, axis=0)) - 4.0 * np.diff(times)[:, None]
    assert steps.max() <= 1e-12
    assert last_time[0] == times[-1] and np.array_equal(last_frame, out[-1])
    # in two calls, the second starts from the first's last frame: the same frames
    split = raw.copy()
    state = np.full(1, np.nan), np.zeros(5)
    kernels.limit_block(times[:77], split[:77], 4.0, *state)
    kernels.limit_block(times[77:], split[77:], 4.0, *state)
    np.testing.assert_allclose(split, out, atol=1e-12)


def test_speed_limit_of_many_streams_limits_each_from_its_own_last_frame(rng):
    last_time = np.array([np.nan, 1.0, 1.0])
    last_frame = np.array([[9.0, 9.0], [0.0, 0.0], [1.0, -1.0]])
    out = np.array([[0.5, -0.5], [0.5, -0.5], [0.5, -0.5]])
    kernels.limit_streams(np.array([1.1, 1.1, 1.01]), out, 2.0, last_time, last_frame)
    # no frame yet: as it is; 0.1 s at 2/s: 0.2 at most; 0.01 s: 0.02 at most
    np.testing.assert_allclose(out, [[0.5, -0.5], [0.2, -0.2], [0.98, -0.98]])
    np.testing.assert_array_equal(last_frame, out)
    np.testing.assert_allclose(last_time, [1.1, 1.1, 1.01])


def test_speed_limit_wrappers_name_what_is_wrong():
    with pytest.raises(EventError, match="last_frame"):
        kernels.limit_block(np.zeros(2), np.zeros((2, 3)), 1.0, np.zeros(1), np.zeros((1, 3)))
    with pytest.raises(EventError, match="differ in length"):
        kernels.limit_block(np.zeros(2), np.zeros((2, 3)), 1.0, np.zeros(1), np.zeros(4))
    with pytest.raises(EventError, match="differ in length"):
        kernels.limit_streams(np.zeros(2), np.zeros((2, 3)), 1.0, np.zeros(3), np.zeros((2, 3)))
    with pytest.raises(ModelError, match="max_speed"):
        kernels.limit_block(np.zeros(2), np.zeros((2, 3)), 0.0, np.zeros(1), np.zeros(3))
