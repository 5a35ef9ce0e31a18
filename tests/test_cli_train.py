"""``dam-live train`` and ``dam-live eval`` on a few real GRID utterances."""

from __future__ import annotations

import json

import pytest

from dam_live.cli import main
from dam_live.cli.train import DEFAULTS
from dam_live.model import load_model
from dam_live.train.fit import FIT_DEFAULTS

GRID_IDS = ("bbaf3s", "bbaf4p", "bbal6n", "bbal7s", "bbal8p", "bbal9a", "bbas1s", "bbas2p")


def test_cli_defaults_match_the_fit_defaults():
    for key, value in DEFAULTS.items():
        assert FIT_DEFAULTS[key] == value, key


def _files(grid_dir, ids):
    return [str(grid_dir / f"{uid}.csv") for uid in ids]


@pytest.mark.data
def test_train_writes_a_mouth_model(grid_dir, tmp_path, capsys):
    out = tmp_path / "model.json"
    code = main(["train", *_files(grid_dir, GRID_IDS), "--out", str(out), "--order", "2",
                 "--credit", "GRID (Cooke et al. 2006), CC BY 4.0", "--no-progress"])
    assert code == 0
    model = load_model(out)
    assert "JawOpen" in model.channels and "MouthPucker" in model.channels
    assert all(c.startswith(("Jaw", "Mouth", "Cheek", "Tongue")) for c in model.channels)
    assert "EyeBlinkLeft" not in model.channels
    assert model.order == 2 and model.output_form == "normalised" and model.sigma_after is not None
    training = model.metadata["training"]
    assert training["n_utterances"] == len(GRID_IDS)
    assert training["utterances"] == sorted(GRID_IDS)
    assert model.metadata["credit"].startswith("GRID")
    assert "ZH" in model.fallbacks and "unseen" in training["fallback_reasons"]["ZH"]
    err = capsys.readouterr().err
    assert "fallbacks:" in err and "train RMSE" in err and f"wrote {out}" in err


@pytest.mark.data
def test_train_holdout_leaves_out_the_eval_test_split(grid_dir, tmp_path):
    from dam_live.train.split import split_uids

    ids = GRID_IDS + ("bbas3a", "bbaszn", "bbaz4n", "bbaz5s")
    out = tmp_path / "m.json"
    assert main(["train", *_files(grid_dir, ids), "--out", str(out), "--order", "1", "--holdout", "0.2",
                 "--no-progress"]) == 0
    train, test = split_uids(list(ids), test_fraction=0.2)
    training = load_model(out).metadata["training"]
    assert training["utterances"] == sorted(train)
    assert training["split"]["held_out"] == len(test)


@pytest.mark.data
@pytest.mark.slow  # fits models (training)
def test_eval_json_has_one_key_per_model(grid_dir, tmp_path, capsys):
    ids = GRID_IDS + ("bbas3a", "bbaszn", "bbaz4n", "bbaz5s", "bbaz6p", "bbaz7a")
    model_path = tmp_path / "m.json"
    assert main(["train", *_files(grid_dir, ids[:4]), "--out", str(model_path), "--order", "1",
                 "--channels", "JawOpen,MouthClose,MouthPucker,MouthSmileLeft,MouthSmileRight",
                 "--no-progress"]) == 0
    capsys.readouterr()
    train, test = _files(grid_dir, ids[4:11]), _files(grid_dir, ids[11:])
    plot = tmp_path / "fig.png"
    code = main(["eval", "--model", str(model_path), "--train", *train, "--test", *test, "--json",
                 "--plot", str(plot), "--no-progress"])
    assert code == 0
    report = json.loads(capsys.readouterr().out)
    for key in ("dam", "dam_stream", "cohen_massaro", "mmm", "static", "mean_pose", "ratios", "channels",
                "n_train_utterances", "n_test_utterances"):
        assert key in report, key
    assert report["n_train_utterances"] == 7 and report["n_test_utterances"] == 3
    assert report["channels"] == ["JawOpen", "MouthClose", "MouthPucker", "MouthSmileLeft", "MouthSmileRight"]
    assert 0 < report["dam"]["rmse"] < 0.2
    assert set(report["dam"]["per_channel"]) == {"JawOpen", "MouthClose", "MouthPucker", "MouthSmile"}
    assert report["dam_model"]["source"].startswith("the given model")
    assert plot.stat().st_size > 10_000


@pytest.mark.data
def test_eval_refuses_test_data_seen_in_training(grid_dir, tmp_path, capsys):
    files = _files(grid_dir, GRID_IDS[:5])
    code = main(["eval", "--train", *files[:4], "--test", *files[3:], "--no-progress"])
    assert code == 1
    assert "both training and test" in capsys.readouterr().err


def test_eval_needs_train_data(capsys):
    with pytest.raises(SystemExit):
        main(["eval"])
    assert "--train" in capsys.readouterr().err


def test_a_bad_out_path_fails_before_any_work(tmp_path, capsys):
    # It failed only after the whole fit before: the folder is checked first
    # (the data here would not even load).
    assert main(["train", str(tmp_path / "no-data"), "--out", str(tmp_path / "missing" / "m.json")]) != 0
    err = capsys.readouterr().err
    assert "--out" in err and "does not exist" in err and "no-data" not in err


def test_context_pulls_need_context_and_positive_values(tmp_path, capsys):
    out = str(tmp_path / "m.json")
    assert main(["train", str(tmp_path), "--out", out, "--context-pulls", "3"]) != 0
    assert "--context-pulls needs --context" in capsys.readouterr().err
    assert main(["train", str(tmp_path), "--out", out, "--context", "--context-pulls", "-1"]) != 0
    assert "positive" in capsys.readouterr().err


@pytest.mark.data
def test_train_with_context_and_validation_chooses_the_pull(grid_dir, tmp_path, capsys):
    ids = GRID_IDS + ("bbas3a", "bbaszn", "bbaz4n", "bbaz5s")
    out = tmp_path / "m.json"
    assert main(["train", *_files(grid_dir, ids), "--out", str(out), "--order", "1", "--validation", "0.3",
                 "--context", "--context-pulls", "1", "100", "--no-progress"]) == 0
    model = load_model(out)
    record = model.metadata["training"]["context"]
    assert model.context_groups is not None and record["pull"] in (1.0, 100.0)
    assert record["pull"] == min((1.0, 100.0), key=lambda p: record["validation_rmse"][str(p)])
    assert "context animemes" in capsys.readouterr().err
