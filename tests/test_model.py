import json
import subprocess
import sys

import numpy as np
import pytest

from dam_live.errors import ModelError
from dam_live.model import default_fallbacks, default_model_path, load_default_model, load_model
from dam_live.phonemes import PHONEMES
from factories import random_model


def test_save_load_round_trip_is_exact(tmp_path, rng):
    for per_channel, asymmetric in [(False, False), (True, True)]:
        model = random_model(rng, per_channel=per_channel, asymmetric=asymmetric, lead=0.02)
        path = tmp_path / "m.json"
        model.save(path)
        loaded = load_model(path)
        for name in ("coefficients", "sigma", "rest_pose"):
            assert np.array_equal(getattr(loaded, name), getattr(model, name))
        if asymmetric:
            assert np.array_equal(loaded.sigma_after, model.sigma_after)
        assert loaded.to_dict() == model.to_dict()
        assert loaded.to_json() == model.to_json()


def test_dominance_weights_round_trip_and_default_to_ones(tmp_path, rng):
    for per_channel in (False, True):
        model = random_model(rng, output_form="normalised", per_channel=per_channel, weighted=True)
        path = tmp_path / "w.json"
        model.save(path)
        loaded = load_model(path)
        assert np.array_equal(loaded.weight, model.weight)
        assert loaded.weight_array().shape == (model.n_classes, model.n_channels)
    plain = random_model(rng)
    assert plain.weight is None and "weight" not in plain.to_dict()  # old readers can load it
    assert np.array_equal(plain.weight_array(), np.ones((plain.n_classes, plain.n_channels)))


def test_general_dominance_fields_round_trip_and_stay_absent_when_unused(tmp_path, rng):
    model = random_model(rng, output_form="normalised", per_channel=True, asymmetric=True, weighted=True,
                         offsets=True, power="class", taper=True, duration_exponent=0.5, hold_ends=1.5,
                         anticipation_limit=0.1, min_duration=0.04, plateau=2.0, silence_hold=0.6)
    model = model.replace(max_speed=5.0, carryover_limit=0.4)
    path = tmp_path / "general.json"
    model.save(path)
    loaded = load_model(path)
    assert loaded.to_json() == model.to_json()
    for name in ("offset", "power"):
        assert np.array_equal(getattr(loaded, name), getattr(model, name))
    assert (loaded.taper, loaded.duration_exponent, loaded.hold_ends, loaded.clamp) == (True, 0.5, 1.5, 1.5)
    assert loaded.max_speed == 5.0 and loaded.carryover_limit == 0.4
    plain = random_model(rng)
    absent = {"offset", "power", "taper", "duration_exponent", "hold_ends", "dominance", "anticipation_limit", "carryover_limit",
              "min_duration", "plateau", "silence_hold", "max_speed"}
    assert not absent & set(plain.to_dict())  # files without them stay readable by older versions
    assert np.array_equal(plain.power_array(), np.full(plain.n_classes, 2.0)) and plain.clamp == np.inf
    assert np.array_equal(random_model(rng, dominance="exponential").power_array(), np.ones(plain.n_classes))
    assert random_model(rng, hold_ends=True).clamp == 0.5


def test_span_duration_and_anticipation(rng):
    model = random_model(rng, asymmetric=True, lead=0.01)
    durations = np.array([0.01, 0.1, 0.3, 2.0])
    np.testing.assert_array_equal(model.span_duration(durations), np.minimum(durations, model.duration_cap))
    fixed = model.replace(duration_exponent=0.0)
    np.testing.assert_array_equal(fixed.span_duration(durations), np.full(4, model.duration_cap))
    # the anticipation is the largest lead of an instance's influence over its start, at any duration
    for m in (model, fixed, model.replace(duration_exponent=0.5, offset=rng.uniform(-0.05, 0.05, model.n_classes)),
              model.replace(min_duration=0.05)):
        before, _ = m.span_arrays()
        d = np.concatenate([np.geomspace(1e-4, 5.0, 4000), [m.duration_cap]])
        earliest = d / 2 - m.lead + m.offset_array()[..., None] - m.truncation * before[..., None] * m.span_duration(d)
        assert m.anticipation() >= -earliest.min() - 1e-12
        assert m.anticipation() == pytest.approx(max(-earliest.min(), m.lead - m.offset_array().min()), abs=2e-3)


def test_default_model_is_embedded_and_complete():
    assert default_model_path().is_file()
    model = load_default_model()
    assert "JawOpen" in model.channels
    table = model.phoneme_class_table()
    assert table.shape == (len(PHONEMES),) and table.min() >= 0
    assert model.metadata, "the default model must say where it comes from"


def _unused(d):
    """A canonical phoneme that is not one of the file's classes."""
    return next(p for p in PHONEMES if p not in d["classes"])


def _bad(tmp_path, mutate):
    data = random_model(np.random.default_rng(1)).to_dict()
    mutate(data)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    return path


@pytest.mark.parametrize(
    "mutate, field",
    [
        (lambda d: d.update(version=99), "version"),
        (lambda d: d.update(format="other"), "format"),
        (lambda d: d.pop("coefficients"), "coefficients"),
        (lambda d: d.update(coefficients=[[[0.0]]]), "coefficients"),
        (lambda d: d.update(sigma=[-1.0] * len(d["classes"])), "sigma"),
        (lambda d: d.update(sigma=[1.0, 2.0]), "sigma"),
        (lambda d: d.update(output_form="product"), "output_form"),
        (lambda d: d.update(truncation=0), "truncation"),
        (lambda d: d.update(duration_cap="long"), "duration_cap"),
        (lambda d: d.update(rest_pose=[0.0]), "rest_pose"),
        (lambda d: d.update(channels=["a", "a", "b", "c", "d"]), "channels"),
        (lambda d: d.update(classes=["sil"] + ["QQ"] * (len(d["classes"]) - 1)), "classes"),
        (lambda d: d.update(fallbacks={}), "fallbacks"),
        (lambda d: d.update(fallbacks={"ZH": "XX"}), "fallbacks"),
        (lambda d: d.update(order=-1), "order"),
        (lambda d: d.update(lead=3.0), "lead"),
        (lambda d: d.update(weight=[0.0] * len(d["classes"])), "weight"),
        (lambda d: d.update(weight=[1.0, 2.0]), "weight"),
        (lambda d: d.update(offset=[0.9] * len(d["classes"])), "offset"),
        (lambda d: d.update(offset=[0.0, 0.1]), "offset"),
        (lambda d: d.update(power=9.0), "power"),
        (lambda d: d.update(power=[2.0, 1.0]), "power"),
        (lambda d: d.update(power=1.0, dominance="exponential"), "power"),
        (lambda d: d.update(taper="yes"), "taper"),
        (lambda d: d.update(duration_exponent=1.5), "duration_exponent"),
        (lambda d: d.update(hold_ends=-1.0), "hold_ends"),
        (lambda d: d.update(anticipation_limit=0.0), "anticipation_limit"),
        (lambda d: d.update(carryover_limit=-0.1), "carryover_limit"),
        (lambda d: d.update(carryover_limit=1e9), "carryover_limit"),
        (lambda d: d.update(min_duration=5.0), "min_duration"),
        (lambda d: d.update(plateau=-1.0), "plateau"),
        (lambda d: d.update(silence_hold=float("nan")), "silence_hold"),
        (lambda d: d.update(max_speed=0.0), "max_speed"),
        (lambda d: d.update(max_speed=True), "max_speed"),
        (lambda d: d.update(max_speed=1e308), "max_speed"),
        (lambda d: d.update(silence_hold=0.5, classes=[_unused(d), *d["classes"][1:]]), "silence_hold"),  # no sil
        (lambda d: d.update(classes=["sil_lead", *d["classes"][1:]]), "classes"),  # the leading silence needs sil
        (lambda d: d.update(colour="red"), "colour"),
        (lambda d: d["coefficients"][0][0].__setitem__(0, 1e308), "coefficients"),  # loaded, then output inf
        (lambda d: d.update(rest_pose=[1e308] * len(d["rest_pose"])), "rest_pose"),
        (lambda d: d["coefficients"][0][0].__setitem__(0, None), "coefficients"),
        # context animemes: both fields, a partition of the classes, the right shape
        (lambda d: d.update(context_groups=[d["classes"]]), "context_groups"),
        (lambda d: d.update(context_groups=[d["classes"][:1], d["classes"][2:]],
                            context_coefficients=[d["coefficients"]] * 2), "context_groups"),  # a class in none
        (lambda d: d.update(context_groups=[d["classes"], d["classes"][:1]],
                            context_coefficients=[d["coefficients"]] * 2), "context_groups"),  # in two
        (lambda d: d.update(context_groups=[[*d["classes"], _unused(d)]], context_coefficients=[d["coefficients"]]),
         "context_groups"),  # not a class
        (lambda d: d.update(context_groups=[d["classes"]], context_coefficients=[d["coefficients"]] * 2),
         "context_coefficients"),  # one group, two tables
        (lambda d: d.update(context_groups=[d["classes"]], context_coefficients=[[[[1e308]]]]),
         "context_coefficients"),
        # ... and its file form: group -> class -> animeme, for the pairs that are not the class's own
        (lambda d: d.update(context_groups=[d["classes"]], context_coefficients={"1": {}}), "context_coefficients"),
        (lambda d: d.update(context_groups=[d["classes"]], context_coefficients={"0": {_unused(d): [[0.0]]}}),
         "context_coefficients"),
        (lambda d: d.update(context_groups=[d["classes"]], context_coefficients={"0": {d["classes"][1]: [[0.0]]}}),
         "context_coefficients"),
    ],
)
def test_bad_file_names_field(tmp_path, mutate, field):
    path = _bad(tmp_path, mutate)
    with pytest.raises(ModelError) as info:
        load_model(path)
    assert field in str(info.value) and str(path) in str(info.value)


def test_nan_coefficient_is_rejected(rng):
    model = random_model(rng)
    coefficients = model.coefficients.copy()
    coefficients[0, 0, 0] = np.nan
    with pytest.raises(ModelError, match="coefficients: contains NaN"):
        model.replace(coefficients=coefficients)


def test_not_json_and_missing_file(tmp_path):
    bad = tmp_path / "x.json"
    bad.write_text("{not json")
    with pytest.raises(ModelError, match="not valid JSON"):
        load_model(bad)
    with pytest.raises(ModelError, match="cannot read"):
        load_model(tmp_path / "missing.json")


def test_default_fallbacks_cover_everything_by_viseme():
    fallbacks = default_fallbacks(["sil", "AA", "P", "S", "CH"])
    assert fallbacks["B"] == "P" and fallbacks["M"] == "P"
    assert fallbacks["ZH"] == "CH" and fallbacks["Z"] == "S"
    assert fallbacks["AE"] == "AA"
    assert set(fallbacks) | {"sil", "AA", "P", "S", "CH"} == set(PHONEMES)


def test_class_of_uses_fallbacks_and_aliases(rng):
    model = random_model(rng)
    assert model.classes[model.class_of("sp")] == "sil"
    missing = next(p for p in PHONEMES if p not in model.classes)
    assert model.classes[model.class_of(missing)] == model.fallbacks[missing]


def test_arrays_are_read_only(rng):
    model = random_model(rng)
    with pytest.raises(ValueError):
        model.coefficients[0, 0, 0] = 1.0


def test_loading_a_model_and_its_kernel_args_imports_no_numba():
    code = ("import sys; from dam_live.model import load_default_model; "
            "load_default_model().kernel_args(); print('numba' in sys.modules)")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=False)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "False"


def test_context_animemes_round_trip_stay_absent_when_unused_and_index_by_the_class_before(tmp_path, rng):
    model = random_model(rng, n_classes=8, n_channels=3, lead_silence=True, context=3)
    path = tmp_path / "context.json"
    model.save(path)
    loaded = load_model(path)
    assert loaded.to_json() == model.to_json()
    assert np.array_equal(loaded.context_coefficients, model.context_coefficients)
    assert "context_groups" not in random_model(rng).to_dict()  # older readers can load plain files
    # The file holds only the pairs whose animeme is not the class's own.
    own = model.context_coefficients.copy()
    own[1] = model.coefficients
    own[2, :3] = model.coefficients[:3]
    sparse = model.replace(context_coefficients=own)
    stored = sparse.to_dict()["context_coefficients"]
    assert set(stored) == {"0", "2"} and set(stored["2"]) == set(model.classes[3:])
    assert np.array_equal(load_model_from(tmp_path, sparse).context_coefficients, own)
    K, G = model.n_classes, model.n_context_groups
    group = model.context_group_of()
    assert G == 3 and set(group.tolist()) == {0, 1, 2}
    for members, g in zip(model.context_groups, range(G)):
        assert all(group[model.classes.index(k)] == g for k in members)
    k, before = model.class_of("sil"), model.classes.index(model.classes[3])
    assert model.animeme_class(k, before) == k + K * group[before]
    assert model.animeme_class(k) == k + K * group[model.lead_class]  # the first of an utterance
    table = model.animeme_coefficients()
    assert table.shape == (G * K, model.order + 1, 3)
    np.testing.assert_array_equal(table[k + K * 2], model.context_coefficients[2, k])
    args = model.kernel_args()  # an animeme per animeme class, a dominance per class (a % K)
    assert args.coef.shape[0] == G * K and args.span_before.shape[0] == args.power.shape[0] == K
    plain = random_model(rng)
    assert plain.n_context_groups == 1 and plain.animeme_class(2, 5) == 2
    assert plain.animeme_coefficients() is plain.coefficients


def load_model_from(tmp_path, model):
    path = tmp_path / "saved.json"
    model.save(path)
    return load_model(path)


def test_the_leading_silence_class_and_the_silence_holds(rng):
    model = random_model(rng, lead_silence=True, silence_hold=0.25)
    lead = model.classes.index("sil_lead")
    assert model.lead_class == lead and model.class_of("sil") == model.classes.index("sil")
    holds = model.hold_array()
    assert holds[model.classes.index("sil")] == 0.25 and holds[lead] == -0.25
    assert np.count_nonzero(holds) == 2
    assert "sil_lead" not in model.fallbacks.values()  # no phoneme falls back to it
    plain = random_model(rng)
    assert plain.lead_class == plain.class_of("sil") and not plain.hold_array().any()


def test_binary_and_absurdly_nested_model_files_name_the_file(tmp_path):
    binary = tmp_path / "model.bin"
    binary.write_bytes(bytes(range(256)))
    with pytest.raises(ModelError, match=r"model\.bin: not a model file \(not UTF-8"):
        load_model(binary)
    nested = tmp_path / "nested.json"
    nested.write_text("[" * 100000 + "]" * 100000)
    with pytest.raises(ModelError, match=r"nested\.json: not a model file \(JSON nested too deeply\)"):
        load_model(nested)
