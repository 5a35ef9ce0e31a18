"""Held-out evaluation: the split, the scores, streaming scoring, the report."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dam_live.errors import TrainingError
from dam_live.synth import synthesize
from dam_live.train.evaluate import (
    DEFAULT_LOOKAHEAD,
    MODEL_ORDER,
    evaluate,
    format_report,
    plot_utterance,
    predict_offline,
    predict_streaming,
    public_report,
    score_predictions,
)
from factories import SMALL_CLASSES, small_model, small_speech, small_utterance

CLASSES = SMALL_CLASSES
CHANNELS = ("JawOpen", "MouthClose", "MouthPucker", "MouthSmileLeft", "MouthSmileRight")


def _model(rng, **changes):
    return small_model(rng, CHANNELS, **changes)


def _utterances(rng, model, n, *, noise=0.01, prefix="u"):
    out = []
    for q in range(n):
        events = small_speech(rng, phones=8, durations=(0.06, 0.2), edge=0.3)

        def noisy(times, events=events):
            return synthesize(model, events, times) + rng.normal(0, noise, (times.size, len(CHANNELS)))

        out.append(small_utterance(f"{prefix}{q:03d}", events, CHANNELS, fps=25.0, values=noisy))
    return out



def test_scores_are_rmse_per_frame_and_channel_with_paired_channels():
    target = np.array([[0.0, 0.0, 0.0, 0.0, 1.0], [1.0, 0.0, 0.5, 1.0, 0.0]])
    prediction = target + np.array([[0.1, -0.1, 0.0, 0.0, 0.0], [0.1, -0.1, 0.0, 0.2, -0.2]])
    score = score_predictions([prediction[:1], prediction[1:]], [target[:1], target[1:]], CHANNELS)
    assert score["rmse"] == pytest.approx(np.sqrt(np.mean((prediction - target) ** 2)))
    assert score["per_channel"]["JawOpen"]["rmse"] == pytest.approx(0.1)
    assert score["per_channel"]["JawOpen"]["corr"] == pytest.approx(1.0)
    # MouthSmile is the average of Left and Right: the +0.2 / -0.2 errors cancel
    assert score["per_channel"]["MouthSmile"]["rmse"] == pytest.approx(0.0, abs=1e-12)
    assert "MouthFunnel" not in score["per_channel"]  # not in the data
    assert score["per_channel"]["MouthClose"]["corr"] is None  # constant target


def test_streaming_prediction_equals_offline_with_enough_lookahead(rng):
    model = _model(rng)
    (utterance,) = _utterances(rng, model, 1)
    offline = predict_offline(model, utterance, CHANNELS)
    early = predict_streaming(model, utterance, CHANNELS, lookahead=100.0)
    np.testing.assert_allclose(early, offline, atol=1e-12)
    live = predict_streaming(model, utterance, CHANNELS)  # DEFAULT_LOOKAHEAD < the model's reach
    assert DEFAULT_LOOKAHEAD == 0.1
    assert np.max(np.abs(live - offline)) > 1e-4
    np.testing.assert_allclose(live[0], offline[0], atol=0.5)


@pytest.mark.slow  # fits models (training)
def test_evaluate_end_to_end_on_generated_data(rng, tmp_path):
    truth = _model(rng)
    utterances = _utterances(rng, truth, 30)
    fit_settings = {"training": {"settings": {
        "order": 2, "max_rounds": 3, "min_frames": 5, "output_form": "sum", "separate_spans": False,
    }}}
    given = _model(rng, metadata=fit_settings)
    report = evaluate(utterances, model=given)
    for name in MODEL_ORDER:
        assert report[name]["rmse"] > 0 and "JawOpen" in report[name]["per_channel"]
    assert report["n_train_utterances"] + report["n_test_utterances"] == 30
    assert report["ratios"]["paper"] == {"dam/cohen_massaro": 0.61, "dam/mmm": 0.66}
    assert report["ratios"]["dam/mmm"] == pytest.approx(report["dam"]["rmse"] / report["mmm"]["rmse"])
    assert report["channels"] == list(CHANNELS)
    assert "re-fitted" in report["dam_model"]["source"]
    # DAM re-fitted on data its own form generated: near the noise (0.01), below the floors
    assert report["dam"]["rmse"] < 0.02
    assert report["dam"]["rmse"] < report["static"]["rmse"] < report["mean_pose"]["rmse"]
    public = public_report(report)
    text = json.dumps(public)  # JSON-serialisable
    assert set(MODEL_ORDER) <= set(json.loads(text))
    assert not set(report["test_uids"]) & {u.uid for u in utterances if u.uid not in report["test_uids"]}
    table = format_report(report)
    assert "Cohen-Massaro" in table and "(paper 0.61)" in table and "MouthSmile" in table
    png = tmp_path / "fig.png"
    uid = plot_utterance(report, str(png))
    assert uid in report["test_uids"]
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000


def test_evaluate_refuses_overlapping_or_seen_test_data(rng):
    truth = _model(rng)
    train = _utterances(rng, truth, 6)
    test = _utterances(rng, truth, 3, prefix="t")
    with pytest.raises(TrainingError, match="both training and test"):
        evaluate(train, train[:2] + test, model=truth)
    seen = truth.replace(metadata={"training": {"utterances": [test[0].uid]}})
    with pytest.raises(TrainingError, match="trained on 1 of the test"):
        evaluate(train, test, model=seen)
    other = small_model(None, ("EyeBlinkLeft",), order=0, coefficients=np.zeros((len(CLASSES), 1, 1)),
                        sigma=np.ones(len(CLASSES)))
    with pytest.raises(TrainingError, match="none of the model's channels"):
        evaluate(train, test, model=other)


def test_a_model_trained_on_the_split_training_part_is_scored_as_is(rng):
    from dam_live.train.split import split_utterances
    from dam_live.train.fit import fit_dam

    truth = _model(rng)
    utterances = _utterances(rng, truth, 20)
    train, _ = split_utterances(utterances)
    model = fit_dam(train, channels=list(CHANNELS), order=1, max_rounds=2, min_frames=5).model
    report = evaluate(utterances, model=model)
    assert report["dam_model"]["source"] == "the given model (trained on exactly the training part of this split)"
    assert report["dam"]["rmse"] == pytest.approx(
        score_predictions([predict_offline(model, u, CHANNELS) for u in report["_test"]],
                          [u.values for u in report["_test"]], CHANNELS)["rmse"]
    )


@pytest.mark.slow  # fits models (training)
def test_baselines_file_is_written_then_reused_and_refitted_when_stale(rng, tmp_path):
    truth = _model(rng)
    utterances = _utterances(rng, truth, 24)
    fit_settings = {"training": {"settings": {"order": 1, "max_rounds": 2, "min_frames": 5}}}
    given = _model(rng, metadata=fit_settings)
    path = tmp_path / "baselines.npz"
    lines: list[str] = []
    first = evaluate(utterances, model=given, baselines_file=path, log=lines.append)
    assert path.is_file() and any("saved the fitted baselines" in line for line in lines)
    lines.clear()
    second = evaluate(utterances, model=given, baselines_file=path, log=lines.append)
    assert any("reusing the baselines" in line for line in lines)
    assert not any("fitting the baselines" in line for line in lines)
    for name in ("cohen_massaro", "mmm", "static", "mean_pose"):
        assert second[name]["rmse"] == first[name]["rmse"]
    # Other training utterances: the file is stale, so the baselines are fitted again.
    lines.clear()
    evaluate(utterances[:20], model=given, baselines_file=path, log=lines.append)
    assert any("fitted on other training utterances" in line for line in lines)
    assert any("fitting the baselines" in line for line in lines)


def test_card_tables_are_written_between_the_markers_and_rewritten_in_place(tmp_path):
    from dam_live.train.evaluate import CARD_BEGIN, CARD_END, MODEL_ORDER, card_tables, write_card_tables

    def entry(rmse):
        return {"rmse": rmse, "ratio_to_dam": 0.02 / rmse, "per_channel": {"JawOpen": {"rmse": rmse * 2, "corr": 0.9}}}

    report = {name: entry(0.02 + 0.001 * i) for i, name in enumerate(MODEL_ORDER)}
    report.update(ratios={"dam/cohen_massaro": 0.98, "dam/mmm": 0.9, "dam_stream/cohen_massaro": 0.99,
                          "dam_stream/mmm": 0.91}, dam_stream_at={"0.1": 0.021, "0.2": 0.0205, "0.3": 0.0203},
                  n_test_utterances=3, n_test_frames=200, n_train_utterances=9, channels=["JawOpen"], lookahead=0.1)
    card = tmp_path / "CARD.md"
    card.write_text(f"# Card\n\nintro\n\n{CARD_BEGIN}\nold table\n{CARD_END}\n\n## Limitations\n\nkept\n")
    write_card_tables(card, card_tables(report, command="dam-live eval ...", plot="fig.png"))
    text = card.read_text()
    assert "old table" not in text and "intro" in text and "## Limitations\n\nkept" in text
    assert "| DAM (offline) | 0.02000 | 1.000 |" in text and "DAM / Cohen-Massaro = **0.980**" in text
    assert "| RMSE | 0.02100 | 0.02050 | 0.02030 |" in text and "![" in text and "(fig.png)" in text
    assert text.count(CARD_BEGIN) == 1 and text.count(CARD_END) == 1
    write_card_tables(card, "new\n")  # again: replaced, not appended
    assert card.read_text().count(CARD_BEGIN) == 1 and "new\n" in card.read_text()
