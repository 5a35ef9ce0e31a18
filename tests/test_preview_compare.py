"""The preview's comparison mode: picking a held-out utterance, the three
sequences, and (GL) real side-by-side renders of GRID and of a small set."""

from __future__ import annotations

import shutil
import wave

import numpy as np
import pytest
from PIL import Image

from dam_live.cli import main
from dam_live.errors import ConfigError, DataError, RenderError, TrainingError
from dam_live.io.capture import Utterance
from dam_live.io.livelink import write_livelink_csv
from dam_live.io.textgrid import write_textgrid
from dam_live.model import DamModel
from dam_live.preview.compare import (
    Comparison,
    build_comparison,
    fit_baseline,
    model_training_uids,
    select_utterance,
    shared_channels,
    spread_sample,
)
from dam_live.train.baselines import save_baselines
from dam_live.train.evaluate import predict_offline
from dam_live.train.split import split_uids
from factories import SMALL_CLASSES, probe_streams, small_model, small_speech, small_utterance

CLASSES = SMALL_CLASSES
MODEL_CHANNELS = ("JawOpen", "MouthClose", "MouthPucker", "TongueOut")
DATA_CHANNELS = ("EyeBlinkLeft", "JawOpen", "MouthClose", "MouthPucker")  # no TongueOut, an eye extra
SHARED = ("JawOpen", "MouthClose", "MouthPucker")
UIDS = [f"u{q:03d}" for q in range(40)]
TRAIN_UIDS, TEST_UIDS = split_uids(UIDS)
LUMA = np.array([0.2126, 0.7152, 0.0722])


def _model(rng, *, training=None) -> DamModel:
    metadata = {"training": {"utterances": list(training)}} if training is not None else {}
    return small_model(rng, MODEL_CHANNELS, metadata=metadata)


def _utterance(rng, uid: str, *, fps: float = 25.0) -> Utterance:
    events = small_speech(rng, phones=6, durations=(0.08, 0.2), edge=0.3)
    return small_utterance(
        uid, events, DATA_CHANNELS, fps=fps, values=lambda times: rng.uniform(0.0, 0.6, (times.size, len(DATA_CHANNELS)))
    )


@pytest.fixture
def utterances(rng):
    return [_utterance(rng, uid) for uid in UIDS]


# --- choosing the utterance --------------------------------------------------------------


def test_default_is_the_first_held_out_test_utterance():
    assert select_utterance(UIDS) == TEST_UIDS[0]
    # the model trained on the first test id: the next one
    assert select_utterance(UIDS, model_training={TEST_UIDS[0]}) == TEST_UIDS[1]
    assert select_utterance(UIDS, baseline_training=TEST_UIDS[:2]) == TEST_UIDS[2]
    assert select_utterance(UIDS, uid=TRAIN_UIDS[3]) == TRAIN_UIDS[3]  # trained on by neither: allowed


def test_refuses_training_data_and_unknown_ids():
    with pytest.raises(TrainingError, match=rf"{TRAIN_UIDS[0]}' is one the DAM model was trained on.*held-out"):
        select_utterance(UIDS, uid=TRAIN_UIDS[0], model_training=TRAIN_UIDS)
    with pytest.raises(TrainingError, match="one the baseline was fitted on"):
        select_utterance(UIDS, uid=TEST_UIDS[1], baseline_training={TEST_UIDS[1]})
    with pytest.raises(DataError, match=r"'nope' is not in the data \(40 utterances: u000, u001"):
        select_utterance(UIDS, uid="nope")
    with pytest.raises(TrainingError, match=r"all \d+ test utterances .* were used to train"):
        select_utterance(UIDS, model_training=UIDS)


def test_model_training_uids_reads_the_metadata(rng):
    assert model_training_uids(_model(rng)) == set()
    assert model_training_uids(_model(rng, training=["a", "b"])) == {"a", "b"}


def test_shared_channels_and_spread_sample():
    assert shared_channels(MODEL_CHANNELS, DATA_CHANNELS) == SHARED
    assert shared_channels(MODEL_CHANNELS, DATA_CHANNELS, ("MouthClose", "JawOpen")) == ("JawOpen", "MouthClose")
    items = list(range(10))
    assert spread_sample(items, 4) == [0, 3, 6, 9]
    assert spread_sample(items, None) == items and spread_sample(items, 50) == items
    with pytest.raises(ConfigError):
        spread_sample(items, 0)


# --- the three sequences -------------------------------------------------------------------


def test_build_comparison_fits_the_asked_baseline_on_training_data(rng, utterances):
    model = _model(rng)
    result = build_comparison(utterances, model, baseline="static", fit=True, max_train=12)
    chosen = next(u for u in utterances if u.uid == TEST_UIDS[0])
    assert result.uid == chosen.uid and result.split_part == "test"
    assert result.channels == SHARED and result.labels == ("recorded", "DAM", "static poses")
    np.testing.assert_array_equal(result.recorded, chosen.select(SHARED).values)
    np.testing.assert_allclose(result.dam, predict_offline(model, chosen, SHARED))
    # the same baseline fitted by hand on the same 12 spread training utterances
    train = spread_sample([u for u in utterances if u.uid in set(TRAIN_UIDS)], 12)
    expected = fit_baseline("static", train, SHARED).predict(chosen.select(SHARED))
    np.testing.assert_allclose(result.baseline, expected)
    assert f"fitted on 12 of the {len(TRAIN_UIDS)} training utterances" == result.baseline_source
    rmse = np.sqrt(np.mean((expected - result.recorded) ** 2))
    assert result.rmse == {"DAM": pytest.approx(np.sqrt(np.mean((result.dam - result.recorded) ** 2))),
                           "static poses": pytest.approx(rmse)}  # fmt: skip
    assert result.audio is None  # loaded utterances: no file to look beside
    assert result.summary().startswith(f"{chosen.uid} (test part of the split")
    tiles = result.tiles()
    assert [t[0] for t in tiles] == ["recorded", "DAM", "static poses"] and all(t[2] == SHARED for t in tiles)


def test_a_chosen_training_utterance_is_left_out_of_the_fit(rng, utterances):
    log = []
    result = build_comparison(
        utterances, _model(rng), baseline="mean_pose", uid=TRAIN_UIDS[0], fit=True, max_train=None, log=log.append
    )
    assert result.split_part == "training"
    others = [u for u in utterances if u.uid in set(TRAIN_UIDS[1:])]
    np.testing.assert_allclose(result.baseline[0], np.concatenate([u.select(SHARED).values for u in others]).mean(0))
    assert result.baseline_source == f"fitted on {len(others)} training utterances"
    assert log == [f"fitting mean pose on {len(others)} training utterances (3 channels)"]


def test_refusals(rng, utterances):
    with pytest.raises(TrainingError, match="DAM model was trained on"):
        build_comparison(utterances, _model(rng, training=TEST_UIDS[:3]), uid=TEST_UIDS[2], fit=True)
    with pytest.raises(ConfigError, match="dam-live eval --baselines"):
        build_comparison(utterances, _model(rng), baseline="mmm")  # no baselines, fitting not allowed
    with pytest.raises(ConfigError, match="unknown baseline 'lstm'"):
        build_comparison(utterances, _model(rng), baseline="lstm", fit=True)
    static = fit_baseline("static", utterances[:5], SHARED)
    with pytest.raises(ConfigError, match="hold static, not 'mmm'"):
        build_comparison(utterances, _model(rng), baseline="mmm", baselines={"static": static})
    with pytest.raises(TrainingError, match="baseline was fitted on"):
        build_comparison(
            utterances, _model(rng), baseline="static", uid=TEST_UIDS[0], baselines={"static": static},
            baseline_train_uids=[TEST_UIDS[0]],
        )  # fmt: skip


def test_given_baselines_are_used_over_their_channels(rng, utterances):
    train = [u for u in utterances if u.uid in set(TRAIN_UIDS)]
    static = fit_baseline("static", train, ("MouthPucker", "JawOpen"))  # a subset, another order
    result = build_comparison(
        utterances, _model(rng), baseline="static", baselines={"static": static},
        baseline_train_uids=TRAIN_UIDS,
    )  # fmt: skip
    chosen = next(u for u in utterances if u.uid == result.uid)
    assert result.uid == TEST_UIDS[0] and result.channels == ("JawOpen", "MouthPucker")
    np.testing.assert_allclose(result.baseline, static.predict(chosen.select(static.channels))[:, [1, 0]])
    assert result.baseline_source == f"fitted on {len(TRAIN_UIDS)} training utterances"


def test_resample_and_head():
    times = np.arange(5) * 0.04
    values = np.arange(10.0).reshape(5, 2)
    comparison = Comparison(
        uid="x", times=times, channels=("JawOpen", "MouthClose"), recorded=values, dam=values * 2,
        baseline=values * 3, baseline_name="mmm", baseline_source="given", audio=None, split_part="test",
        rmse={"DAM": 1.0, "MMM": 2.0},
    )  # fmt: skip
    assert comparison.fps == pytest.approx(25.0) and comparison.regular
    double = comparison.resampled(50.0)
    np.testing.assert_allclose(double.times, np.arange(9) * 0.02)
    np.testing.assert_allclose(double.recorded[::2], values)
    np.testing.assert_allclose(double.recorded[1::2], 0.5 * (values[:-1] + values[1:]))
    np.testing.assert_allclose(double.baseline, 3 * double.recorded)
    assert double.rmse == comparison.rmse  # scored at the capture's own frames
    short = double.head(3)
    assert short.times.shape == (3,) and short.dam.shape == (3, 2)
    with pytest.raises(ConfigError):
        comparison.resampled(0.0)
    with pytest.raises(ConfigError):
        comparison.head(0)
    assert not Comparison(**{**comparison.__dict__, "times": np.array([0, 0.04, 0.12, 0.16, 0.2])}).regular


# --- from files: lazy loading, the audio beside the CSV, the CLI ----------------------------


def _write_folder(folder, utterances, *, wav: bool = True):
    folder.mkdir(parents=True, exist_ok=True)
    for u in utterances:
        write_livelink_csv(folder / f"{u.uid}.csv", u.times, u.values, u.channels, fps=25)
        phones = [(e.start, e.end, e.phoneme) for e in u.events]
        write_textgrid(folder / f"{u.uid}.TextGrid", {"phones": phones}, xmin=0.0, xmax=phones[-1][1])
        if wav:
            with wave.open(str(folder / f"{u.uid}.wav"), "wb") as handle:
                handle.setnchannels(1), handle.setsampwidth(2), handle.setframerate(8000)
                handle.writeframes(np.zeros(int(8000 * u.times[-1]), dtype="<i2").tobytes())
    return folder


def test_build_from_a_folder_finds_the_audio(rng, utterances, tmp_path):
    folder = _write_folder(tmp_path / "set", utterances)
    result = build_comparison(folder, _model(rng), baseline="static", fit=True, max_train=8)
    assert result.uid == TEST_UIDS[0] and result.audio == folder / f"{TEST_UIDS[0]}.wav"
    assert result.baseline_source == f"fitted on 8 of the {len(TRAIN_UIDS)} training utterances"
    (folder / f"{TEST_UIDS[0]}.wav").unlink()
    assert build_comparison(folder, _model(rng), baseline="mean_pose", fit=True).audio is None


def test_cli_compare_user_errors(tmp_path, capsys):
    cases = [
        (["--compare", "x"], "renders to a file only"),
        (["--compare", "x", "--out", "a.gif", "--max-train", "0"], "--max-train"),
        (["--compare", "x", "--out", "a.gif", "--max-frames", "0"], "--max-frames"),
        (["--compare", "x", "--out", "a.gif", "--baselines", str(tmp_path / "no.npz")], "dam-live eval --baselines"),
        (["--compare", str(tmp_path / "none"), "--out", "a.gif", "--baseline", "static"], "no such file"),
    ]
    for extra, message in cases:
        assert main(["preview", *extra]) == 1, extra
        err = capsys.readouterr().err
        assert "dam-live preview: error:" in err and message in err, (extra, err)


# --- real renders (GL) -----------------------------------------------------------------------


@pytest.fixture(scope="module")
def gl_mouth_box():
    """The pixel box of a wide-open mouth in a 160x160 head tile (skips without headless GL)."""
    from dam_live.preview.renderer import FaceRenderer

    try:
        with FaceRenderer((160, 160)) as renderer:
            return renderer.mouth_box([1.0], ["JawOpen"])
    except RenderError as error:
        pytest.skip(f"no headless GL: {error}")


@pytest.fixture(scope="module")
def headless_gl(gl_mouth_box):
    """Skips the test when there is no headless GL."""


def _tiles(frame: np.ndarray, n: int = 3) -> list[np.ndarray]:
    width = frame.shape[1] // n
    return [frame[:, k * width : (k + 1) * width].astype(np.float64) for k in range(n)]


@pytest.mark.gl
@pytest.mark.slow  # fits a baseline on the shared data and renders
def test_grid_compare_renders_three_moving_mouths(grid_dir, gl_mouth_box, tmp_path, capsys):
    out = tmp_path / "frames"
    args = ["preview", "--compare", str(grid_dir), "--baseline", "static", "--max-train", "20", "--headless",
            "--out", f"{out}/", "--size", "160x160", "--fps", "5", "--max-frames", "10", "--no-overlay"]  # fmt: skip
    assert main(args) == 0, capsys.readouterr().err
    err = capsys.readouterr().err
    assert "fitting static poses on 20 of the" in err
    summary = next(line for line in err.splitlines() if "RMSE vs recorded: DAM " in line)
    assert "(test part of the split" in summary and "static poses 0." in summary
    frames = [np.asarray(Image.open(p)) for p in sorted(out.glob("frame_*.png"))]
    assert len(frames) == 10 and frames[0].shape == (160, 480, 3)
    # three tiles, each a head: skin at the tile's centre, and three different labels
    for tile in _tiles(frames[0]):
        r, g, b = tile[70:90, 70:90].reshape(-1, 3).mean(axis=0)
        assert r > 150 and r > g > b, (r, g, b)
    labels = [t[:14, :70] for t in _tiles(frames[0])]
    assert all(np.abs(labels[i] - labels[j]).mean() > 5 for i, j in ((0, 1), (0, 2), (1, 2)))
    x0, y0, x1, y1 = gl_mouth_box
    mouths = np.array([[t[y0:y1, x0:x1] for t in _tiles(f)] for f in frames])  # (T, 3, h, w, 3)
    dark = (mouths @ LUMA < 60).sum(axis=(2, 3))  # (T, 3) pixels of open mouth
    assert dark[:, 0].max() >= dark[0, 0] + 10, dark[:, 0]  # the recorded mouth opens
    change = np.abs(mouths - mouths[:1]).mean(axis=(2, 3, 4))  # (T, 3) vs the first frame
    assert change[:, 0].max() > 5 and change[:, 1].max() > 5  # recorded and DAM mouths move
    between = np.abs(mouths[:, :1] - mouths[:, 1:]).mean(axis=(2, 3, 4))  # recorded vs DAM, vs static
    assert (between.max(axis=0) > 3).all(), between


@pytest.mark.gl
@pytest.mark.skipif(shutil.which("ffprobe") is None, reason="ffmpeg not installed")
def test_mp4_with_a_baselines_file_gets_the_audio(rng, utterances, tmp_path, capsys, headless_gl):
    folder = _write_folder(tmp_path / "set", utterances)
    model_path = tmp_path / "model.json"
    _model(rng).save(model_path)
    train = [u for u in utterances if u.uid in set(TRAIN_UIDS)]
    baselines_path = tmp_path / "b.npz"
    save_baselines(baselines_path, {"static": fit_baseline("static", train, SHARED)}, train_uids=TRAIN_UIDS)
    out = tmp_path / "c.mp4"
    args = ["preview", "--compare", str(folder), "--model", str(model_path), "--baselines", str(baselines_path),
            "--baseline", "static", "--headless", "--out", str(out), "--size", "64x48", "--fps", "10"]  # fmt: skip
    assert main(args) == 0, capsys.readouterr().err
    err = capsys.readouterr().err
    assert f"baselines static from {baselines_path} ({len(TRAIN_UIDS)} training utterances)" in err
    assert "fitting" not in err
    streams = probe_streams(out)
    assert set(streams) == {"video", "audio"}
    assert (streams["video"]["width"], streams["video"]["height"]) == (192, 48)
    chosen = next(u for u in utterances if u.uid == TEST_UIDS[0])
    span = chosen.times[-1]
    assert int(streams["video"]["nb_read_frames"]) == int(np.floor(span * 10 + 1e-9)) + 1
