"""Train on the seas users meet (issue 19): sea states drawn continuously over and beyond Table 1's
range, regular and irregular, many seeds, both drive modes, calm seas included; judged on held-out sea
states drawn apart from them, from the first sample of every stream.

Three draws of one distribution (configs/training.toml [broad]), each with its own seed, never mixed:
- train: the models are fitted on it;
- validation: every choice (class weighting, the trigger's horizon and threshold, the operating point)
  is made on it;
- test: reported only (docs/results.md), never used for a choice.
The 32 Table 1 conditions stay the paper's tables (training/evaluate.py); they are not in these draws.

Rows start at the pipeline's warm-up (PipelineSettings.warmup_seconds), as the monitor decides; the
warm-up itself is scored as "no decision" (training/episodes.py, `operational`).

  python -m propvent.training.broad data  --root data/broad [--jobs 2]   # simulate the three draws (Parquet)
  python -m propvent.training.broad train --root data/broad --models DIR  # states model + P(full within tau) trigger
  python -m propvent.training.broad report --root data/broad --out DIR    # held-out scores, trade-off curve
  python -m propvent.training.broad learning --root data/broad --out DIR  # the trigger refitted on 25/50/100 % of train
  python -m propvent.training.broad conditions --splits test               # a split's sea states as a --conditions spec
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from ..core import config
from ..core.conditions import Condition

SPLITS = ("train", "validation", "test")


def broad_config() -> dict:
    return config.load("training.toml")["broad"]


def draw_sea_states(split: str, cfg: dict | None = None) -> list[Condition]:
    """The sea states of one split: wind, period and Hs uniform over configs/training.toml [broad]
    ranges, numbered <split base> + i so rows of different draws never share a stream id."""
    cfg = cfg or broad_config()
    n = int(cfg[f"{split}_sea_states"])
    rng = np.random.default_rng(int(cfg["seeds"][split]))
    lo, hi = np.array([cfg["wind"][0], cfg["period"][0], cfg["hs"][0]]), np.array([cfg["wind"][1], cfg["period"][1], cfg["hs"][1]])
    base = int(cfg["numbers"][split])
    out = []
    for i in range(n):
        w, T, H = (lo + (hi - lo) * rng.random(3)).round(2)
        out.append(Condition(no=base + i, wind=float(w), period=float(T), hs=float(H), application="broad " + split))
    return out


def generate(root: Path, jobs: int = 2, splits=SPLITS, cfg: dict | None = None) -> dict:
    """Simulate every split's sea states in both seas (propvent.plant_sim.dataset.write_dataset), with the
    dataset's switching schedule (both drive modes); returns {split: {sea: manifest}}."""
    from ..plant_sim.dataset import write_dataset
    cfg = cfg or broad_config()
    params = config.plant_params()
    out = {}
    for split in splits:
        conds = draw_sea_states(split, cfg)
        out[split] = {}
        for sea in ("regular", "irregular"):
            out[split][sea] = write_dataset(root / split / sea, params, conds, float(cfg["duration"][sea]),
                                            sea=sea, seed=int(cfg["seeds"][split]), jobs=jobs, progress=False)
    return out


def load_split(root: Path, split: str, settings):
    """Rows of one split (both seas), from the pipeline's warm-up on, at the training row rate;
    cached next to the data (propvent.training.data.load_rows)."""
    from . import data
    tcfg = data.training_config()
    tcfg = {**tcfg, "data": {**tcfg["data"], "root": str(root / split)},
            "rows": {**tcfg["rows"], "warmup": settings.warmup_seconds}}
    rows, info = data.load_rows(("regular", "irregular"), settings, tcfg)
    return rows, info


# --- the h/R forecaster ---------------------------------------------------------------------------

def forecast_design(root: Path, split: str, settings, row_rate: float = 5.0):
    """The forecaster's inputs (chain/features.py forecast_inputs) at rows from the warm-up on, and the
    true h/R at each horizon ahead of them (rows whose horizon runs past the stream's end are dropped);
    plus the true h/R now (persistence). Replayed through the one pipeline, stream by stream: its signals,
    then the forecaster stage's own `inputs_block` (its lags), with no weights."""
    from ..chain.features import Forecast, forecast_lag_sets
    from ..chain.pipeline import FeaturePipeline
    from ..plant_sim.dataset import read_condition
    from .data import dataset_manifest, stream_mru
    fc, rate = settings.forecast, settings.sample_rate
    lag_sets = forecast_lag_sets(fc)
    names = [s for sig, _ in lag_sets for s in sig]          # the forecaster's signals now
    step = max(1, int(round(rate / row_rate)))
    ahead = [int(round(h * rate)) for h in fc["horizons"]]
    X, Y, P = [], [], []
    for sea in ("regular", "irregular"):
        d = root / split / sea
        for c in dataset_manifest(d, sea)["conditions"]:
            cols = read_condition(d / c["file"])
            i_abc = np.column_stack([cols["i_a"], cols["i_b"], cols["i_c"]])
            F = FeaturePipeline(settings).update_block(i_abc, cols["speed_rpm"], cols["mode"], extra=names,
                                                       mru=stream_mru(cols, settings))
            h = np.asarray(cols["h_over_R"], float)
            keep = np.arange(int(np.ceil(settings.warmup_seconds * rate)), len(h) - max(ahead), step)
            now = F[:, len(settings.feature_names):]
            design = Forecast(1, lag_sets, fc["horizons"], None, rate).inputs_block(np.zeros(1, np.int64),
                                                                                     *[c[None, :] for c in now.T])
            X.append(np.column_stack([col[0, keep] for col in design]))
            Y.append(np.column_stack([h[keep + a] for a in ahead]))
            P.append(h[keep])
    return np.concatenate(X), np.concatenate(Y), np.concatenate(P)


def fit_ridge(X, Y, ridge: float) -> dict:
    """Ridge regression of each column of Y on X, on standardised inputs (penalty `ridge` times the mean
    diagonal of X^T X), returned on the raw scale: y ~ bias + weights . x."""
    mu, sd = X.mean(axis=0), X.std(axis=0)
    sd = np.where(sd > 0, sd, 1.0)
    Z = (X - mu) / sd
    A = Z.T @ Z
    A += ridge * np.trace(A) / len(A) * np.eye(len(A))
    ym = Y.mean(axis=0)
    W = np.linalg.solve(A, Z.T @ (Y - ym))           # (inputs, horizons)
    Wr = (W / sd[:, None]).T                          # (horizons, inputs), raw scale
    return {"weights": Wr.tolist(), "bias": (ym - Wr @ mu).tolist()}


def r2(y, f) -> float:
    """Coefficient of determination of forecast f for truth y."""
    y, f = np.asarray(y, float), np.asarray(f, float)
    return float(1.0 - np.sum((y - f) ** 2) / np.sum((y - y.mean()) ** 2))


def forecast_skill(fitted: dict, X, Y, P, horizons) -> list[dict]:
    """R^2 per horizon of the forecaster and of persistence (the true h/R now as the forecast)."""
    W, b = np.asarray(fitted["weights"]), np.asarray(fitted["bias"])
    F = X @ W.T + b
    return [{"horizon_s": float(h), "r2": r2(Y[:, i], F[:, i]), "persistence_r2": r2(Y[:, i], P)}
            for i, h in enumerate(horizons)]


def fit_forecaster(root: Path, settings) -> tuple:
    """Settings with the forecaster fitted on the train split, and its skill on the validation split."""
    import dataclasses
    X, Y, _ = forecast_design(root, "train", settings)
    fitted = fit_ridge(X, Y, settings.forecast["ridge"])
    Xv, Yv, Pv = forecast_design(root, "validation", settings)
    skill = forecast_skill(fitted, Xv, Yv, Pv, settings.forecast["horizons"])
    fitted["fitted_on"] = f"{len(X)} rows of the broad train split (training/broad.py)"
    return dataclasses.replace(settings, forecaster=fitted), skill


# --- choices on validation ---------------------------------------------------------------------

def operating_config() -> dict:
    return config.load("strategy.toml")["operating_point"]


def threshold_candidates(op: dict) -> np.ndarray:
    """The trigger's candidate thresholds: step, 2 step, ... below 1 (configs/strategy.toml [operating_point])."""
    return np.round(np.arange(op["threshold_step"], 1.0, op["threshold_step"]), 4)


def warned_under_budget(y, p, t, group, budget: float, candidates) -> dict:
    """Of the thresholds whose warnings (p >= thr) raise at most `budget` false alarms per minute of
    clean water on these rows, the one warning most full events >= 0.5 s ahead (ties: the higher
    threshold); with its scores. None meets the budget: the highest candidate, marked."""
    from . import episodes
    best = None
    for thr in sorted(candidates):
        s = episodes.score(y, y, p >= thr, t, group)
        fa = s["false_alarms_per_min"]
        if fa is None or fa > budget:
            continue
        key = (s["warned_0_5s"] or 0.0, thr)
        if best is None or key >= best[0]:
            best = (key, thr, s)
    if best is None:
        thr = float(max(candidates))
        s = episodes.score(y, y, p >= thr, t, group)
        return {"threshold": thr, "met_budget": False, **_brief(s)}
    return {"threshold": float(best[1]), "met_budget": True, **_brief(best[2])}


def _brief(s: dict) -> dict:
    return {k: s[k] for k in ("full_events", "warned_0_5s", "warned_1s", "false_alarms_per_min", "clean_minutes")}


def tradeoff_point(s: dict) -> dict:
    """One point of the trade-off curve from a warning's episode scores (training/episodes.score): open
    loop, every warning run is a switch, one without full ventilation an ineffective one (a false alarm);
    an event unwarned at its onset is missed; lead time of the warned events."""
    n = s["full_events"]
    return {**_brief(s), "missed": (n - s["warned"]) / n if n else None,
            "ineffective_per_full_event": s["false_alarms"] / n if n else None,
            "false_alarms": s["false_alarms"], "median_lead_warned_s": s["median_lead_warned_s"]}


def tradeoff_curve(y, p, t, group, thresholds) -> list[dict]:
    """The trigger's warning (p >= threshold) scored at each threshold: `tradeoff_point`s."""
    from . import episodes
    return [{"threshold": float(thr), **tradeoff_point(episodes.score(y, y, p >= thr, t, group))} for thr in thresholds]


def trigger_fit(rows_tr, tau: float, cfg, hyper, nthread):
    """The two-class model P(full ventilation within tau), fitted on these (train) rows."""
    from . import model
    lab = np.where(rows_tr.full_within(float(tau)), 2, 1)
    return model.fit(rows_tr.X, lab, hyper, cfg, seed=0, nthread=nthread, weights="none", n_classes=2)


def states_choice(rows_tr, rows_va, cfg, hyper_candidates, weightings, nthread):
    """The states model's hyperparameters and class weighting, chosen on validation: the highest mean
    recall of states 2-4 among candidates whose state-1 recall is at least `min_recall_1` (a false
    state 2/3 in clean water is what costs a switch); none: the highest state-1 recall."""
    from . import metrics, model
    op = operating_config()
    tried = []
    for hi, hyper in enumerate(hyper_candidates):
        for w in weightings:
            b = model.fit(rows_tr.X, rows_tr.y, hyper, cfg, seed=0, nthread=nthread, weights=w)
            rec = metrics.per_state_recall(rows_va.y, model.predict_state(b, rows_va.X))
            r24 = [rec[k] for k in ("2", "3", "4") if rec[k] is not None]
            tried.append({"hyper": hi, "weighting": w, "recall": rec, "mean_recall_2_4": float(np.mean(r24)),
                          "booster": b})
            print(f"  states candidate {hi} {w:8s}: recall {rec}", flush=True)
    ok = [c for c in tried if (c["recall"]["1"] or 0) >= op["min_recall_1"]]
    best = max(ok, key=lambda c: c["mean_recall_2_4"]) if ok else max(tried, key=lambda c: c["recall"]["1"] or 0)
    return best, [{k: v for k, v in c.items() if k != "booster"} for c in tried]


def trigger_choice(rows_tr, rows_va, cfg, hyper, nthread):
    """P(full ventilation within tau): one two-class model per candidate tau; tau and threshold chosen
    on validation for the operating point (configs/strategy.toml [operating_point]): the most full
    events warned >= 0.5 s ahead at <= `false_alarms_per_min` false alarms per minute of clean water."""
    from . import model
    op = operating_config()
    cands = threshold_candidates(op)
    out = []
    for tau in op["taus"]:
        b = trigger_fit(rows_tr, tau, cfg, hyper, nthread)
        p = model.predict_proba(b, rows_va.X)[:, 1]
        pick = warned_under_budget(rows_va.y, p, rows_va.t, rows_va.group(), float(op["false_alarms_per_min"]), cands)
        curve = tradeoff_curve(rows_va.y, p, rows_va.t, rows_va.group(), cands[::5])
        print(f"  trigger tau {tau:g} s: {pick}", flush=True)
        out.append({"tau": float(tau), "choice": pick, "curve": curve, "booster": b})
    met = [c for c in out if c["choice"]["met_budget"]]
    best = max(met or out, key=lambda c: (c["choice"]["warned_0_5s"] or 0.0, -c["tau"]))
    return best, [{k: v for k, v in c.items() if k != "booster"} for c in out]


def train(root: Path, variant: str, names: dict, nthread: int = 2) -> dict:
    """Fit the states model and the trigger of one feature set on the train split, choose on the
    validation split, save both with manifests (models/<name>)."""
    import xgboost as xgb
    from ..core.constants import STATE_NAMES
    from ..chain.pipeline import PipelineSettings
    from . import data, model
    settings = PipelineSettings.from_config(variant=variant)
    cfg = data.training_config()
    bcfg = broad_config()
    t0 = time.perf_counter()
    skill = None
    if settings.forecast:
        settings, skill = fit_forecaster(root, settings)
        print(f"{variant}: forecaster R^2 on validation {json.dumps(skill)} ({time.perf_counter() - t0:.0f} s)", flush=True)
    tr, info_tr = load_split(root, "train", settings)
    va, info_va = load_split(root, "validation", settings)
    print(f"{variant}: {len(tr)} training rows, {len(va)} validation rows ({time.perf_counter() - t0:.0f} s)", flush=True)
    hypers = [dict(h) for h in bcfg["hyperparameter_candidates"]]
    best, tried = states_choice(tr, va, cfg, hypers, bcfg["class_weightings"], nthread)
    trig, trig_tried = trigger_choice(tr, va, cfg, hypers[best["hyper"]], nthread)
    common = {"kind": "propvent-model", "pipeline": settings.as_dict(), "feature_names": list(settings.feature_names),
              "inputs": list(settings.inputs), "label_thresholds": config.plant_params()["ventilation"],
              "plant_config_hash": config.digest(config.plant_params()), "seed": 0,
              "training": {"distribution": "broad (configs/training.toml [broad], training/broad.py)",
                           "train_rows": len(tr), "validation_rows": len(va),
                           "train_sea_states": int(bcfg["train_sea_states"]), "datasets": info_tr["datasets"],
                           "validation_datasets": info_va["datasets"], "rows_from": "the pipeline's warm-up",
                           "forecaster_validation_r2": skill},
              "hyperparameters": hypers[best["hyper"]], "xgboost": xgb.__version__}
    smodel = model.save_model(best["booster"], names["states"], {
        **common, "name": Path(names["states"]).stem, "model_kind": "states", "class_weighting": best["weighting"],
        "classes": {str(k): STATE_NAMES[k] for k in (1, 2, 3, 4)},
        "selection": {"rule": "highest mean recall of states 2-4 with state-1 recall >= min_recall_1, on validation",
                      "candidates": tried}})
    op = operating_config()
    tmodel = model.save_model(trig["booster"], names["trigger"], {
        **common, "name": Path(names["trigger"]).stem, "model_kind": "horizon", "class_weighting": "none",
        "classes": {"0": "no full ventilation within tau", "1": "full ventilation within tau"},
        "trigger": {"horizon_s": trig["tau"], "threshold": trig["choice"]["threshold"],
                    "false_alarms_per_min_limit": float(op["false_alarms_per_min"]),
                    "validation": trig["choice"], "chosen_on": "the broad validation split (training/broad.py)"},
        "selection": {"candidates": trig_tried}})
    print(f"{variant}: saved {smodel} and {tmodel} ({time.perf_counter() - t0:.0f} s)", flush=True)
    return {"states": str(smodel), "trigger": str(tmodel), "tau": trig["tau"], "threshold": trig["choice"]["threshold"]}


def learning_curve(root: Path, variant: str, fractions=(0.25, 0.5, 1.0)) -> list[dict]:
    """The shipped trigger's configuration (its tau, hyperparameters, the operating point's budget)
    refitted on the first fraction of the train split's sea states, judged on the validation split:
    does more data help? (Choices stay as shipped; this only measures.)"""
    from ..chain.model_file import load_model, settings_for, shipped_name
    from . import data, model
    _, sman, _ = load_model(shipped_name("states", variant))
    _, tman, _ = load_model(shipped_name("horizon", variant))
    settings = settings_for(sman)
    tr, _ = load_split(root, "train", settings)
    va, _ = load_split(root, "validation", settings)
    tau, hyper = float(tman["trigger"]["horizon_s"]), tman["hyperparameters"]
    op = operating_config()
    cands = threshold_candidates(op)
    groups = np.unique(tr.group())
    out = []
    for f in fractions:
        keep = np.isin(tr.group(), groups[: max(1, int(round(f * len(groups))))])
        sub = tr.take(keep)
        b = model.fit(sub.X, np.where(sub.full_within(tau), 2, 1), hyper, data.training_config(), seed=0,
                      weights="none", n_classes=2)
        p = model.predict_proba(b, va.X)[:, 1]
        pick = warned_under_budget(va.y, p, va.t, va.group(), float(op["false_alarms_per_min"]), cands)
        out.append({"fraction": f, "streams": int(keep.sum() and len(np.unique(sub.group()))), "rows": int(keep.sum()),
                    **pick})
        print(f"  {variant} learning curve {f:g}: {out[-1]}", flush=True)
    return out


# --- the report: held-out sea states -------------------------------------------------------------

def calm_groups(rows) -> set:
    """Streams (rows.group ids) whose truth has no ventilation over the whole run: calm sea states."""
    g = rows.group()
    return {int(k) for k in np.unique(g) if not np.any(rows.y[g == k] != 1)}


def report(root: Path, out: Path, variants=("forecast", "motion_forecast")) -> dict:
    """Scores of the shipped broad models on the test split (never used for a choice): out/broad.json
    and out/broad.md."""
    from ..chain.model_file import load_model, settings_for, shipped_name
    from . import episodes, metrics, model
    res = {}
    for v in variants:
        sb, sman, _ = load_model(shipped_name("states", v))
        settings = settings_for(sman)
        tb, tman, _ = load_model(shipped_name("horizon", v), settings)
        te, _ = load_split(root, "test", settings)
        pred = model.predict_state(sb, te.X)
        p = model.predict_proba(tb, te.X)[:, 1]
        thr, tau = float(tman["trigger"]["threshold"]), float(tman["trigger"]["horizon_s"])
        g = te.group()
        calm = np.isin(g, list(calm_groups(te)))
        r = {"rows": len(te), "sea_states": int(len(np.unique(g))), "calm_sea_states": len(calm_groups(te)),
             "tau_s": tau, "threshold": thr, "states": metrics.summary(te.y, pred)}
        for name, m in (("all", np.ones(len(te), bool)), ("regular", te.sea == 0), ("irregular", te.sea == 1),
                        ("calm", calm)):
            if not m.any():
                continue
            sub = te.take(m)
            trig = episodes.score(sub.y, pred[m], p[m] >= thr, sub.t, sub.group())
            four = episodes.score(sub.y, pred[m], np.isin(pred[m], (2, 3)), sub.t, sub.group())
            r[name] = {"trigger": _brief(trig), "predict_rule": _brief(four),
                       "recall": metrics.per_state_recall(sub.y, pred[m])}
        cands = np.round(np.arange(0.05, 1.0, 0.05), 3)
        r["tradeoff_test"] = [{"threshold": float(c), **_brief(episodes.score(te.y, te.y, p >= c, te.t, g))} for c in cands]
        Xf, Yf, Pf = forecast_design(root, "test", settings)
        r["forecaster_test_r2"] = forecast_skill(settings.forecaster, Xf, Yf, Pf, settings.forecast["horizons"])
        r["targets"] = judged(r, sman, "motion" in v)
        res[v] = r
        print(f"{v}: {json.dumps({k: r[k] for k in ('all', 'calm') if k in r})}", flush=True)
    out.mkdir(parents=True, exist_ok=True)
    (out / "broad.json").write_text(json.dumps(res, indent=1))
    (out / "broad.md").write_text(render(res))
    return res


def judged(r: dict, sman: dict, mru: bool) -> list[dict]:
    """Issue 19's targets (configs/targets.toml, training/targets.py) beside this feature set's test scores."""
    from . import targets
    T = targets.load()
    fa = ((r.get("calm") or {}).get("trigger") or {}).get("false_alarms_per_min")
    out = [{"quantity": "calm seas, open loop: false alarms / min (trigger)", "ours": _f(fa),
            "target": f"<= {T['calm']['false_alarms_per_min']:g}", "met": targets.at_most(fa, T["calm"]["false_alarms_per_min"])},
           {"quantity": "irregular seas: full events warned ahead (trigger)",
            **targets.warned_at_ceiling((r.get("irregular") or {}).get("trigger"), mru, T)}]
    if mru:
        out.append({"quantity": "regular seas: the states model's recall",
                    **targets.regular_states_mru((r.get("regular") or {}).get("recall"), T)})
    skill = ((sman.get("training") or {}).get("forecaster_validation_r2") or [])
    r2 = next((x["r2"] for x in skill if abs(x["horizon_s"] - 1.0) < 1e-9), None)
    goal = T["forecaster"]["r2_1s_mru"]
    out.append({"quantity": "forecaster R^2 at +1 s (validation split, from the model's manifest)", "ours": _f(r2),
                "target": f">= {goal:g}" if mru else "reported", "met": targets.at_least(r2, goal) if mru else "-"})
    return out


def _f(x, fmt="{:.2f}"):
    return "n/a" if x is None else fmt.format(x)


def render(res: dict) -> str:
    """The report as markdown: one section per feature set."""
    lines = ["# Broad-distribution models on held-out sea states (`python -m propvent.training.broad report`)", "",
             "Test split of configs/training.toml [broad] (its own draw and seed, never used for a choice); rows",
             "from the pipeline's warm-up at 10 Hz; a warning is P(full within tau) >= threshold (trigger) or",
             "predicted state 2/3 (predict rule). Calm: sea states whose truth never ventilates.", ""]
    for v, r in res.items():
        lines += [f"## {v} features", "",
                  f"{r['rows']} rows, {r['sea_states']} sea-state streams ({r['calm_sea_states']} calm); trigger tau "
                  f"{r['tau_s']:g} s, threshold {r['threshold']:g}.", "",
                  "| rows | warning | full events | warned >= 0.5 s | warned >= 1 s | false alarms / min clean |",
                  "|---|---|---|---|---|---|"]
        for name in ("all", "regular", "irregular", "calm"):
            if name not in r:
                continue
            for w in ("trigger", "predict_rule"):
                s = r[name][w]
                lines.append(f"| {name} | {w} | {s['full_events']} | {_f(s['warned_0_5s'])} | {_f(s['warned_1s'])} | "
                             f"{_f(s['false_alarms_per_min'])} |")
        if r.get("targets"):
            lines += ["", "Issue 19's targets (configs/targets.toml):", "", "| quantity | target | measured | met |",
                      "|---|---|---|---|"] + [f"| {x['quantity']} | {x['target']} | {x['ours']} | {x['met']} |"
                                              for x in r["targets"]]
        if r.get("forecaster_test_r2"):
            sk = r["forecaster_test_r2"]
            lines += ["", "Forecaster R^2 on the test split (h/R ahead; persistence of the true h/R beside it):", "",
                      "| | " + " | ".join(f"+{x['horizon_s']:g} s" for x in sk) + " |", "|---|" + "---|" * len(sk),
                      "| forecaster | " + " | ".join(f"{x['r2']:.2f}" for x in sk) + " |",
                      "| persistence | " + " | ".join(f"{x['persistence_r2']:.2f}" for x in sk) + " |"]
        rec = r["states"]["per_state_recall"] if "per_state_recall" in r["states"] else r["states"].get("recall")
        lines += ["", f"States model, all test rows: {json.dumps(rec)}; balanced accuracy "
                      f"{_f(r['states'].get('balanced_accuracy'), '{:.3f}')}", "",
                  "Trade-off on the test rows (threshold: warned >= 0.5 s / false alarms per minute):", "",
                  "| threshold | " + " | ".join(f"{c['threshold']:g}" for c in r["tradeoff_test"][::2]) + " |",
                  "|---|" + "---|" * len(r["tradeoff_test"][::2]),
                  "| warned >= 0.5 s | " + " | ".join(_f(c["warned_0_5s"]) for c in r["tradeoff_test"][::2]) + " |",
                  "| false alarms/min | " + " | ".join(_f(c["false_alarms_per_min"]) for c in r["tradeoff_test"][::2]) + " |",
                  ""]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m propvent.training.broad", description=__doc__.split("\n\n")[0])
    ap.add_argument("step", choices=("data", "train", "report", "learning", "conditions"))
    ap.add_argument("--root", type=Path, default=Path("data/broad"), help="dataset folder (default: data/broad)")
    ap.add_argument("--jobs", type=int, default=2, help="processes for the simulation")
    ap.add_argument("--splits", default=",".join(SPLITS), help="splits to simulate (data); conditions: the one to print")
    ap.add_argument("--variants", default="forecast,motion_forecast", help="feature sets (train, report)")
    ap.add_argument("--out", type=Path, default=Path("runs/broad"), help="report folder (report)")
    ap.add_argument("--models", type=Path, default=Path("runs/broad/models"),
                    help="where train writes the models (default runs/broad/models; `make reports` passes models/)")
    a = ap.parse_args(argv)
    if a.step == "conditions":       # a split's sea states as one --conditions spec (control-eval, dataset)
        print(";".join(f"wind={c.wind:g},period={c.period:g},hs={c.hs:g},no={c.no}" for c in draw_sea_states(a.splits)))
        return 0
    if a.step == "data":
        t0 = time.perf_counter()
        res = generate(a.root, a.jobs, tuple(s for s in a.splits.split(",") if s))
        for split, seas in res.items():
            for sea, man in seas.items():
                cats = [c["category"] for c in man["conditions"]]
                print(f"{split:10s} {sea:9s} {len(cats)} sea states x {man['duration']:g} s: categories "
                      f"1/2/3 = {cats.count(1)}/{cats.count(2)}/{cats.count(3)}, {man['realtime_factor']:g}x real time")
        print(f"simulated in {time.perf_counter() - t0:.0f} s -> {a.root}")
        return 0
    if a.step == "train":
        from ..chain.model_file import shipped_name
        for variant in a.variants.split(","):
            train(a.root, variant, {k: a.models / f"{shipped_name(kind, variant)}.ubj"
                                    for k, kind in (("states", "states"), ("trigger", "horizon"))}, nthread=a.jobs)
        return 0
    if a.step == "learning":
        res = {v: learning_curve(a.root, v) for v in a.variants.split(",")}
        a.out.mkdir(parents=True, exist_ok=True)
        (a.out / "learning_curve.json").write_text(json.dumps(res, indent=1))
        return 0
    report(a.root, a.out, tuple(a.variants.split(",")))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
