"""XGBoost models with manifests: fit, save as models/<name>.ubj + <name>.json, load and check.

The manifest records the pipeline settings the model was trained with; `load_model` refuses a
model whose settings differ from the monitor's (principle 1), naming the file and the mismatch.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import xgboost as xgb

from monitor.pipeline import PipelineSettings
from propvent import config

MODELS_DIR = config.ROOT / "models"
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


def fit(X, y_state, hyper: dict, cfg: dict, seed: int = 0, nthread: int | None = None) -> xgb.Booster:
    """Fit a 4-class model on states 1..4 (encoded 0..3)."""
    params, rounds = xgb_params(hyper, cfg, seed)
    if nthread:
        params["nthread"] = nthread
    d = xgb.DMatrix(np.asarray(X, np.float32), label=np.asarray(y_state) - 1)
    return xgb.train(params, d, num_boost_round=rounds)


def predict_state(booster: xgb.Booster, X) -> np.ndarray:
    """Batch predictions, states 1..4 (training and evaluation; the monitor uses monitor.classifier)."""
    p = booster.inplace_predict(np.asarray(X, np.float32))
    return np.argmax(p, axis=1) + 1


def save_model(booster: xgb.Booster, name_or_path, manifest: dict) -> Path:
    path = Path(name_or_path)
    if path.suffix != ".ubj":
        path = MODELS_DIR / f"{name_or_path}.ubj"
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


def model_path(name_or_path) -> Path:
    p = Path(name_or_path)
    if p.suffix != ".ubj":
        p = MODELS_DIR / f"{name_or_path}.ubj"
    return p


def load_manifest(name_or_path) -> tuple[Path, dict]:
    path = model_path(name_or_path)
    if not path.exists():
        raise FileNotFoundError(f"model file {path} not found: train one with `propvent train` "
                                f"or use the committed models/default.ubj")
    man_path = path.with_suffix(".json")
    if not man_path.exists():
        raise FileNotFoundError(f"model manifest {man_path} not found next to {path}: a model needs its manifest; "
                                f"retrain with `propvent train`")
    try:
        return path, json.loads(man_path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{man_path}: not valid JSON ({e}); retrain with `propvent train`") from None


def check_pipeline(manifest: dict, settings: PipelineSettings, path) -> None:
    """Refuse a model trained with other pipeline settings, naming the file and each difference."""
    diff = settings.mismatch(manifest.get("pipeline", {}))
    if diff:
        raise ValueError(f"model {path} was trained with other pipeline settings than configs/pipeline.toml: "
                         + "; ".join(diff) + ". Retrain it (`propvent train`) or restore the settings.")


def load_model(name_or_path, settings: PipelineSettings | None = None) -> tuple[xgb.Booster, dict, Path]:
    """Booster + manifest, after checking the manifest against the pipeline settings."""
    path, manifest = load_manifest(name_or_path)
    check_pipeline(manifest, settings or PipelineSettings.from_config(), path.with_suffix(".json"))
    booster = xgb.Booster()
    booster.load_model(str(path))
    return booster, manifest, path
