"""Cross-mapping frames onto key shapes: non-negative blends, signals CSV, rig mapping."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.optimize import nnls

from dam_live.errors import ConfigError, DataError
from dam_live.io.livelink import read_capture_csv, read_time_csv
from dam_live.retarget import Retargeter, load_mapping
from dam_live.video.crossmap import (
    arkit_poses,
    crossmap,
    mapping_dict,
    project_simplex,
    reconstruct,
    reconstruction_error,
    signal_names,
    solve_simplex,
    write_mapping,
    write_signals_csv,
)


def _keys(rng, k=5, landmarks=40):
    """Lip-like key shapes: a shared base plus distinct offsets."""
    base = rng.normal(0.0, 0.3, (landmarks, 3))
    return base + rng.normal(0.0, 0.05, (k, landmarks, 3))


def test_synthetic_blends_are_recovered_exactly(rng):
    keys = _keys(rng)
    weights = rng.dirichlet(np.full(len(keys), 0.7), size=50)
    frames = reconstruct(weights, keys)
    mapped = crossmap(frames, keys)
    assert mapped.weights.shape == (50, 5)
    np.testing.assert_allclose(mapped.weights, weights, atol=1e-6)
    assert np.nanmax(mapped.residual) < 1e-8


def test_weights_are_non_negative_and_sum_to_one_off_the_hull(rng):
    keys = _keys(rng)
    frames = keys.mean(0) + rng.normal(0.0, 0.1, (40, 40, 3))  # far outside the keys' hull
    mapped = crossmap(frames, keys)
    assert np.all(mapped.weights >= 0.0)
    np.testing.assert_allclose(mapped.weights.sum(1), 1.0, atol=2e-3)
    # The blend is the best one: no vertex of the simplex does better.
    single = np.sqrt(((frames[:, None] - keys[None]) ** 2).mean(axis=(2, 3))).min(1)
    assert np.all(mapped.residual <= single + 1e-9)


def test_plain_nnls_without_the_sum_row(rng):
    keys = _keys(rng, k=4)
    frame = 1.7 * keys[1] + 0.4 * keys[3]  # a sum of 2.1: only plain NNLS reaches it
    mapped = crossmap(frame[None], keys, affine_weight=0.0)
    np.testing.assert_allclose(mapped.weights[0], [0.0, 1.7, 0.0, 0.4], atol=1e-8)
    expected, _ = nnls(keys.reshape(4, -1).T, frame.ravel())
    np.testing.assert_allclose(mapped.weights[0], expected, atol=1e-10)


def test_untracked_frames_give_nan_rows_and_others_are_unaffected(rng):
    keys = _keys(rng)
    frames = reconstruct(rng.dirichlet(np.ones(5), size=6), keys)
    frames[2] = np.nan
    mapped = crossmap(frames, keys)
    assert np.all(np.isnan(mapped.weights[2])) and np.isnan(mapped.residual[2])
    assert np.all(np.isfinite(np.delete(mapped.weights, 2, axis=0)))


def test_bad_input_is_a_clear_error(rng):
    keys = _keys(rng)
    with pytest.raises(DataError, match="numbers per frame"):
        crossmap(np.zeros((3, 20, 3)), keys)
    bad = keys.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(DataError, match="NaN"):
        crossmap(keys, bad)
    with pytest.raises(ConfigError):
        crossmap(keys, keys, affine_weight=-1.0)


def test_project_simplex_known_values(rng):
    np.testing.assert_allclose(project_simplex(np.array([[0.5, 0.5, 0.5]])), [[1 / 3, 1 / 3, 1 / 3]])
    np.testing.assert_allclose(project_simplex(np.array([[2.0, 0.0]])), [[1.0, 0.0]])
    np.testing.assert_allclose(project_simplex(np.array([[0.2, 0.3, 0.5]])), [[0.2, 0.3, 0.5]])
    values = rng.normal(0.0, 2.0, (200, 6))
    projected = project_simplex(values)
    assert np.all(projected >= 0.0)
    np.testing.assert_allclose(projected.sum(1), 1.0)
    np.testing.assert_allclose(project_simplex(projected), projected, atol=1e-12)


def test_batched_solver_agrees_with_nnls(rng):
    keys = _keys(rng, k=6)
    frames = keys.mean(0) + rng.normal(0.0, 0.04, (80, 40, 3))
    exact = crossmap(frames, keys)
    weights, squared = solve_simplex(keys.reshape(6, -1), frames.reshape(80, -1), iterations=400)
    np.testing.assert_allclose(np.sqrt(squared / 120), exact.residual, rtol=1e-3, atol=1e-6)
    np.testing.assert_allclose(weights.sum(1), 1.0)


def test_reconstruction_error_measures(rng):
    frames = rng.normal(0.0, 0.1, (30, 40, 3))
    perfect = reconstruction_error(frames, frames)
    assert perfect["rms"] == 0.0 and perfect["unexplained"] == 0.0 and perfect["frames"] == 30
    mean_only = reconstruction_error(frames, np.broadcast_to(frames.mean(0), frames.shape))
    assert mean_only["unexplained"] == pytest.approx(1.0)
    frames[0] = np.nan
    assert reconstruction_error(frames, frames)["frames"] == 29


def test_signals_csv_is_a_training_capture(tmp_path):
    names = signal_names(3)
    assert names == ("Key1", "Key2", "Key3")
    times = np.arange(5) / 25.0
    weights = np.array([[1, 0, 0], [0.5, 0.5, 0], [np.nan] * 3, [0, 0.25, 0.75], [0, 0, 1]], dtype=float)
    path = tmp_path / "u1.csv"
    assert write_signals_csv(path, times, weights, names) == 4
    read_times, values, channels = read_time_csv(path)
    assert channels == names
    np.testing.assert_allclose(read_times, times[[0, 1, 3, 4]])
    np.testing.assert_allclose(values, weights[[0, 1, 3, 4]], atol=1e-6)


def test_rig_mapping_loads_and_retargets(tmp_path):
    names = signal_names(3)
    path = tmp_path / "rig.json"
    write_mapping(path, mapping_dict(names, rig_shapes=["Rest", "Open", "Round"]))
    preset = load_mapping(path, source_channels=names)
    assert preset.targets == ("Rest", "Open", "Round")
    retarget = Retargeter(names, preset)
    np.testing.assert_allclose(retarget.apply(np.array([0.2, 0.5, 0.3])), [0.2, 0.5, 0.3])
    with pytest.raises(ConfigError):
        mapping_dict(names, rig_shapes=["A", "B"])
    with pytest.raises(ConfigError):
        mapping_dict(names, rig_shapes=["A", "A", "B"])


def test_arkit_mapping_blends_the_key_poses(tmp_path):
    names = signal_names(2)
    poses = {"Key1": {"JawOpen": 0.05, "MouthClose": 0.3}, "Key2": {"JawOpen": 0.6, "MouthFunnel": 0.004}}
    mapping = mapping_dict(names, arkit_poses=poses)
    assert mapping["targets"] == {"JawOpen": {"Key1": 0.05, "Key2": 0.6}, "MouthClose": {"Key1": 0.3}}
    path = tmp_path / "arkit.json"
    write_mapping(path, mapping)
    retarget = Retargeter(names, load_mapping(path, source_channels=names))
    out = retarget.as_dict(retarget.apply(np.array([0.5, 0.5])))
    assert out["JawOpen"] == pytest.approx(0.325)
    assert out["MouthClose"] == pytest.approx(0.15)
    assert json.loads(path.read_text())["clamp"] == [0.0, 1.0]
    with pytest.raises(ConfigError):
        mapping_dict(names, arkit_poses=poses, rig_shapes=["A", "B"])


@pytest.mark.data
def test_arkit_poses_come_from_the_source_frame(grid_dir):
    sources = [{"uid": "bbaf3s", "time": 0.4}, {"uid": "bbaf4p", "time": 1.2}]
    poses = arkit_poses(("Key1", "Key2"), sources, [grid_dir])
    times, values, channels = read_capture_csv(grid_dir / "bbaf3s.csv")
    row = int(np.argmin(np.abs(times - 0.4)))
    assert poses["Key1"]["JawOpen"] == pytest.approx(values[row, channels.index("JawOpen")])
    assert all(c.startswith(("Jaw", "Mouth", "Cheek", "Tongue")) for c in poses["Key2"])
    assert "EyeBlinkLeft" not in poses["Key1"]
    with pytest.raises(DataError, match="no capture"):
        arkit_poses(("Key1",), [{"uid": "nosuch", "time": 0.0}], [grid_dir])
    with pytest.raises(DataError, match="no frame"):
        arkit_poses(("Key1",), [{"uid": "bbaf3s", "time": 99.0}], [grid_dir])
