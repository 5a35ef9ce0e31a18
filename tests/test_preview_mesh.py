"""The procedural head and its morph targets (pure NumPy, no GL)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dam_live.errors import RenderError
from dam_live.preview.mesh import (
    MORPH_CHANNELS,
    build_face_mesh,
    morph_index,
    weights_to_morph_vector,
)
from dam_live.retarget import normalise_channel_name

REQUIRED = (
    "JawOpen MouthClose MouthFunnel MouthPucker MouthSmileLeft MouthSmileRight MouthStretchLeft "
    "MouthStretchRight MouthRollLower MouthRollUpper MouthPressLeft MouthPressRight "
    "MouthLowerDownLeft MouthLowerDownRight MouthUpperUpLeft MouthUpperUpRight MouthShrugLower "
    "MouthShrugUpper MouthFrownLeft MouthFrownRight MouthDimpleLeft MouthDimpleRight MouthLeft "
    "MouthRight JawForward JawLeft JawRight CheekPuff TongueOut"
).split()


@pytest.fixture(scope="module")
def mesh():
    return build_face_mesh()


def one_hot(name: str, value: float = 1.0) -> np.ndarray:
    w = np.zeros(len(MORPH_CHANNELS), dtype=np.float32)
    w[MORPH_CHANNELS.index(name)] = value
    return w


def test_every_required_channel_has_a_morph_target():
    assert set(REQUIRED) <= set(MORPH_CHANNELS)
    assert len(set(MORPH_CHANNELS)) == len(MORPH_CHANNELS)


def test_arrays_have_consistent_shapes_and_are_finite(mesh):
    v = mesh.vertex_count
    assert v > 5000
    assert mesh.positions.shape == (v, 3) and mesh.normals.shape == (v, 3)
    assert mesh.material.shape == (v,) and mesh.params.shape == (v, 2)
    assert mesh.morph_positions.shape == (len(MORPH_CHANNELS), v, 3)
    assert mesh.morph_normals.shape == mesh.morph_positions.shape
    assert mesh.indices.dtype == np.uint32 and mesh.indices.max() < v
    for array in (mesh.positions, mesh.normals, mesh.params, mesh.morph_positions, mesh.morph_normals):
        assert np.isfinite(array).all()
    np.testing.assert_allclose(np.linalg.norm(mesh.normals, axis=1), 1.0, atol=1e-4)


def test_every_morph_target_is_non_trivial(mesh):
    biggest = np.abs(mesh.morph_positions).max(axis=(1, 2))
    for name, size in zip(MORPH_CHANNELS, biggest):
        assert 0.015 < size < 0.5, f"{name}: largest delta {size:.4f} head units"
        # and it moves more than a handful of vertices
        moved = np.linalg.norm(mesh.morph_positions[MORPH_CHANNELS.index(name)], axis=1) > 1e-3
        assert moved.sum() > 20, name


def test_vertices_past_morph_vertex_count_never_move(mesh):
    assert 0 < mesh.morph_vertex_count < mesh.vertex_count
    assert not mesh.morph_positions[:, mesh.morph_vertex_count :].any()


def test_skin_normals_point_out_of_the_head(mesh):
    face = mesh.parts["face"]
    skin = mesh.params[face, 1] == 0
    p, n = mesh.positions[face][skin], mesh.normals[face][skin]
    assert np.mean(np.sum(p * n, axis=1) > 0) > 0.95


def test_the_mouth_is_closed_at_rest(mesh):
    upper, lower = mesh.seam[:, 0], mesh.seam[:, 1]
    assert len(upper) > 40
    np.testing.assert_allclose(mesh.positions[upper], mesh.positions[lower], atol=1e-6)
    # the seam spans the mouth, corner to corner
    x = mesh.mouth.local(mesh.positions[upper])[:, 0]
    assert x.min() < -0.9 * mesh.mouth.half_width and x.max() > 0.9 * mesh.mouth.half_width


def test_jaw_open_lowers_the_lower_lip_and_keeps_the_upper_one(mesh):
    frame = mesh.mouth
    rest = frame.local(mesh.positions)
    posed = frame.local(mesh.blend(one_hot("JawOpen")))
    centre = mesh.seam[np.abs(rest[mesh.seam[:, 0], 0]) < 0.05]
    assert len(centre) >= 2
    upper_drop = posed[centre[:, 0], 1] - rest[centre[:, 0], 1]
    lower_drop = posed[centre[:, 1], 1] - rest[centre[:, 1], 1]
    np.testing.assert_allclose(upper_drop, 0.0, atol=0.01)  # the upper lip (nearly) stays
    assert (lower_drop < -0.2).all()  # the lower lip goes down with the jaw
    lower_teeth = mesh.parts["lower_teeth"]
    upper_teeth = mesh.parts["upper_teeth"]
    assert (posed[lower_teeth, 1] - rest[lower_teeth, 1]).mean() < -0.15
    np.testing.assert_allclose(posed[upper_teeth], rest[upper_teeth], atol=1e-6)


def test_mouth_close_shuts_lips_that_jaw_open_parted(mesh):
    pairs = mesh.seam.ravel()
    both = one_hot("JawOpen") + one_hot("MouthClose")
    np.testing.assert_allclose(mesh.blend(both)[pairs], mesh.positions[pairs], atol=1e-5)


def test_left_channels_move_the_faces_left_which_is_plus_x(mesh):
    frame = mesh.mouth
    rest = frame.local(mesh.positions)
    for left, right in (("MouthSmileLeft", "MouthSmileRight"), ("MouthLowerDownLeft", "MouthLowerDownRight")):
        d_left = np.linalg.norm(mesh.morph_positions[MORPH_CHANNELS.index(left)], axis=1)
        d_right = np.linalg.norm(mesh.morph_positions[MORPH_CHANNELS.index(right)], axis=1)
        assert rest[d_left > 1e-3, 0].mean() > 0.05
        assert rest[d_right > 1e-3, 0].mean() < -0.05
        # mirror images of each other
        assert math.isclose(d_left.sum(), d_right.sum(), rel_tol=0.02)
    shift = mesh.morph_positions[MORPH_CHANNELS.index("MouthLeft")]
    assert shift[:, 0].max() > 0.05 and shift[:, 0].min() > -1e-6


def test_tongue_out_moves_the_tongue_tip_forward_only(mesh):
    delta = mesh.morph_positions[MORPH_CHANNELS.index("TongueOut")]
    tongue = mesh.parts["tongue"]
    forward = delta[tongue] @ mesh.mouth.forward
    assert forward.max() > 0.15
    moved = np.flatnonzero(np.linalg.norm(delta, axis=1) > 0)
    assert moved.min() >= tongue.start and moved.max() < tongue.stop


def test_blend_checks_the_weight_count(mesh):
    with pytest.raises(RenderError):
        mesh.blend(np.zeros(3))


def test_weights_to_morph_vector_clips_and_limits_mouth_close():
    channels = ("JawOpen", "MouthClose", "EyeBlinkLeft", "mouthSmile_L", "tongueOut")
    w = weights_to_morph_vector([0.3, 0.9, 1.0, 1.7, float("nan")], channels)
    assert w.dtype == np.float32 and w.shape == (len(MORPH_CHANNELS),)
    assert w[MORPH_CHANNELS.index("JawOpen")] == pytest.approx(0.3)
    assert w[MORPH_CHANNELS.index("MouthClose")] == pytest.approx(0.3)  # not beyond JawOpen
    assert w[MORPH_CHANNELS.index("MouthSmileLeft")] == 1.0  # clipped
    assert w[MORPH_CHANNELS.index("TongueOut")] == 0.0  # NaN drawn as 0
    assert np.count_nonzero(w) == 3  # EyeBlinkLeft has no morph target


def test_channel_names_are_normalised():
    assert normalise_channel_name("mouthSmile_L") == "MouthSmileLeft"
    assert normalise_channel_name("jawOpen") == "JawOpen"
    assert normalise_channel_name("MouthRight") == "MouthRight"
    assert morph_index(["x", "JawOpen", "jawOpen"]) == {1: 0}  # first spelling wins
