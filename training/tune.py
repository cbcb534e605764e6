"""`propvent tune` and `propvent train`: hyperparameter search and the models that ship.

tune: first the class weighting is chosen on the validation split (configs/training.toml [classes]:
each candidate fitted with XGBoost's default hyperparameters, the best validation balanced accuracy
wins), then every optimiser (POA, PSO, GA, TPE, random) x every seed spends the same fit budget on
the validation fitness of a split *inside* the training conditions, with that weighting.
Verification conditions are never seen by any optimiser. Each run's best configuration is then
refitted on all training rows and scored once on the verification conditions, for the comparison
table only (reports/tuning.json); nothing is selected on it.

train: fits one model and writes <name>.ubj + <name>.json. Kinds: "states" (the paper's four
ventilation states) and "horizon" (the trigger "full ventilation within H s", a two-class model
whose probability threshold is chosen on validation for a false-alarm budget, configs/training.toml
[horizon]). `--from-tuning` picks a tuning run by *validation* fitness only, with the rule in
configs/training.toml [default_model] selection, and takes the tuning's class weighting.
"""
from __future__ import annotations

import json
import multiprocessing
import os
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from ..core import config
from ..chain.pipeline import PipelineSettings
from . import data, episodes, metrics, model, targets
from .optimizers import NAMES
from .search import minimize
from .search_space import Space

REPORTS = Path("reports")   # outputs go to the current directory
XGB_DEFAULTS = {"max_depth": 6, "min_child_weight": 1.0, "n_estimators": 100, "alpha": 0.0, "lambda": 1.0,
                "gamma": 0.0, "subsample": 1.0, "colsample_bytree": 1.0}  # XGBoost's own defaults (100 rounds as in sklearn's API)
KINDS = ("states", "horizon")


def settings_for(variant: str | None) -> PipelineSettings:
    return PipelineSettings.from_config(variant=variant)


def prepare(seas, split: str, cfg=None, data_root=None, variant=None):
    """Rows, the verification conditions, and the training/validation masks of the tuning split."""
    cfg = cfg or data.training_config()
    rows, info = data.load_rows(seas, settings=settings_for(variant), cfg=cfg, data_root=data_root)
    verif = data.held_out_conditions(info, cfg)
    train_rows = rows.take(~np.isin(rows.cond, verif))
    if split == "random":
        tr, va = data.random_split(len(train_rows), cfg["splits"]["random_test_fraction"], cfg["splits"]["split_seed"])
    elif split == "time":
        tr, va = data.time_block_split(train_rows, cfg["splits"]["val_fraction"])
    else:
        raise ValueError(f"split must be 'time' or 'random', not {split!r}")
    return rows, train_rows, tr, va, verif, info


def choose_weighting(train_rows, tr, va, cfg, nthread, seed=0) -> dict:
    """The class weighting of configs/training.toml [classes] candidates with the best validation
    balanced accuracy, each fitted with XGBoost's defaults (before any tuning)."""
    scores = {}
    for kind in cfg["classes"]["candidates"]:
        b = model.fit(train_rows.X[tr], train_rows.y[tr], XGB_DEFAULTS, cfg, seed=seed, nthread=nthread, weights=kind)
        scores[kind] = metrics.balanced_accuracy(train_rows.y[va], model.predict_state(b, train_rows.X[va]))
    best = max(scores, key=lambda k: (scores[k], -cfg["classes"]["candidates"].index(k)))
    return {"chosen": best, "validation_balanced_accuracy": scores, "rule": "best validation balanced accuracy, "
            "XGBoost defaults, before tuning (configs/training.toml [classes])"}


def _die_with_parent():
    """Worker initializer: on Linux, end this worker when the tuning process dies (kill, Ctrl-C), so
    no orphan keeps writing trials into the study."""
    try:
        import ctypes
        import signal
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _run_one(job):
    """One optimiser run (a worker process): returns its record for reports/tuning.json."""
    name, seed, seas, split, fit_kind, budget, storage, nthread, data_root, variant, weights = job
    cfg = data.training_config()
    rows, train_rows, tr, va, verif, info = prepare(seas, split, cfg, data_root, variant)
    Xtr, ytr, Xva, yva = train_rows.X[tr], train_rows.y[tr], train_rows.X[va], train_rows.y[va]

    def objective(params):
        b = model.fit(Xtr, ytr, params, cfg, seed=seed, nthread=nthread, weights=weights)
        return metrics.fitness(yva, model.predict_state(b, Xva), fit_kind)

    from . import study as store
    study = store.open_study(store.study_name(name, seed), storage, fitness=fit_kind)
    t0 = time.perf_counter()
    res = minimize(objective, Space.from_config(), name, budget, seed, study=study)
    wall = time.perf_counter() - t0
    # refit the winner on all training rows and score it once on the verification conditions
    b = model.fit(train_rows.X, train_rows.y, res.best_params, cfg, seed=seed, nthread=nthread, weights=weights)
    ver = rows.take(np.isin(rows.cond, verif))
    ver_metrics = metrics.summary(ver.y, model.predict_state(b, ver.X))
    curve = np.minimum.accumulate([v for _, v in res.history]).tolist() if res.history else []
    return {"optimizer": name, "seed": seed, "budget": budget, "fits": res.n_fits, "replayed": res.n_replayed,
            "best_params": res.best_params, "best_validation": res.best_value, "curve": curve,
            "verification": ver_metrics, "wall_s": round(wall, 1), "study": store.study_name(name, seed)}


def baseline_record(seas, split, fit_kind, seed, nthread, data_root=None, variant=None, weights="none"):
    """XGBoost with default hyperparameters, scored like a tuning run (validation and verification)."""
    cfg = data.training_config()
    rows, train_rows, tr, va, verif, _ = prepare(seas, split, cfg, data_root, variant)
    b = model.fit(train_rows.X[tr], train_rows.y[tr], XGB_DEFAULTS, cfg, seed=seed, nthread=nthread, weights=weights)
    val = metrics.fitness(train_rows.y[va], model.predict_state(b, train_rows.X[va]), fit_kind)
    b = model.fit(train_rows.X, train_rows.y, XGB_DEFAULTS, cfg, seed=seed, nthread=nthread, weights=weights)
    ver = rows.take(np.isin(rows.cond, verif))
    return {"optimizer": "xgboost-default", "seed": seed, "best_params": XGB_DEFAULTS, "best_validation": val,
            "verification": metrics.summary(ver.y, model.predict_state(b, ver.X))}


def tune_main(a):
    cfg_t = config.load("tuning.toml")
    cfg = data.training_config()
    seas = tuple(a.seas.split(","))
    optimizers = a.optimizers.split(",")
    for o in optimizers:
        if o not in NAMES:
            raise ValueError(f"unknown optimiser {o!r}; choose from {', '.join(NAMES)}")
    seeds = [int(s) for s in a.seeds.split(",")] if a.seeds else cfg_t["budget"]["seeds"]
    budget = a.budget or cfg_t["budget"]["fits_per_run"]
    jobs = max(1, min(a.jobs, os.cpu_count() or 1))
    nthread = max(1, (os.cpu_count() or 1) // jobs)  # workers x threads <= cores
    variant = settings_for(a.variant).variant
    # make the rows cache once, before workers race to build it
    _, train_rows, tr, va, verif, _ = prepare(seas, a.split, cfg, a.data, variant)
    weighting = choose_weighting(train_rows, tr, va, cfg, os.cpu_count() or 1)
    weights = weighting["chosen"]
    print(f"tune: variant {variant}, class weighting {weights} (validation balanced accuracy "
          + ", ".join(f"{k} {v:.4f}" for k, v in weighting["validation_balanced_accuracy"].items()) + "); "
          f"{len(optimizers)} optimisers x {len(seeds)} seeds x {budget} fits; {tr.sum()} training / "
          f"{va.sum()} validation rows ({a.split} split); verification conditions {verif} never seen; "
          f"{jobs} workers x {nthread} threads", flush=True)
    work = [(o, s, seas, a.split, a.fitness, budget, a.storage, nthread, a.data, variant, weights)
            for s in seeds for o in optimizers]
    t0 = time.perf_counter()
    path = Path(a.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    yva = train_rows.y[va]
    out = {"seas": seas, "variant": variant, "split": a.split, "fitness": a.fitness, "budget": budget, "seeds": seeds,
           "class_weighting": weighting, "verification_conditions": verif, "validation_rows": int(va.sum()),
           "validation_class_rows": {str(k): int(np.sum(yva == k)) for k in metrics.STATES},
           "jobs": jobs, "nthread": nthread, "complete": False,
           "runs": [baseline_record(seas, a.split, a.fitness, s, nthread, a.data, variant, weights) for s in seeds]}

    def save():  # after every run, so a partial result is readable and a killed run resumes from its studies
        out["wall_s"] = round(time.perf_counter() - t0, 1)
        path.write_text(json.dumps(out, indent=1))
    from tqdm import tqdm
    # spawn, not fork: a forked child of a process whose OpenMP (XGBoost) threads already ran deadlocks
    with ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn"),
                             initializer=_die_with_parent) as ex:
        for rec in tqdm(ex.map(_run_one, work), total=len(work), desc="tuning runs", unit="run", mininterval=5.0):
            out["runs"].append(rec)
            save()
            tqdm.write(f"  {rec['optimizer']:>6} seed {rec['seed']}: validation {rec['best_validation']:.4f}, "
                       f"verification balanced accuracy {rec['verification']['balanced_accuracy']:.4f} "
                       f"({rec['wall_s']:.0f} s)")
    out["complete"] = True
    save()
    print(f"wrote {path} ({out['wall_s']:.0f} s)")
    return 0


def model_cost(params) -> int:
    """Node visits per class per sample: trees per class x depth (what one prediction costs)."""
    return int(params["n_estimators"]) * int(params["max_depth"])


def fitness_standard_error(res: dict, best: float) -> float:
    """Standard error of a validation fitness near `best`: binomial for the error; for 1 - balanced
    accuracy, sqrt(sum_k r (1 - r) / n_k) / K with every class recall r = 1 - best and n_k the
    validation rows of class k (rows 0.1 s apart are correlated, so both understate it)."""
    kind = res.get("fitness", "error")
    if kind == "error":
        n = res.get("validation_rows")
        if not n:
            raise ValueError("the tuning file does not record validation_rows: re-run `propvent tune`")
        return float(np.sqrt(best * (1.0 - best) / n))
    counts = [c for c in (res.get("validation_class_rows") or {}).values() if c]
    if not counts:
        raise ValueError("the tuning file does not record validation_class_rows: re-run `propvent tune`")
    r = 1.0 - best
    return float(np.sqrt(sum(r * (1.0 - r) / n for n in counts)) / len(counts))


def best_from_tuning(path, selection: str | None = None) -> dict:
    """The tuning run that ships, chosen on validation fitness only (never the verification score).

    selection (configs/training.toml [default_model]): "best" = lowest validation fitness;
    "one_se_cheapest" = the cheapest run (`model_cost`) within one standard error
    (fitness_standard_error) of the lowest. Returns the run's record with "selection" added (rule,
    threshold, standard error) and the tuning's class weighting and variant.
    """
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"{p} not found: run `propvent tune` first, or give `propvent train` --params JSON "
                                f"(XGBoost's defaults without either)")
    res = json.loads(p.read_text())
    runs = [r for r in res["runs"] if r["optimizer"] != "xgboost-default"]
    if not runs:
        raise ValueError(f"{p} holds no tuning runs")
    selection = selection or data.training_config()["default_model"]["selection"]
    best = min(runs, key=lambda r: r["best_validation"])
    extra = {"class_weighting": (res.get("class_weighting") or {}).get("chosen", "none"), "variant": res.get("variant")}
    if selection == "best":
        return {**best, **extra, "selection": {"rule": "best"}}
    if selection != "one_se_cheapest":
        raise ValueError(f"configs/training.toml [default_model] selection must be 'best' or 'one_se_cheapest', "
                         f"not {selection!r}")
    e = best["best_validation"]
    se = fitness_standard_error(res, e)
    ok = [r for r in runs if r["best_validation"] <= e + se]
    pick = min(ok, key=lambda r: (model_cost(r["best_params"]), r["best_validation"]))
    return {**pick, **extra, "selection": {"rule": "one_se_cheapest", "lowest_validation": e, "standard_error": se,
                                           "threshold": e + se, "candidates": len(ok),
                                           "cost": model_cost(pick["best_params"]),
                                           "cost_of_lowest": model_cost(best["best_params"])}}


def horizon_labels(rows: data.Rows, horizon: float) -> np.ndarray:
    """Labels of the trigger: 2 if full ventilation is present or begins within `horizon` s, else 1."""
    return np.where(rows.full_within(horizon), 2, 1).astype(np.int8)


def trigger_threshold(b, rows: data.Rows, cfg: dict) -> dict:
    """The horizon trigger's threshold, chosen on these (validation) rows for the false-alarm budget."""
    p = model.predict_proba(b, rows.X)[:, 1]
    hz = cfg["horizon"]
    return episodes.threshold_for_false_alarm_rate(rows.y, p, rows.t, rows.group(), targets.calm_false_alarm_budget(),
                                                   1.0 / cfg["rows"]["train_rate"],
                                                   np.round(np.arange(hz["threshold_step"], 1.0, hz["threshold_step"]), 4))


def default_model_target(name: str) -> Path:
    """Where `propvent train` writes without --out: $PROPVENT_MODELS/<name>.ubj if set, else the run folder
    runs/train/<name>.ubj; the shipped models/ only when asked (`make reports` passes --out models/...)."""
    return config.models_dir() / f"{name}.ubj" if os.environ.get(config.MODELS_ENV) else Path("runs/train") / f"{name}.ubj"


def train_main(a):
    cfg = data.training_config()
    seas = tuple(a.seas.split(","))
    sel, weights, variant = None, a.weights, a.variant
    if a.params:
        hyper, source = json.loads(a.params), "--params"
    elif a.from_tuning:
        best = best_from_tuning(a.from_tuning)
        sel = best["selection"]
        why = ("lowest validation fitness" if sel["rule"] == "best" else
               f"cheapest of {sel['candidates']} runs within one standard error ({sel['standard_error']:.5f}) of the "
               f"lowest validation fitness {sel['lowest_validation']:.5f}: {sel['cost']} vs {sel['cost_of_lowest']} "
               f"node visits per class")
        hyper, source = best["best_params"], f"{a.from_tuning}: {best['optimizer']} seed {best['seed']} ({why})"
        weights = weights or best["class_weighting"]
        variant = variant or best["variant"]
    else:
        hyper, source = dict(XGB_DEFAULTS), "XGBoost defaults"
    settings = settings_for(variant)
    weights = weights or cfg["classes"]["default"]
    rows, train_rows, tr, va, verif, info = prepare(seas, "time", cfg, a.data, settings.variant)
    horizon = float(cfg["horizon"]["seconds"]) if a.kind == "horizon" else None
    y = horizon_labels(train_rows, horizon) if horizon is not None else train_rows.y
    n_classes = 2 if horizon is not None else 4
    # validation score of this configuration (time-blocked), then the shipped fit on all training rows
    b_val = model.fit(train_rows.X[tr], y[tr], hyper, cfg, seed=a.seed, weights=weights, n_classes=n_classes)
    val_rows = train_rows.take(va)
    if horizon is None:
        val = metrics.summary(val_rows.y, model.predict_state(b_val, val_rows.X))
        trigger = None
        shown = f"time-blocked validation balanced accuracy {val['balanced_accuracy']:.4f}"
    else:
        trigger = {"horizon_s": horizon, **trigger_threshold(b_val, val_rows, cfg),
                   "false_alarms_per_min_limit": targets.calm_false_alarm_budget(),
                   "chosen_on": "time-blocked validation rows of the training conditions"}
        val = episodes.score(val_rows.y, val_rows.y, model.predict_proba(b_val, val_rows.X)[:, 1] >= trigger["threshold"],
                             val_rows.t, val_rows.group(), 1.0 / cfg["rows"]["train_rate"])
        fa = trigger["false_alarms_per_min"]
        shown = (f"threshold {trigger['threshold']:g} (validation: "
                 + ("n/a" if fa is None else f"{fa:.3f}") + f" false alarms/min, warned >= 0.5 s "
                 + ("n/a" if trigger["warned_0_5s"] is None else f"{trigger['warned_0_5s']:.2f}") + ")"
                 + (f"; {trigger['note']}: the highest candidate is used" if "note" in trigger else ""))
    booster = model.fit(train_rows.X, y, hyper, cfg, seed=a.seed, weights=weights, n_classes=n_classes)
    plant = config.plant_params()
    name = a.name or cfg["models"][f"{a.kind}_{settings.variant}"]
    manifest = {
        "kind": "propvent-model", "name": name, "model_kind": a.kind, "pipeline": settings.as_dict(),
        "feature_names": list(settings.feature_names), "inputs": list(settings.inputs),
        "classes": ({"0": 1, "1": 2, "2": 3, "3": 4} if horizon is None else
                    {"0": "no full ventilation within H", "1": "full ventilation within H"}),
        "trigger": trigger, "class_weighting": weights,
        "label_thresholds": plant["ventilation"], "plant_config_hash": config.digest(plant),
        "datasets": info["datasets"], "seas": seas, "verification_conditions_excluded": verif,
        "training_rows": int(len(train_rows)), "hyperparameters": hyper, "hyperparameter_source": source,
        "hyperparameter_selection": sel,
        "xgboost": cfg["xgboost"], "seed": a.seed, "metrics": {"time_block_validation": val},
    }
    path = model.save_model(booster, a.out or default_model_target(name), manifest)
    print(f"wrote {path} and {path.with_suffix('.json').name}: {a.kind} model, variant {settings.variant}, "
          f"{len(train_rows)} rows from {seas}, class weighting {weights}, hyperparameters from {source}; {shown}; "
          f"use it with --model {path}")
    return 0
