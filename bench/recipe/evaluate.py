"""Metrics of the paper (Sec. 4.2, Eq. 7-10), overall and broken down by condition factors."""

from __future__ import annotations

import numpy as np
import pandas as pd

METRICS = ("rmse", "mae", "mse", "r2")


def regression_metrics(y_true, y_pred) -> dict[str, float]:
    """RMSE, MAE, MSE (Eq. 7-9) and R2 = 1 - MSE / Var(gt) (Eq. 10, population variance).

    With the population variance, Eq. 10 is exactly scikit-learn's `r2_score`. A constant
    ground truth has no variance: R2 is then NaN rather than a division by zero.
    """
    y_true = np.asarray(y_true, dtype=np.float64)
    y_pred = np.asarray(y_pred, dtype=np.float64)
    if y_true.shape != y_pred.shape or y_true.ndim != 1 or y_true.size == 0:
        raise ValueError(
            f"expected two 1-D arrays of the same non-zero length, got {y_true.shape} and {y_pred.shape}"
        )
    error = y_pred - y_true
    mse = float(np.mean(error**2))
    var = float(np.var(y_true))
    return {
        "rmse": float(np.sqrt(mse)),
        "mae": float(np.mean(np.abs(error))),
        "mse": mse,
        "r2": 1.0 - mse / var if var > 0 else float("nan"),
    }


def breakdown(predictions: pd.DataFrame, by: str) -> dict[str, dict[str, float]]:
    """Metrics on the normalised force per value of `by` (object, angle or lux)."""
    return {
        str(value): regression_metrics(group["y_true"], group["y_pred"])
        for value, group in predictions.groupby(by, sort=True)
    }


def final_metrics(predictions: pd.DataFrame) -> dict[str, float]:
    """Every final test metric of a run, named as MLflow receives them.

    `predictions` has one row per test sample with columns object, angle, lux, y_true, y_pred
    (normalised force) and y_true_newton, y_pred_newton.
    """
    metrics = {
        f"test_{k}": v
        for k, v in regression_metrics(predictions.y_true, predictions.y_pred).items()
    }
    newton = regression_metrics(predictions.y_true_newton, predictions.y_pred_newton)
    metrics["test_rmse_newton"] = newton["rmse"]
    metrics["test_mae_newton"] = newton["mae"]
    for obj, values in breakdown(predictions, "object").items():
        for name in METRICS:
            metrics[f"test_{name}_{obj}"] = values[name]
    for factor in ("angle", "lux"):
        for value, values in breakdown(predictions, factor).items():
            metrics[f"test_r2_{factor}{value}"] = values["r2"]
            metrics[f"test_rmse_{factor}{value}"] = values["rmse"]
    return metrics


def trace_lag(y_true, y_pred, max_lag: int = 20) -> float:
    """Frames by which a prediction trace lags the truth: the shift L in -max_lag..max_lag
    maximising the correlation of `y_pred[t]` with `y_true[t - L]` (positive: late).

    NaN when the trace is shorter than `2 * max_lag + 2` frames or either side is constant.
    """
    y_true = np.asarray(y_true, dtype=np.float64)
    y_pred = np.asarray(y_pred, dtype=np.float64)
    n = len(y_true)
    if n != len(y_pred) or n < 2 * max_lag + 2:
        return float("nan")
    best, best_corr = float("nan"), -np.inf
    for lag in range(-max_lag, max_lag + 1):
        a = y_true[: n - lag] if lag >= 0 else y_true[-lag:]
        b = y_pred[lag:] if lag >= 0 else y_pred[: n + lag]
        if a.std() == 0 or b.std() == 0:
            continue
        corr = float(np.corrcoef(a, b)[0, 1])
        if corr > best_corr:
            best, best_corr = float(lag), corr
    return best
