"""Held-out sea states (issue 9): every model kind and feature set scored on sea states it never saw,
beside the past-truth oracle on the same folds, with the per-state and the episode-level scores.

Folds: the 16 (period, Hs) sea states of Table 1 in 8 folds of 2 (configs/training.toml [folds]); a
fold's conditions leave training at both winds and in both seas. In each fold:
- the 4-state model of each feature set (paper, drive, motion) is fitted on the other folds' rows and
  predicts the held-out rows; its warning is the paper's switching rule (predicted state 2 or 3);
- the horizon trigger of each feature set (drive, motion) is fitted on the other folds' rows; its
  threshold is chosen on an inner time-blocked validation of those rows (never on the held-out fold)
  for the false-alarm budget (configs/training.toml [horizon]);
- the oracle sees the past truth a simulation knows and a monitor never will (training/data.py
  ORACLE_FEATURES: h/R and its lags, the ventilated fraction, beta_T and its rate): the ceiling of
  what any classifier of the past could do.
Scores are pooled over the held-out rows of all folds, per sea, on rows at least `min_t` s into their
stream (the motion features' settling time, so every feature set is scored on the same rows).
"""
from __future__ import annotations

import time

import numpy as np

from . import data, episodes, metrics, model, targets

ORACLE = "oracle"


def sea_state_folds(conds, per_fold: int) -> dict[int, int]:
    """Condition number -> fold index: sea states (period, Hs) in Table 1 order, `per_fold` per fold."""
    states = sorted({(c.period, c.hs) for c in conds})
    fold_of_state = {s: i // per_fold for i, s in enumerate(states)}
    return {c.no: fold_of_state[(c.period, c.hs)] for c in conds}


def _fold_masks(rows: data.Rows, fold_of: dict):
    """(train, test) row masks per fold that holds rows here."""
    f = np.array([fold_of.get(int(c), -1) for c in rows.cond])
    return [(f != k, f == k) for k in sorted(set(fold_of.values())) if np.any(f == k) and np.any(f != k)]


def _pooled(rows: data.Rows, pred, warn, mask, row_dt) -> dict:
    out = {}
    for s_i, sea in enumerate(data.SEAS):
        m = mask & (rows.sea == s_i)
        if not m.any():
            continue
        y, p, w = rows.y[m], pred[m], warn[m]
        s = metrics.summary(y, p)
        out[sea] = {"n": s["n"], "balanced_accuracy": s["balanced_accuracy"], "accuracy": s["accuracy"],
                    "per_state_recall": s["per_state_recall"], "confusion": s["confusion"],
                    "episodes": episodes.score(y, p, w, rows.t[m], rows.group()[m], row_dt)}
    return out


def states_model(rows, X, hyper, cfg, folds, weights, seed, nthread, score_mask, row_dt) -> dict:
    pred = np.zeros(len(rows), np.int8)
    for train, test in folds:
        b = model.fit(X[train], rows.y[train], hyper, cfg, seed=seed, nthread=nthread, weights=weights)
        pred[test] = model.predict_state(b, X[test])
    return _pooled(rows, pred, np.isin(pred, (2, 3)), score_mask, row_dt)


def horizon_model(rows, X, hyper, cfg, folds, weights, seed, nthread, score_mask, row_dt) -> dict:
    from .tune import horizon_labels
    H = float(cfg["horizon"]["seconds"])
    y = horizon_labels(rows, H)
    prob = np.zeros(len(rows))
    warn = np.zeros(len(rows), bool)
    thresholds = []
    for train, test in folds:
        inner = rows.take(train)
        tr, va = data.time_block_split(inner, cfg["splits"]["val_fraction"])
        Xi, yi = X[train], y[train]
        b = model.fit(Xi[tr], yi[tr], hyper, cfg, seed=seed, nthread=nthread, weights=weights, n_classes=2)
        val = inner.take(va)
        pv = model.predict_proba(b, Xi[va])[:, 1]
        hz = cfg["horizon"]
        thr = episodes.threshold_for_false_alarm_rate(val.y, pv, val.t, val.group(), targets.calm_false_alarm_budget(), row_dt,
                                                      np.round(np.arange(hz["threshold_step"], 1.0, hz["threshold_step"]), 4))
        thresholds.append(thr["threshold"])
        b = model.fit(X[train], y[train], hyper, cfg, seed=seed, nthread=nthread, weights=weights, n_classes=2)
        prob[test] = model.predict_proba(b, X[test])[:, 1]
        warn[test] = prob[test] >= thr["threshold"]
    # the trigger's own "prediction" for the per-state columns: 3 while warned, else 1 (recalls of 2/4 are not its job)
    out = _pooled(rows, np.where(warn, 3, 1).astype(np.int8), warn, score_mask, row_dt)
    out["thresholds_per_fold"] = thresholds
    return out


def evaluate(seas, cfg, data_root, hyper: dict, weights: str, seed: int, nthread: int, variants=("paper", "drive", "motion"),
             horizon_variants=("drive", "motion"), progress=print) -> dict:
    """Every feature set, both kinds and the oracle on the held-out sea-state folds (module docstring)."""
    from ..core import conditions
    from ..chain.pipeline import PipelineSettings
    t0 = time.perf_counter()
    fold_of = sea_state_folds(conditions.table(), int(cfg["folds"]["sea_states_per_fold"]))
    row_dt = 1.0 / cfg["rows"]["train_rate"]
    min_t = max(float(cfg["rows"]["warmup"]),
                max(float((PipelineSettings.from_config(variant=v).heave or {}).get("settle", 0.0)) for v in variants))
    res = {"folds": {str(c): f for c, f in fold_of.items()}, "scored_from_s": min_t, "hyperparameters": hyper,
           "class_weighting": weights, "seed": seed, "models": {}}
    drive_rows = None
    for v in dict.fromkeys(list(variants) + list(horizon_variants)):
        settings = PipelineSettings.from_config(variant=v)
        rows, _ = data.load_rows(seas, settings=settings, cfg=cfg, data_root=data_root)
        folds = _fold_masks(rows, fold_of)
        mask = rows.t >= min_t
        if v in variants:
            progress(f"held-out sea states: 4-state model, {v} features")
            res["models"][f"states/{v}"] = states_model(rows, rows.X, hyper, cfg, folds, weights, seed, nthread, mask, row_dt)
        if v in horizon_variants:
            progress(f"held-out sea states: horizon trigger, {v} features")
            res["models"][f"horizon/{v}"] = horizon_model(rows, rows.X, hyper, cfg, folds, weights, seed, nthread, mask,
                                                          row_dt)
        if v == "drive":
            drive_rows, drive_folds, drive_mask = rows, folds, mask
    if drive_rows is not None:
        progress("held-out sea states: past-truth oracle")
        Xo = drive_rows.oracle_X
        res["models"][f"states/{ORACLE}"] = states_model(drive_rows, Xo, hyper, cfg, drive_folds, weights, seed, nthread,
                                                         drive_mask, row_dt)
        res["models"][f"horizon/{ORACLE}"] = horizon_model(drive_rows, Xo, hyper, cfg, drive_folds, weights, seed, nthread,
                                                           drive_mask, row_dt)
    res["wall_s"] = round(time.perf_counter() - t0, 1)
    return res
