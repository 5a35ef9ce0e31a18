"""The video recipe end to end: ten shared videos -> key-shape signals -> a model driving a rig."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dam_live.sources.align import compare_alignment_sets
from dam_live.cli import main
from dam_live.errors import DataError
from dam_live.io.dataset import load_dataset
from dam_live.model import load_model
from dam_live.retarget import Retargeter, load_mapping
from dam_live.synth import synthesize
from dam_live.video.keyshapes import LipFrames, load_keyshapes, load_lip_landmarks
from dam_live.video.recipe import evaluate_on_landmarks, find_transcript, write_signal_folder
from dam_live.video.track import tracker_available


def test_find_transcript(tmp_path):
    video = tmp_path / "video" / "take1.mp4"
    video.parent.mkdir()
    video.write_bytes(b"")
    (tmp_path / "take1.txt").write_text("bin blue at f three soon\n")
    assert find_transcript(video) == "bin blue at f three soon"
    (tmp_path / "texts").mkdir()
    (tmp_path / "texts" / "take1.txt").write_text("place red by g nine now")
    assert find_transcript(video, [tmp_path / "texts"]) == "place red by g nine now"
    with pytest.raises(DataError, match="no transcript"):
        find_transcript(tmp_path / "other.mp4")


def test_signal_folder_pairs_csvs_with_textgrids(tmp_path, rng):
    from dam_live.io.textgrid import write_textgrid
    from dam_live.video.keyshapes import find_keyshapes

    lips = rng.normal(0.0, 0.3, (40, 3)) + rng.normal(0.0, 0.02, (100, 40, 3))
    lips[10] = np.nan
    frames = LipFrames(lips, np.tile(np.arange(50) / 25.0, 2), ("a", "b"), np.array([0, 50, 100]))
    keys, _ = find_keyshapes(frames, k=3, k_values=[3], subsample=80, evaluation=19)
    grids = tmp_path / "grids"
    grids.mkdir()
    write_textgrid(grids / "a.TextGrid", {"phones": [(0.0, 1.0, "AA"), (1.0, 2.0, "sil")]}, xmin=0.0, xmax=2.0)
    summary = write_signal_folder(frames, keys, tmp_path / "out", textgrid_folders=[grids])
    assert summary["written"] == 2 and summary["without_textgrid"] == 1 and summary["dropped_frames"] == 1
    assert 0.999 < summary["weight_sum_min"] <= summary["weight_sum_max"] < 1.001
    utterances, report = load_dataset(tmp_path / "out", skip_bad=True)
    assert [u.uid for u in utterances] == ["a"] and report.reasons["unpaired"] == 1
    assert utterances[0].channels == keys.names and len(utterances[0].times) == 49


needs_tracker = pytest.mark.skipif(
    not tracker_available(),
    reason="MediaPipe face mesh not installed (pip install 'dam_live[track]' or .ci/setup-track)",
)


@needs_tracker
@pytest.mark.slow
@pytest.mark.data
def test_from_video_on_the_ten_shared_videos(grid_dir, tmp_path, capsys):
    videos = sorted((grid_dir / "video").glob("*.mpg"))
    assert len(videos) == 10
    out = tmp_path / "character"
    code = main(["from-video", *map(str, videos), "--out-dir", str(out), "--arkit", str(grid_dir), "--no-progress"])
    assert code == 0
    assert "key shapes; reconstruction RMS" in capsys.readouterr().out

    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["held_out_uids"]) == {"bbal6n", "bbas3a"}  # dam-live eval's hash split
    assert sum(summary["untracked_frames"].values()) == 0
    model = load_model(out / "model.json")
    keys = load_keyshapes(out / "keyshapes.json")
    assert model.channels == keys.names and 3 <= keys.k <= 10
    assert sorted(model.metadata["training"]["utterances"]) == sorted(summary["train_uids"])
    assert {s["uid"] for s in keys.sources} <= set(summary["train_uids"])  # keys from training videos only
    assert summary["reconstruction"]["unexplained"] < 0.2
    assert (out / "keyshapes.png").stat().st_size > 10_000

    # The audio went through the aligner: its phones agree with the shared alignments.
    pairs = [(grid_dir / f"{v.stem}.TextGrid", out / "aligned" / f"{v.stem}.TextGrid") for v in videos]
    agreement = compare_alignment_sets(pairs)
    assert agreement["boundary_median"] < 0.03 and agreement["label_agreement"] > 0.9

    # The signals are a training folder; the mapping drives an ARKit rig.
    utterances, _ = load_dataset(out / "signals")
    assert len(utterances) == 10
    values = np.concatenate([u.values for u in utterances])
    assert values.min() >= 0.0 and np.allclose(values.sum(1), 1.0, atol=1e-3)
    retarget = Retargeter(model.channels, load_mapping(out / "mapping.json", source_channels=model.channels))
    assert "JawOpen" in retarget.targets
    test = next(u for u in utterances if u.uid == "bbas3a")
    rig = retarget.apply_block(synthesize(model, test.events, test.times, strict=False))
    jaw = rig[:, retarget.targets.index("JawOpen")]
    assert np.all((0.0 <= rig) & (rig <= 1.0)) and jaw.max() > 2 * jaw.min() + 0.01

    # Scored on shared utterances cross-mapped onto the video's key shapes, same split as dam-live eval.
    landmarks = load_lip_landmarks(grid_dir / "lip_landmarks.npz")
    subset = landmarks.subset(landmarks.uids[:200])
    report = evaluate_on_landmarks(model, keys, subset, textgrid_folders=[grid_dir], baselines="floors")
    assert report["n_test_utterances"] >= 20
    assert not set(report["test_uids"]) & set(summary["train_uids"])
    assert report["dam"]["rmse"] < report["mean_pose"]["rmse"]
    assert report["reconstruction"]["unexplained"] < 0.3
