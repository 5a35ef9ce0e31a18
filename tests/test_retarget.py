"""Retargeting: presets, name spellings, clamping, mapping files."""

from __future__ import annotations

import json

import numpy as np
import pytest

import dam_live.retarget as retarget_module
from dam_live.errors import ConfigError
from dam_live.phonemes import OCULUS_VISEMES
from dam_live.retarget import (
    ARKIT_CAMEL_NAMES,
    ARKIT_NAMES,
    OCULUS_NAMES,
    PRESETS,
    VRCHAT_NAMES,
    VRM0_NAMES,
    VRM1_NAMES,
    Retargeter,
    arkit_name,
    get_preset,
    load_mapping,
    normalise_channel_name,
)

MOUTH = ["JawOpen", "MouthClose", "MouthFunnel", "MouthPucker", "MouthSmileLeft",
         "MouthSmileRight", "MouthStretchLeft", "MouthStretchRight", "MouthPressLeft",
         "MouthPressRight", "MouthRollLower", "MouthRollUpper", "MouthLowerDownLeft",
         "MouthLowerDownRight", "TongueOut"]  # fmt: skip


def frame(channels, **values):
    out = np.zeros(len(channels))
    for name, value in values.items():
        out[channels.index(name)] = value
    return out


@pytest.mark.parametrize(
    "spelling, name",
    [
        ("JawOpen", "JawOpen"),
        ("jawOpen", "JawOpen"),
        ("JAWOPEN", "JawOpen"),
        ("mouthSmile_L", "MouthSmileLeft"),
        ("MouthSmile_R", "MouthSmileRight"),
        ("mouthSmile.L", "MouthSmileLeft"),
        ("eyeBlink_l", "EyeBlinkLeft"),
        ("mouth_smile_left", "MouthSmileLeft"),
        ("blendShape1.jawOpen", "JawOpen"),
        (" tongueOut ", "TongueOut"),
        ("MouthOpen", None),
        ("", None),
    ],
)
def test_arkit_name(spelling, name):
    assert arkit_name(spelling) == name


@pytest.mark.parametrize(
    "name, expected",
    [
        ("jawOpen", "JawOpen"),
        ("JawOpen", "JawOpen"),
        ("jaw_open", "JawOpen"),
        (" JAWOPEN ", "JawOpen"),
        ("mouthSmile_L", "MouthSmileLeft"),
        ("eyeBlink_R", "EyeBlinkRight"),
        ("mouthSmileLeft", "MouthSmileLeft"),
        ("browOuterUp.R", "BrowOuterUpRight"),
        ("tongueOut", "TongueOut"),
        ("headYaw", "HeadYaw"),
        ("NotAShape", "NotAShape"),
        ("Custom_L", "Custom_L"),
    ],
)
def test_normalise_channel_name(name, expected):
    assert normalise_channel_name(name) == expected


def test_every_arkit_name_survives_camel_case_and_side_suffixes():
    for name in ARKIT_NAMES:
        camel = name[0].lower() + name[1:]
        assert normalise_channel_name(camel) == name
        for side, short in (("Left", "_L"), ("Right", "_R")):
            if name.endswith(side):
                assert normalise_channel_name(camel[: -len(side)] + short) == name


def test_name_sets():
    assert len(ARKIT_NAMES) == 52 and ARKIT_CAMEL_NAMES[17] == "jawOpen"
    assert VRM0_NAMES == ("A", "I", "U", "E", "O")
    assert VRM1_NAMES == ("aa", "ih", "ou", "ee", "oh")
    assert OCULUS_NAMES == OCULUS_VISEMES
    assert set(PRESETS) == {"arkit", "arkit_camel", "vrm0", "vrm1", "oculus", "vrchat"}
    assert {name for name, p in PRESETS.items() if p.heuristic} == {"vrm0", "vrm1", "oculus"}


def test_arkit_identity_from_any_subset_and_order(rng):
    channels = ["mouthPucker", "JawOpen", "EyeBlinkLeft", "tongueOut"]
    values = rng.random(4)
    r = Retargeter(channels, "arkit")
    out = r.apply(values)
    assert r.targets == ARKIT_NAMES and out.shape == (52,)
    expected = np.zeros(52)
    for name, value in zip(channels, values):
        expected[ARKIT_NAMES.index(arkit_name(name))] = value
    np.testing.assert_array_equal(out, expected)
    camel = Retargeter(channels, "arkit_camel")
    assert camel.as_dict(camel.apply(values))["jawOpen"] == values[1]
    with pytest.raises(ConfigError):
        camel.as_dict(values)  # a source vector, not an apply() result


def test_values_are_clamped():
    r = Retargeter(["JawOpen", "MouthClose"], "arkit")
    out = r.apply(np.array([1.7, -0.4]))
    assert out[ARKIT_NAMES.index("JawOpen")] == 1.0
    assert out[ARKIT_NAMES.index("MouthClose")] == 0.0


def test_gain_scales_before_the_clamp_and_is_validated():
    r = Retargeter(["JawOpen", "MouthClose"], "arkit", gain=2.0)
    out = r.apply(np.array([0.3, 0.7]))
    assert out[ARKIT_NAMES.index("JawOpen")] == pytest.approx(0.6)
    assert out[ARKIT_NAMES.index("MouthClose")] == 1.0  # 1.4 clamped
    for bad in (0.0, -1.0, float("nan"), 1e9, "2", True):
        with pytest.raises(ConfigError, match="gain"):
            Retargeter(["JawOpen"], "arkit", gain=bad)


def test_apply_is_clipped_matrix_product(rng):
    r = Retargeter(MOUTH, "oculus")
    x = rng.uniform(-0.5, 1.5, len(MOUTH))
    np.testing.assert_allclose(r.apply(x), np.clip(r.matrix @ x, 0, 1))
    assert r.matrix.shape == (15, len(MOUTH))
    out = np.empty(15)
    assert r.apply(x, out=out) is out


@pytest.mark.parametrize("rows", [30, 256, 1000])  # 1000: several of the blocks BLAS gets at once
def test_apply_block_equals_frame_by_frame(rng, rows):
    r = Retargeter(MOUTH, "arkit")
    block = rng.random((rows, len(MOUTH))) * 1.5 - 0.2
    np.testing.assert_allclose(r.apply_block(block), np.stack([r.apply(row) for row in block]))


def test_matrix_is_built_once_and_read_only():
    a = Retargeter(MOUTH, "vrm0")
    b = Retargeter(list(MOUTH), "vrm0")
    assert a.matrix is b.matrix
    with pytest.raises(ValueError):
        a.matrix[0, 0] = 2.0


@pytest.mark.parametrize(
    "values, vowel",
    [
        ({"JawOpen": 0.8}, "aa"),
        ({"MouthStretchLeft": 0.6, "MouthStretchRight": 0.6, "MouthSmileLeft": 0.3,
          "MouthSmileRight": 0.3}, "ih"),
        ({"MouthPucker": 0.8}, "ou"),
        ({"JawOpen": 0.5, "MouthStretchLeft": 0.5, "MouthStretchRight": 0.5,
          "MouthLowerDownLeft": 0.5, "MouthLowerDownRight": 0.5}, "ee"),
        ({"MouthFunnel": 0.7, "JawOpen": 0.4}, "oh"),
    ],
)  # fmt: skip
def test_vrm_heuristic_picks_the_expected_vowel(values, vowel):
    r1 = Retargeter(MOUTH, "vrm1")
    out = r1.apply(frame(MOUTH, **values))
    assert r1.targets[int(np.argmax(out))] == vowel
    # VRM 0 is the same map under the old names
    r0 = Retargeter(MOUTH, "vrm0")
    np.testing.assert_array_equal(r0.apply(frame(MOUTH, **values)), out)
    assert r0.targets[VRM1_NAMES.index(vowel)] == {"aa": "A", "ih": "I", "ou": "U", "ee": "E", "oh": "O"}[vowel]


def test_closed_lips_with_open_jaw_is_not_aa():
    r = Retargeter(MOUTH, "vrm1")
    out = r.apply(frame(MOUTH, JawOpen=0.5, MouthClose=0.5))
    assert out[0] == 0.0


@pytest.mark.parametrize(
    "values, viseme",
    [
        ({"MouthClose": 0.7, "MouthPressLeft": 0.5, "MouthPressRight": 0.5}, "PP"),
        ({"MouthRollLower": 0.8}, "FF"),
        ({"TongueOut": 0.9}, "TH"),
        ({"JawOpen": 0.9}, "aa"),
        ({"MouthPucker": 0.9}, "ou"),
    ],
)
def test_oculus_heuristic(values, viseme):
    r = Retargeter(MOUTH, "oculus")
    out = r.apply(frame(MOUTH, **values))
    assert r.targets[int(np.argmax(out))] == viseme
    assert out[0] == 0.0  # sil is the rest pose


def test_vrchat_preset_renames_arkit_shapes():
    r = Retargeter(MOUTH, "vrchat")
    d = r.as_dict(r.apply(frame(MOUTH, JawOpen=0.3, MouthClose=0.2, MouthFunnel=0.4,
                                MouthStretchLeft=0.2, MouthStretchRight=0.6)))  # fmt: skip
    assert d["JawOpen"] == 0.3 and d["MouthClosed"] == 0.2 and d["LipFunnel"] == 0.4
    assert d["MouthStretch"] == pytest.approx(0.4)
    assert set(r.targets) == set(VRCHAT_NAMES)


def test_missing_source_channels_contribute_zero():
    r = Retargeter(["EyeBlinkLeft"], "vrm1")
    np.testing.assert_array_equal(r.apply(np.array([1.0])), np.zeros(5))
    assert r.unused_sources == ("EyeBlinkLeft",)


def test_target_prefix():
    r = Retargeter(MOUTH, "oculus", target_prefix="viseme_")
    assert r.targets[:2] == ("viseme_sil", "viseme_PP")


def test_non_finite_input_becomes_zero_and_is_counted(caplog):
    r = Retargeter(["JawOpen", "MouthFunnel"], "vrm1")
    out = r.apply(np.array([np.nan, 0.5]))
    assert np.isfinite(out).all()
    np.testing.assert_array_equal(out, r.apply(np.array([0.0, 0.5])))
    r.apply(np.array([np.inf, 0.0]))
    block = r.apply_block(np.array([[np.nan, 0.0], [0.1, 0.1], [0.0, -np.inf]]))
    assert np.isfinite(block).all()
    assert r.nonfinite == 4


def test_huge_finite_inputs_stay_finite():
    r = Retargeter(["JawOpen", "MouthClose"], "vrm1")
    assert np.isfinite(r.apply(np.array([1e308, 1e308]))).all()


def test_errors():
    with pytest.raises(ConfigError, match="unknown retarget preset"):
        Retargeter(MOUTH, "vrm2")
    with pytest.raises(ConfigError, match="same channel"):
        Retargeter(["JawOpen", "jawOpen"], "arkit")
    with pytest.raises(ConfigError, match="shape"):
        Retargeter(MOUTH, "vrm1").apply(np.zeros(3))
    with pytest.raises(ConfigError):
        Retargeter(MOUTH, "vrm1").apply_block(np.zeros(len(MOUTH)))
    assert get_preset("VRM1") is PRESETS["vrm1"]


def test_docstring_says_heuristic():
    assert "heuristic" in retarget_module.__doc__.lower()
    assert "heuristic" in PRESETS["oculus"].description


# --- mapping files -----------------------------------------------------------


def write(tmp_path, content, name="rig.json"):
    path = tmp_path / name
    path.write_text(content if isinstance(content, str) else json.dumps(content), encoding="utf-8")
    return path


def test_mapping_file(tmp_path):
    path = write(tmp_path, {
        "name": "my rig",
        "targets": {
            "MouthOpen": {"JawOpen": 1.0},
            "MouthSmile": {"mouthSmile_L": 0.5, "MouthSmileRight": 0.5},
            "Frown": {"MouthSmileLeft": -1.0},
        },
        "clamp": [-1, 1],
    })  # fmt: skip
    r = Retargeter(["JawOpen", "MouthSmileLeft", "MouthSmileRight"], path)
    assert r.targets == ("MouthOpen", "MouthSmile", "Frown")
    np.testing.assert_allclose(r.apply(np.array([0.4, 0.6, 0.2])), [0.4, 0.4, -0.6])
    assert (r.lo, r.hi) == (-1.0, 1.0)
    # a string path works too, and the default clamp is [0, 1]
    path2 = write(tmp_path, {"targets": {"X": {"JawOpen": 2.0}}}, "b.json")
    assert Retargeter(["JawOpen"], str(path2)).apply(np.array([0.9]))[0] == 1.0


def test_mapping_may_use_model_specific_channels(tmp_path):
    path = write(tmp_path, {"targets": {"Open": {"Custom": 1.0}}})
    with pytest.raises(ConfigError, match="Custom"):
        load_mapping(path)
    r = Retargeter(["Custom", "JawOpen"], path)
    assert r.apply(np.array([0.3, 0.9]))[0] == pytest.approx(0.3)


@pytest.mark.parametrize(
    "content, field",
    [
        ("{not json", "bad JSON at line 1"),
        ("[1, 2]", "top level"),
        ({"targets": {}}, "targets"),
        ({"target": {"A": {"JawOpen": 1}}}, "unknown field"),
        ({"targets": {"A": {"JawOpenn": 1}}}, "targets.A.JawOpenn: unknown source channel"),
        ({"targets": {"A": {"JawOpen": "1"}}}, "targets.A.JawOpen: weight must be a number"),
        ({"targets": {"A": {"JawOpen": True}}}, "targets.A.JawOpen: weight must be a number"),
        ({"targets": {"A": [1]}}, "targets.A: expected an object"),
        ({"targets": {"A": {"JawOpen": 1, "jawOpen": 1}}}, "given twice"),
        ({"targets": {"A": {"JawOpen": 1}}, "clamp": [1, 0]}, "clamp: lo must be below hi"),
        ({"targets": {"A": {"JawOpen": 1}}, "clamp": [0]}, "clamp: expected"),
        ({"targets": {"A": {"JawOpen": 1}}, "clamp": [0, "x"]}, "clamp[1]"),
    ],
)
def test_mapping_errors_name_file_and_field(tmp_path, content, field):
    path = write(tmp_path, content)
    with pytest.raises(ConfigError) as info:
        load_mapping(path)
    message = str(info.value)
    assert message.startswith(str(path))
    assert field in message


def test_mapping_nan_weight_is_refused(tmp_path):
    path = write(tmp_path, '{"targets": {"A": {"JawOpen": NaN}}}')
    with pytest.raises(ConfigError, match="finite"):
        load_mapping(path)


def test_missing_mapping_file(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_mapping(tmp_path / "nope.json")
