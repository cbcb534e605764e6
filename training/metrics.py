"""Classification metrics on ventilation states 1..4 (the paper's and the honest ones)."""
from __future__ import annotations

import numpy as np

STATES = (1, 2, 3, 4)


def confusion(y_true, y_pred) -> np.ndarray:
    """4x4 counts, rows = true state 1..4, columns = predicted state 1..4 (paper Table 4)."""
    m = np.zeros((4, 4), dtype=np.int64)
    np.add.at(m, (np.asarray(y_true) - 1, np.asarray(y_pred) - 1), 1)
    return m


def per_state_recall(y_true, y_pred) -> dict:
    """Share of each true state classified correctly (the paper's per-state 'accuracy'); None if absent."""
    c = confusion(y_true, y_pred)
    return {str(s): (float(c[s - 1, s - 1] / c[s - 1].sum()) if c[s - 1].sum() else None) for s in STATES}


def balanced_accuracy(y_true, y_pred) -> float:
    """Mean recall over the states present."""
    r = [v for v in per_state_recall(y_true, y_pred).values() if v is not None]
    return float(np.mean(r)) if r else float("nan")


def macro_f1(y_true, y_pred) -> float:
    """Mean F1 over the states present in truth or prediction."""
    c = confusion(y_true, y_pred)
    f1 = []
    for k in range(4):
        tp, fp, fn = c[k, k], c[:, k].sum() - c[k, k], c[k].sum() - c[k, k]
        if tp + fp + fn:
            f1.append(2 * tp / (2 * tp + fp + fn))
    return float(np.mean(f1)) if f1 else float("nan")


def label_errors(y_true, y_pred) -> dict:
    """The paper's Table 3 metrics, treating labels 1..4 as numbers: MAPE (%), MSE, MAE."""
    t, p = np.asarray(y_true, float), np.asarray(y_pred, float)
    return {"MAPE": float(np.mean(np.abs(t - p) / t) * 100.0), "MSE": float(np.mean((t - p) ** 2)),
            "MAE": float(np.mean(np.abs(t - p)))}


def summary(y_true, y_pred) -> dict:
    y_true, y_pred = np.asarray(y_true), np.asarray(y_pred)
    return {"n": int(len(y_true)), "accuracy": float(np.mean(y_true == y_pred)) if len(y_true) else float("nan"),
            "balanced_accuracy": balanced_accuracy(y_true, y_pred), "macro_f1": macro_f1(y_true, y_pred),
            "per_state_recall": per_state_recall(y_true, y_pred), "confusion": confusion(y_true, y_pred).tolist(),
            **label_errors(y_true, y_pred)}


def fitness(y_true, y_pred, kind: str = "error") -> float:
    """Tuning fitness, lower is better: classification error (the paper's) or 1 - balanced accuracy."""
    if kind == "error":
        return float(np.mean(np.asarray(y_true) != np.asarray(y_pred)))
    if kind == "balanced":
        return 1.0 - balanced_accuracy(y_true, y_pred)
    raise ValueError(f"fitness must be 'error' or 'balanced', not {kind!r}")
