"""The training-speed measurement behind ``dam-live bench --train``."""

from __future__ import annotations

import pytest

from dam_live.bench.train import QUICK_COHEN_MASSARO, measure_training_speed
from dam_live.errors import ConfigError


def test_missing_data_is_reported_not_raised(tmp_path):
    result = measure_training_speed(data=tmp_path / "nowhere")
    assert "skipped" in result and "nowhere" in result["skipped"]


def test_bad_recipe_is_refused(tmp_path):
    with pytest.raises(ConfigError, match="recipe"):
        measure_training_speed(data=tmp_path, recipe="fastest")


@pytest.mark.slow  # fits models (training)
def test_quick_measurement_on_the_shared_data(grid_dir):
    result = measure_training_speed(data=grid_dir, quick=True, recipe="cli", max_rounds=2)
    assert result["utterances"] == 100 and result["frames"] > 5000
    assert result["recipe"] == "cli" and result["settings"] == {"max_rounds": 2}
    assert result["fit_seconds"] > 0 and result["total_seconds"] >= result["fit_seconds"]
    assert result["frames_per_second"] == pytest.approx(result["frames"] / result["fit_seconds"], rel=1e-2)
    assert 0 < result["train_rmse"] < 0.1 and result["channels"] >= 20
    # Cohen-Massaro, fitted in the same run on the same utterances, within --quick's limits
    assert result["cohen_massaro_fit_seconds"] > 0
    assert result["cohen_massaro_settings"] == QUICK_COHEN_MASSARO
    assert result["cohen_massaro_iterations"] <= (
        QUICK_COHEN_MASSARO["max_shared_iterations"] + result["channels"] * QUICK_COHEN_MASSARO["max_iterations"]
    )
    assert 0 < result["cohen_massaro_train_rmse"] < 0.1
    keys = list(result)
    assert keys.index("cohen_massaro_fit_seconds") == keys.index("fit_seconds") + 1  # printed beside it
