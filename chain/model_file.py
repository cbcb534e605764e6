"""Model files: <name>.ubj (an XGBoost Booster) beside its manifest <name>.json.

Training writes them (training/model.py); the monitor, evaluation and closed-loop runs load them
here. The manifest records the pipeline settings the model was trained with; `load_model` refuses a
model whose settings differ from the monitor's (principle 1), naming the file and each mismatch.
Names resolve through propvent.core.config.model_path (one resolver, one default).
"""
from __future__ import annotations

import json
from pathlib import Path

import xgboost as xgb

from ..core import config
from .pipeline import PipelineSettings


def load_manifest(name_or_path=None) -> tuple[Path, dict]:
    """(path of the .ubj, its manifest); clear errors for a missing model or manifest."""
    given = None if name_or_path is None else Path(name_or_path)
    if given is not None and given.is_dir():
        raise ValueError(f"{given} is a folder, not a model: --model takes a model name (one of "
                         f"{', '.join(available_models()) or 'none found'} in {config.models_dir()}) or the path of a "
                         f".ubj file; to use the models in that folder, set PROPVENT_MODELS={given} and pass a name")
    path = config.model_path(name_or_path)
    if path.suffix != ".ubj":
        what = "exists but is" if path.exists() else "is"
        raise ValueError(f"{path} {what} not a model file: a model is an XGBoost .ubj file with its manifest .json "
                         f"beside it (e.g. {config.models_dir() / config.default_model_name()}.ubj); pass a name or a .ubj path")
    if not path.is_file():
        raise FileNotFoundError(f"model file {path} not found: train one with `propvent train`, pass a path to "
                                f"a .ubj file, or set PROPVENT_MODELS to the folder holding it")
    man_path = path.with_suffix(".json")
    if not man_path.is_file():
        raise FileNotFoundError(f"model manifest {man_path} not found next to {path}: a model needs its manifest; "
                                f"retrain with `propvent train`")
    try:
        manifest = json.loads(man_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{man_path}: not valid JSON ({e}); retrain with `propvent train`") from None
    if not isinstance(manifest, dict):
        raise ValueError(f"{man_path}: not a model manifest (expected a JSON object); retrain with `propvent train`")
    return path, manifest


def available_models() -> list[str]:
    """Names of the models in models_dir() (a .ubj with its manifest beside it)."""
    d = config.models_dir()
    return sorted(p.stem for p in d.glob("*.ubj") if p.with_suffix(".json").is_file()) if d.is_dir() else []


def check_pipeline(manifest: dict, settings: PipelineSettings, path) -> None:
    """Refuse a model trained with other pipeline settings, naming the file and each difference; and,
    where the pipeline carries a fitted forecaster, a model fitted on another one's forecasts."""
    diff = settings.mismatch(manifest.get("pipeline", {}))
    if diff:
        raise ValueError(f"model {path} was trained with other pipeline settings than configs/pipeline.toml: "
                         + "; ".join(diff) + ". Retrain it (`propvent train`) or restore the settings.")
    theirs = (manifest.get("pipeline") or {}).get("forecaster")
    if settings.forecaster is not None and theirs != settings.forecaster:    # data from one file: exact
        raise ValueError(f"model {path} was trained on another forecaster's h/R forecasts than the pipeline's "
                         f"(the states model and its trigger come from one training run: `python -m propvent.training.broad train`)")


def read_booster(path) -> xgb.Booster:
    """Load a .ubj; a corrupt file gives one line naming it (not XGBoost's C++ backtrace)."""
    booster = xgb.Booster()
    try:
        booster.load_model(str(path))
    except xgb.core.XGBoostError as e:
        first = next((ln.strip() for ln in str(e).splitlines() if ln.strip()), "unreadable")
        raise ValueError(f"model file {path} is not a valid XGBoost model ({first[:160]}); "
                         f"retrain it with `propvent train` or restore it from git") from None
    return booster


def settings_for(manifest: dict) -> PipelineSettings:
    """The monitor's own pipeline settings (configs/pipeline.toml) for the feature set (variant) a
    model says it was trained with; check_pipeline then compares them with the model's."""
    import dataclasses
    pipe = manifest.get("pipeline") or {}
    settings = PipelineSettings.from_config(variant=pipe.get("variant", "paper"))
    if settings.forecast:       # the forecaster's weights are fitted with the model and travel in its manifest
        if not pipe.get("forecaster"):
            raise ValueError(f"the model's manifest has the {settings.variant!r} features but no fitted forecaster: "
                             f"retrain it (`python -m propvent.training.broad train`)")
        settings = dataclasses.replace(settings, forecaster=pipe["forecaster"])
    return settings


def load_model(name_or_path=None, settings: PipelineSettings | None = None) -> tuple[xgb.Booster, dict, Path]:
    """Booster + manifest + path, after checking the manifest against the pipeline settings (by
    default the configured settings of the model's own variant)."""
    path, manifest = load_manifest(name_or_path)
    check_pipeline(manifest, settings or settings_for(manifest), path.with_suffix(".json"))
    return read_booster(path), manifest, path


def shipped_name(kind: str, variant: str) -> str:
    """The shipped model of a kind ("states", "horizon") and feature set (configs/training.toml [models])."""
    from ..core import config
    names = config.load("training.toml")["models"]
    key = f"{kind}_{variant}"
    if key not in names:
        raise ValueError(f"no shipped {kind} model for the {variant!r} features in configs/training.toml [models] "
                         f"({', '.join(names)})")
    return names[key]


def check_trigger(name_or_path, settings: PipelineSettings):
    """A horizon trigger model for a monitor whose pipeline has `settings`, checked but not yet built:
    (booster, threshold, manifest; chain/classifier.py builds its Classifier). Refuses a model of another kind or trained with other settings."""
    booster, manifest, path = load_model(name_or_path, settings)
    trig = manifest.get("trigger") or {}
    if manifest.get("model_kind") != "horizon" or "threshold" not in trig:
        raise ValueError(f"model {path} is not a horizon trigger (train one with `propvent train --kind horizon`)")
    return booster, float(trig["threshold"]), manifest
