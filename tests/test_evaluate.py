"""Metrics of Eq. 7-10 on numbers worked out by hand."""

import math

import numpy as np
import pandas as pd
import pytest
from sklearn.metrics import mean_absolute_error, mean_squared_error, r2_score

from bench.recipe.evaluate import breakdown, final_metrics, regression_metrics


def test_regression_metrics_by_hand():
    # errors 0.1, -0.1, 0.2, 0.0 -> MSE = (0.01 + 0.01 + 0.04 + 0) / 4 = 0.015
    y_true = [0.0, 0.5, 0.5, 1.0]
    y_pred = [0.1, 0.4, 0.7, 1.0]
    m = regression_metrics(y_true, y_pred)
    assert m["mse"] == pytest.approx(0.015)
    assert m["rmse"] == pytest.approx(math.sqrt(0.015))
    assert m["mae"] == pytest.approx(0.1)  # (0.1 + 0.1 + 0.2 + 0) / 4
    # Var(gt): mean 0.5, deviations 0.25, 0, 0, 0.25 -> 0.125; R2 = 1 - 0.015 / 0.125 = 0.88
    assert m["r2"] == pytest.approx(0.88)


def test_regression_metrics_equal_scikit_learn():
    rng = np.random.default_rng(0)
    y_true = rng.random(200)
    y_pred = y_true + rng.normal(0, 0.1, 200)
    m = regression_metrics(y_true, y_pred)
    assert m["mse"] == pytest.approx(mean_squared_error(y_true, y_pred))
    assert m["mae"] == pytest.approx(mean_absolute_error(y_true, y_pred))
    assert m["r2"] == pytest.approx(r2_score(y_true, y_pred))


def test_constant_ground_truth_gives_nan_r2_and_bad_shapes_raise():
    assert math.isnan(regression_metrics([0.5, 0.5], [0.4, 0.6])["r2"])
    with pytest.raises(ValueError, match="same non-zero length"):
        regression_metrics([0.1, 0.2], [0.1])
    with pytest.raises(ValueError):
        regression_metrics([], [])


def test_breakdown_and_final_metric_names():
    predictions = pd.DataFrame(
        {
            "object": ["sponge", "sponge", "tube", "tube"],
            "angle": [0, 10, 0, 10],
            "lux": [350, 350, 750, 750],
            "y_true": [0.0, 1.0, 0.0, 1.0],
            "y_pred": [0.0, 0.5, 0.5, 1.0],
        }
    )
    predictions["y_true_newton"] = predictions.y_true * 4.0
    predictions["y_pred_newton"] = predictions.y_pred * 4.0
    by_object = breakdown(predictions, "object")
    # sponge: errors 0, -0.5 -> MSE 0.125, Var 0.25 -> R2 0.5
    assert by_object["sponge"]["mse"] == pytest.approx(0.125)
    assert by_object["sponge"]["r2"] == pytest.approx(0.5)
    metrics = final_metrics(predictions)
    assert metrics["test_mse"] == pytest.approx(0.125)
    assert metrics["test_rmse_newton"] == pytest.approx(4.0 * math.sqrt(0.125))
    assert metrics["test_mae_newton"] == pytest.approx(4.0 * 0.25)
    assert metrics["test_r2_tube"] == pytest.approx(0.5)
    assert {"test_r2_angle0", "test_r2_lux750", "test_rmse_papercup"} - set(metrics) == {
        "test_rmse_papercup"
    }
