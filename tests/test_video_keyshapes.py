"""Key lip shapes: exemplar selection, the K curve, labels, the file and the sheet."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dam_live.cli import main
from dam_live.errors import DataError
from dam_live.video.crossmap import reconstruct
from dam_live.video.keyshapes import (
    LipFrames,
    choose_k,
    draw_sheet,
    find_keyshapes,
    frame_phonemes,
    label_keys,
    load_keyshapes,
    load_lip_landmarks,
    reconstruction_curve,
    select_keyshapes,
    tracking_noise,
)
from dam_live.video.track import LIP_LANDMARK_IDS


def _corners(rng, count=4):
    """Distinct lip-like extreme shapes (40 landmarks) around a shared base."""
    base = rng.normal(0.0, 0.3, (40, 3))
    return base + rng.normal(0.0, 0.06, (count, 40, 3))


def _frames_from(rng, corners, *, utterances=6, length=80, noise=0.001):
    """Utterances of frames that blend the corners; every corner also appears as a frame."""
    lips = []
    for _ in range(utterances):
        weights = rng.dirichlet(np.full(len(corners), 0.5), size=length)
        weights[rng.integers(length)] = np.eye(len(corners))[rng.integers(len(corners))]
        lips.append(reconstruct(weights, corners) + rng.normal(0.0, noise, (length, 40, 3)))
    lips = np.concatenate(lips)
    for i, corner in enumerate(corners):  # each extreme exactly once
        lips[(i % utterances) * length + 3 + i] = corner
    offsets = np.arange(utterances + 1) * length
    times = np.tile(np.arange(length) / 25.0, utterances)
    return LipFrames(lips, times, tuple(f"u{i}" for i in range(utterances)), offsets)


def test_selection_finds_the_extremes(rng):
    corners = _corners(rng)
    frames = _frames_from(rng, corners, noise=0.0)
    flat = frames.lips.reshape(frames.n_frames, -1)
    keys, cost = select_keyshapes(flat, 4, candidate_percentile=100.0)
    found = flat[keys].reshape(4, 40, 3)
    # Each true extreme is one of the keys (they are real frames of the data).
    distance = np.abs(found[:, None] - corners[None]).max(axis=(2, 3))
    assert sorted(distance.argmin(1).tolist()) == [0, 1, 2, 3]
    assert distance.min(1).max() < 1e-12
    assert cost < 1e-8


def test_error_decreases_with_k_and_choose_k(rng):
    corners = _corners(rng, 5)
    frames = _frames_from(rng, corners, utterances=5, length=60, noise=0.002)
    flat = frames.lips.reshape(frames.n_frames, -1)
    curve = reconstruction_curve(flat[::2], [1, 2, 3, 4, 5, 6, 7], evaluation=flat[1::2])
    errors = [c["rms"] for c in curve]
    assert all(later <= earlier * (1 + 1e-3) for earlier, later in zip(errors, errors[1:]))
    assert errors[0] > 5 * errors[4]
    assert errors[4] < 0.004  # five keys explain blends of five shapes down to the noise
    noise = tracking_noise(frames)
    assert choose_k(curve, 2 * noise) <= 5
    assert choose_k(curve, 0.0) == 7  # never reached: the largest K


def test_tracking_noise_of_white_noise(rng):
    still = np.broadcast_to(rng.normal(0.0, 0.3, (40, 3)), (2000, 40, 3))
    lips = still + rng.normal(0.0, 0.003, still.shape)
    frames = LipFrames(lips, np.arange(2000) / 25.0, ("a", "b"), np.array([0, 1000, 2000]))
    assert tracking_noise(frames) == pytest.approx(0.003, rel=0.03)


def test_find_keyshapes_keeps_real_frames_and_labels(rng):
    corners = _corners(rng)
    frames = _frames_from(rng, corners)
    lips = frames.lips.copy()
    lips[7] = np.nan  # an untracked frame
    frames = LipFrames(lips, frames.times, frames.uids, frames.offsets)
    phonemes = ["AA" if i % 2 else "P" for i in range(frames.n_frames)]
    keys, weights = find_keyshapes(frames, k=4, k_values=range(1, 5), phonemes=phonemes, subsample=300, evaluation=100)
    assert keys.k == 4 and keys.names == ("Key1", "Key2", "Key3", "Key4")
    for name, source, shape in zip(keys.names, keys.sources, keys.lips):
        _, utterance = frames.utterance(source["uid"])
        np.testing.assert_array_equal(shape, utterance[source["frame"]])  # an exemplar, not an average
        assert source["phoneme"] in ("AA", "P")
    assert weights.shape == (frames.n_frames, 4)
    assert np.all(np.isnan(weights[7])) and np.all(np.nan_to_num(weights) >= 0)
    assert [c["k"] for c in keys.curve] == [1, 2, 3, 4]
    assert keys.reconstruction["frames"] == frames.n_frames - 1
    assert keys.reconstruction["rms"] < 0.003
    assert all(len(top) == 2 for top in keys.top_phonemes)


def test_label_keys_ranks_by_mean_weight():
    weights = np.array([[1.0, 0.0]] * 30 + [[0.2, 0.8]] * 30 + [[0.5, 0.5]] * 5)
    phonemes = ["P"] * 30 + ["AA"] * 30 + ["UW"] * 5
    top, table = label_keys(weights, phonemes, top=2, min_phoneme_frames=20)
    assert [p for p, _ in top[0]] == ["P", "AA"] and top[0][0][1] == pytest.approx(1.0)
    assert top[1][0][0] == "AA" and top[1][0][1] == pytest.approx(0.8)
    assert "UW" not in table  # too few frames to rank


def test_file_round_trip_and_errors(tmp_path, rng):
    frames = _frames_from(rng, _corners(rng), utterances=3, length=40)
    keys, _ = find_keyshapes(frames, k=3, k_values=[1, 2, 3], subsample=100, evaluation=20)
    path = tmp_path / "keys.json"
    keys.save(path)
    data = json.loads(path.read_text())
    assert data["format"] == "dam_live.keyshapes" and data["landmark_ids"] == list(LIP_LANDMARK_IDS)
    back = load_keyshapes(path)
    assert back.names == keys.names
    np.testing.assert_allclose(back.lips, keys.lips, atol=1e-6)
    assert back.sources[0]["uid"] == keys.sources[0]["uid"]
    data["keys"][0]["lips"] = data["keys"][0]["lips"][:10]
    path.write_text(json.dumps(data))
    with pytest.raises(DataError, match="40 finite"):
        load_keyshapes(path)
    path.write_text('{"format": "something else"}')
    with pytest.raises(DataError, match="not a dam_live key-shape file"):
        load_keyshapes(path)
    path.write_text("{not json")
    with pytest.raises(DataError, match="not valid JSON"):
        load_keyshapes(path)


def test_sheet_is_a_png(tmp_path, rng):
    frames = _frames_from(rng, _corners(rng), utterances=2, length=40)
    keys, _ = find_keyshapes(frames, k=3, k_values=[3], subsample=60, evaluation=20, phonemes=["AA"] * 80)
    out = draw_sheet(keys, tmp_path / "sheet.png", title="test")
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


def test_load_errors(tmp_path):
    with pytest.raises(DataError, match="cannot read"):
        load_lip_landmarks(tmp_path / "missing.npz", fps=25)
    np.savez(tmp_path / "bad.npz", uid=np.array(["a"]), lips=np.zeros((1, 40, 3)))
    with pytest.raises(DataError, match="missing array"):
        load_lip_landmarks(tmp_path / "bad.npz", fps=25)


@pytest.mark.slow
@pytest.mark.data
def test_shared_landmarks_and_textgrids(grid_dir):
    frames = load_lip_landmarks(grid_dir / "lip_landmarks.npz")
    assert frames.n_frames == 59170 and len(frames.uids) == 789
    part = frames.subset(frames.uids[:40])
    times, _ = part.utterance("bbaf3s")
    assert len(times) == 75 and times[1] == pytest.approx(0.04)
    phonemes = frame_phonemes(part, [grid_dir])
    assert sum(p is not None for p in phonemes) == part.n_frames
    keys, _ = find_keyshapes(part, k_values=range(1, 7), phonemes=phonemes, subsample=500, evaluation=500)
    errors = [c["rms"] for c in keys.curve]
    assert all(later < earlier for earlier, later in zip(errors, errors[1:]))
    assert 3 <= keys.k <= 6
    assert keys.reconstruction["unexplained"] < 0.2
    # The most closed key (smallest inner-lip gap 13-14) is most active in silence or a bilabial.
    gap = np.linalg.norm(keys.lips[:, 1] - keys.lips[:, 2], axis=1)
    closed = int(np.argmin(gap))
    assert {p for p, _ in keys.top_phonemes[closed]} & {"sil", "P", "B", "M"}


@pytest.mark.slow
@pytest.mark.data
def test_cli_on_the_shared_landmarks(grid_dir, tmp_path, capsys):
    out, sheet = tmp_path / "keys.json", tmp_path / "keys.png"
    code = main(
        [
            "keyshapes", "--landmarks", str(grid_dir / "lip_landmarks.npz"), "--train-split",
            "--k", "5", "--k-max", "5", "--subsample", "600", "--out", str(out), "--sheet", str(sheet),
        ]
    )  # fmt: skip
    assert code == 0
    printed = capsys.readouterr().out
    assert "K = 5: reconstruction RMS" in printed
    keys = load_keyshapes(out)
    assert keys.k == 5 and keys.settings["utterances"] == 620
    assert sheet.stat().st_size > 10_000
