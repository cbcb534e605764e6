"""XGBoost models with manifests: fit, and save as <name>.ubj + <name>.json.

Loading (with the manifest check against the pipeline settings) is propvent.chain.model_file's job: the
monitor is the one that refuses a model trained with other settings (principle 1).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import xgboost as xgb

from ..core import config

INT_PARAMS = ("max_depth", "n_estimators")


def xgb_params(hyper: dict, cfg: dict, seed: int) -> tuple[dict, int]:
    """XGBoost train() parameters and the number of rounds from the Table 2 hyperparameters."""
    x = cfg["xgboost"]
    p = {"objective": x["objective"], "num_class": x["num_class"], "tree_method": x["tree_method"],
         "nthread": x["nthread"], "max_bin": x["max_bin"], "seed": seed, "verbosity": 0}
    h = dict(hyper)
    rounds = int(h.pop("n_estimators", 100))
    rename = {"alpha": "alpha", "lambda": "lambda", "reg_alpha": "alpha", "reg_lambda": "lambda"}
    for k, v in h.items():
        p[rename.get(k, k)] = int(v) if k in INT_PARAMS else float(v)
    return p, rounds


def class_weights(labels, kind: str) -> np.ndarray | None:
    """Per-row weights from class frequencies, normalised to a mean of 1 over the rows:
    "balanced" 1/frequency (every class weighs the same in total), "sqrt" 1/sqrt(frequency),
    "none" no weights (None). configs/training.toml [classes]."""
    if kind == "none":
        return None
    y = np.asarray(labels)
    classes, idx, counts = np.unique(y, return_inverse=True, return_counts=True)
    f = counts / counts.sum()
    if kind == "balanced":
        w = 1.0 / f
    elif kind == "sqrt":
        w = 1.0 / np.sqrt(f)
    else:
        raise ValueError(f"class weighting must be 'none', 'balanced' or 'sqrt', not {kind!r}")
    w = w / np.sum(w * f)
    return w[idx]


def fit(X, y, hyper: dict, cfg: dict, seed: int = 0, nthread: int | None = None, weights: str = "none",
        n_classes: int | None = None) -> xgb.Booster:
    """Fit a softprob model on labels 1..n_classes (encoded 0..n-1): the ventilation states 1..4, or
    for the horizon trigger 1 (no full ventilation within H s) / 2 (full within H s). weights: the
    class weighting (class_weights)."""
    params, rounds = xgb_params(hyper, cfg, seed)
    if n_classes:
        params["num_class"] = int(n_classes)
    if nthread:
        params["nthread"] = nthread
    y = np.asarray(y)
    d = xgb.DMatrix(np.asarray(X, np.float32), label=y - 1, weight=class_weights(y, weights))
    return xgb.train(params, d, num_boost_round=rounds)


def predict_proba(booster: xgb.Booster, X) -> np.ndarray:
    """Batch class probabilities (N, n_classes)."""
    return booster.inplace_predict(np.asarray(X, np.float32))


def predict_state(booster: xgb.Booster, X) -> np.ndarray:
    """Batch predictions, states 1..4 (training and evaluation; the monitor uses propvent.chain.classifier)."""
    p = booster.inplace_predict(np.asarray(X, np.float32))
    return np.argmax(p, axis=1) + 1


def save_model(booster: xgb.Booster, name_or_path, manifest: dict) -> Path:
    """Write the booster and its manifest; a bare name goes to propvent.core.config.models_dir()."""
    path = config.model_path(name_or_path)
    path.parent.mkdir(parents=True, exist_ok=True)
    booster.save_model(str(path))
    path.with_suffix(".json").write_text(json.dumps(manifest, indent=1, default=jsonable))
    return path


def jsonable(o):
    """json.dumps default= for numpy scalars and arrays."""
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o))
