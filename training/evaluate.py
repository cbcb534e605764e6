"""`propvent evaluate`: the paper's tables and figures beside ours, honest splits, held-out sea states, any sea state.

Report mode (`propvent evaluate [--model M] [--tuning T] [--out reports]`) writes
reports/evaluation.md, reports/evaluation.json and PNG figures:

* Table 3: MAPE/MSE/MAE (labels 1..4 as numbers) per category per algorithm on the verification
  conditions, regular seas (the paper's setting) and irregular seas. "Algorithm X" is XGBoost refitted
  on all training rows (training conditions, the seas the tuning used) with the configuration of
  optimiser X's run with the lowest *validation* fitness over its seeds; verification scores never
  choose anything.
* Table 4: the paper's random 70/30 split of samples of the training conditions (regular seas), POA's
  configuration; beside it the same model class on the time-blocked split and on verification data.
* Table 5: mean, sd and 90/95/99 % intervals of the accuracy over states 2-4 on the verification
  conditions of categories 1 and 2, by a block bootstrap that resamples whole ventilation episodes.
* Figures 10/11: per-state verification accuracy per algorithm, categories 1 and 2.
* Honest metrics of the shipped model (balanced accuracy, macro-F1, per-state recall), the tuning
  comparison (seeds, paired tests, convergence), and held-out sea states (training/heldout.py): every
  feature set and both kinds (4-state rule, horizon trigger) beside the past-truth oracle, with the
  episode-level scores (training/episodes.py) and issue 19's targets (configs/targets.toml, the one place).

Any-sea-state mode (`propvent evaluate --model M --condition wind=20,period=12,hs=5.25 --json F`)
simulates that sea state, replays it through the monitor's pipeline at the training row rate and
scores the model on it.

Trade-off mode (`propvent evaluate --tradeoff [--broad-root data/broad] --out DIR`) writes the switch's
trade-off curve of the shipped broad triggers on the validation split (training/tradeoff.py).

What is computed lives in training/eval_tables.py, the markdown in training/report_markdown.py, the
figures in training/eval_figures.py; this file runs them in order.
"""
from __future__ import annotations

import datetime
import json
import os
import platform
import shlex
import time
from pathlib import Path

import numpy as np

from ..core import conditions, config
from ..chain.model_file import load_model
from . import data, model
from .eval_figures import _plt, fig_category, fig_convergence  # noqa: F401  (_plt: tests/test_extras.py)
from .eval_tables import (ALGORITHMS, MODEL_LABELS, OPTIMIZERS, PAPER, SEA_NAMES, Context,  # noqa: F401
                                  by_sea_category, episode_bootstrap, episodes, headline, load_tuning,
                                  refit_algorithms, select_runs, states24_mean, table4, table5, tuning_comparison,
                                  _summary)
from .report_markdown import write_markdown
from . import targets

REPORTS = Path("reports")   # outputs go to the current directory


# --------------------------------------------------------------------------------------------
# Report mode
# --------------------------------------------------------------------------------------------

def _command(a) -> str:
    parts = ["propvent", "evaluate", "--model", config.shown(config.model_path(a.model)), "--tuning", config.shown(a.tuning),
             "--out", config.shown(a.out), "--seas", a.seas,
             "--heldout" if a.heldout else "--no-heldout"]
    if a.data_root:
        parts += ["--data-root", config.shown(a.data_root)]
    if a.heldout_variants != "paper,drive,motion":
        parts += ["--heldout-variants", a.heldout_variants]
    if a.bootstrap != 1000:
        parts += ["--bootstrap", str(a.bootstrap)]
    if a.bootstrap_seed:
        parts += ["--bootstrap-seed", str(a.bootstrap_seed)]
    if a.nthread:
        parts += ["--nthread", str(a.nthread)]
    return " ".join(shlex.quote(str(p)) for p in parts)




def report_main(a) -> int:
    t_start = time.perf_counter()
    seas = tuple(s for s in a.seas.split(",") if s)
    for s in seas:
        if s not in SEA_NAMES:
            raise ValueError(f"--seas: unknown sea {s!r}; choose from {', '.join(SEA_NAMES)}")
    nthread = a.nthread or (os.cpu_count() or 1)
    booster, manifest, mpath = load_model(a.model)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    print(f"evaluate: loading rows of {', '.join(seas)} seas", flush=True)
    tuning = load_tuning(a.tuning)
    # a refit is the tuned configuration: its hyperparameters with the class weighting they were tuned for
    weights = ((tuning or {}).get("class_weighting") or {}).get("chosen", "none")
    ctx = Context(seas, a.data_root, nthread, weights=weights)
    warnings = []
    if tuning is not None and sorted(tuning.get("verification_conditions", ctx.verif)) != sorted(ctx.verif):
        raise ValueError(f"{a.tuning} held out verification conditions {tuning.get('verification_conditions')} "
                         f"but these data give {ctx.verif}: its tuned configurations may have seen our verification "
                         f"data; re-run `propvent tune` on these data")
    if tuning is not None and tuple(tuning.get("seas", seas)) != seas:
        warnings.append(f"the tuning used seas {tuning.get('seas')}, this evaluation {list(seas)}; refits use {list(seas)}.")
    excl = manifest.get("verification_conditions_excluded")
    if excl is None:
        warnings.append("the model manifest does not say which conditions it held out; its verification scores "
                        "may include training data.")
    elif sorted(excl) != sorted(ctx.verif):
        warnings.append(f"the model held out conditions {excl}, not this evaluation's verification conditions "
                        f"{ctx.verif}: its verification scores include conditions it was trained on.")
    for sea, d in ctx.info["datasets"].items():
        mk = (manifest.get("datasets") or {}).get(sea, {}).get("rows_key")
        if mk and mk != d["rows_key"]:
            warnings.append(f"the model was trained on other {sea}-sea rows (rows key {mk}) than these data "
                            f"({d['rows_key']}, {d['dir']}): retrain it on these data before trusting its scores.")
    print(f"evaluate: {len(ctx.rows)} rows; verification conditions {ctx.verif} ({len(ctx.ver)} rows); "
          f"nthread {nthread}", flush=True)

    chosen = select_runs(tuning)
    refits = refit_algorithms(ctx, chosen, tuning)
    print("evaluate: Table 3 refits done", flush=True)
    t4_alg = next((o for o in ("poa", "pso", "ga", "tpe", "random", "xgboost-default") if o in chosen))
    if t4_alg != "poa":
        warnings.append(f"no POA runs in the tuning file: Tables 4 and 5 use {ALGORITHMS[t4_alg]} instead.")
    T4 = table4(ctx, t4_alg, chosen[t4_alg])
    print("evaluate: Table 4 done", flush=True)
    model_pred = model.predict_state(booster, ctx.ver.X)
    T5 = {"paper_algorithm": {"label": refits[t4_alg]["label"] + " (refit, as in the paper)",
                              "seas": table5(ctx.ver, refits[t4_alg]["_pred"], a.bootstrap, a.bootstrap_seed)},
          "model": {"label": f"shipped model {mpath.name}",
                    "seas": table5(ctx.ver, model_pred, a.bootstrap, a.bootstrap_seed)}}
    n_val = None
    if tuning is not None and tuning.get("split") == "time":
        n_val = int(data.time_block_split(ctx.train, ctx.cfg["splits"]["val_fraction"])[1].sum())
    elif tuning is not None and tuning.get("split") == "random":
        n_val = int(round(len(ctx.train) * ctx.cfg["splits"]["random_test_fraction"]))
    comp = tuning_comparison(tuning, n_val)
    HO = None
    if a.heldout:
        from . import heldout
        variants = tuple(v for v in a.heldout_variants.split(",") if v)
        HO = heldout.evaluate(seas, ctx.cfg, a.data_root, manifest.get("hyperparameters") or {},
                              manifest.get("class_weighting", "none"), int(manifest.get("seed", 0)), nthread,
                              variants=variants, horizon_variants=tuple(v for v in variants if v != "paper"),
                              progress=lambda m: print(f"evaluate: {m}", flush=True))

    R = {"kind": "propvent-evaluation", "command": _command(a),
         "created": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
         "host": f"{platform.node()}, {os.cpu_count()} cores, nthread {nthread}",
         "seas": list(seas), "verification_conditions": ctx.verif, "refit_class_weighting": weights,
         "paper_verification": ctx.cfg["splits"]["paper_verification"], "categories": ctx.info["categories"],
         "datasets": ctx.info["datasets"], "row_rate": ctx.cfg["rows"]["train_rate"],
         "rows": {"all": len(ctx.rows), "training": len(ctx.train), "verification": len(ctx.ver)},
         "model": {"path": config.shown(mpath), "hyperparameters": manifest.get("hyperparameters"),
                   "hyperparameter_source": manifest.get("hyperparameter_source", "its manifest"),
                   "seed": manifest.get("seed"), "verification_conditions_excluded": excl},
         "tuning_path": config.shown(a.tuning), "warnings": warnings,
         "algorithms": {k: {kk: vv for kk, vv in v.items() if kk not in ("_pred", "verification")}
                        for k, v in refits.items()},
         "table3": {sea: {alg: {cat: r["verification"][sea].get(cat) for cat in ("1", "2", "3")}
                          for alg, r in refits.items()} for sea in SEA_NAMES if sea in seas},
         "table4": T4, "table5": T5, "bootstrap": {"B": a.bootstrap, "seed": a.bootstrap_seed},
         "model_verification": by_sea_category(ctx.ver, model_pred),
         "tuning": comp, "heldout": HO, "heldout_per_fold": ctx.cfg["folds"]["sea_states_per_fold"],
         "paper": PAPER, "targets": targets.load()}
    R["headline"] = headline(R)

    figs = {"fig10": out / "fig10_category1.png", "fig11": out / "fig11_category2.png"}
    fig_category(refits, "1", figs["fig10"], 10)
    fig_category(refits, "2", figs["fig11"], 11)
    if comp is not None and comp["curves"]:
        figs["convergence"] = out / "tuning_convergence.png"
        fig_convergence(comp, figs["convergence"])
    from . import figures
    for sea, by_cat in R["model_verification"].items():
        if by_cat.get("all"):
            figs[f"confusion_verification_{sea}"] = figures.confusion_heatmap(
                by_cat["all"]["confusion"], out / f"confusion_verification_{sea}.png",
                f"Shipped model on the verification conditions {R['verification_conditions']}, {sea} seas")
    for key, m in ((HO or {}).get("models") or {}).items():
        if key.startswith("states/") and m.get("irregular"):
            name = key.replace("/", "_")
            figs[f"confusion_heldout_{name}"] = figures.confusion_heatmap(
                m["irregular"]["confusion"], out / f"confusion_heldout_{name}.png",
                f"Held-out sea states, irregular seas: {MODEL_LABELS.get(key, key)}")
    R["figures"] = {k: v.name for k, v in figs.items()}
    R["wall_s"] = round(time.perf_counter() - t_start, 1)
    (out / "evaluation.json").write_text(json.dumps(R, indent=1, default=model.jsonable))
    write_markdown(R, out / "evaluation.md")
    print(f"wrote {out / 'evaluation.md'}, evaluation.json and {', '.join(v.name for v in figs.values())} "
          f"({R['wall_s']:.0f} s)")
    for h in R["headline"]:
        print(f"  {h['quantity']}: ours {h['ours']} | paper {h['paper']} | target {h['target']} {h['met']}")
    return 0


# --------------------------------------------------------------------------------------------
# Any-sea-state mode
# --------------------------------------------------------------------------------------------

def sea_state_main(a) -> int:
    from ..chain.model_file import settings_for
    from ..plant_sim.dataset import simulate, state_shares
    from ..plant_sim.truth import category
    cfg = data.training_config()
    booster, manifest, mpath = load_model(a.model)
    settings = settings_for(manifest)
    conds = conditions.parse(a.condition)
    if len(conds) != 1:
        raise ValueError("--condition takes one condition (a Table 1 number or wind=W,period=T,hs=H)")
    cond = conds[0]
    seed = cfg["data"]["test_seed"] if a.seed is None else a.seed
    warm = cfg["rows"]["warmup"]
    if a.duration <= warm:
        raise ValueError(f"--duration must exceed the {warm:g} s warm-up")
    t0 = time.perf_counter()
    cols = simulate(config.plant_params(), [cond], a.duration, settings.sample_rate, a.sea, seed)[0]
    cat = category(cols["level"])
    rows = data.stream_rows(cols, settings, cfg["rows"]["train_rate"], warm, cond.no, a.sea, cat)
    pred = model.predict_state(booster, rows.X)
    s = _summary(rows.y, pred)
    from . import episodes
    ep = episodes.score(rows.y, pred, np.isin(pred, (2, 3)), rows.t, None, 1.0 / cfg["rows"]["train_rate"])
    out = {"kind": "propvent-sea-state-evaluation", "model": config.shown(mpath),
           "condition": {"no": cond.no, "wind": cond.wind, "period": cond.period, "hs": cond.hs},
           "sea": a.sea, "seed": seed, "duration": a.duration, "warmup": warm, "row_rate": cfg["rows"]["train_rate"],
           "category": cat, "state_share": state_shares(rows.y), "n": s["n"], "accuracy": s["accuracy"],
           "balanced_accuracy": s["balanced_accuracy"], "macro_f1": s["macro_f1"],
           "per_state_recall": s["per_state_recall"], "states24_mean": s["states24_mean"],
           "confusion": s["confusion"], "MAPE": s["MAPE"], "MSE": s["MSE"], "MAE": s["MAE"],
           "variant": settings.variant,
           "episodes": {k: ep[k] for k in ("full_events", "warned_0_5s", "warned_1s", "median_lead_s",
                                           "false_alarms_per_min")},
           "wall_s": round(time.perf_counter() - t0, 1)}
    if a.json:
        config.write_json(a.json, json.loads(json.dumps(out, default=model.jsonable)))
    rec = " ".join(f"{k}:{'—' if v is None else f'{v:.3f}'}" for k, v in s["per_state_recall"].items())
    sh = " ".join(f"{k}:{v:.3f}" for k, v in out["state_share"].items())
    print(f"{a.sea} sea wind {cond.wind:g} m/s, period {cond.period:g} s, Hs {cond.hs:g} m, seed {seed}, "
          f"{a.duration:g} s: category {cat}, {s['n']} rows (states {sh})")
    print(f"  accuracy {s['accuracy']:.4f}, balanced {s['balanced_accuracy']:.4f}, macro-F1 {s['macro_f1']:.4f}; "
          f"recall {rec}" + (f"; wrote {a.json}" if a.json and a.json != "-" else ""))
    return 0


# --------------------------------------------------------------------------------------------
# Trade-off mode
# --------------------------------------------------------------------------------------------

def tradeoff_main(a) -> int:
    from . import tradeoff
    variants = tuple(v for v in a.tradeoff_variants.split(",") if v)
    cmd = " ".join(shlex.quote(str(p)) for p in ["propvent", "evaluate", "--tradeoff", "--broad-root",
                                                      config.shown(a.broad_root), "--out", config.shown(a.out)]
                   + (["--tradeoff-variants", a.tradeoff_variants] if variants != tradeoff.VARIANTS else [])
                   + (["--nthread", str(a.nthread)] if a.nthread else []))
    out = Path(a.out)
    res = tradeoff.write(Path(a.broad_root), out, variants, a.nthread or 1, cmd)
    for v, r in res["variants"].items():
        o = r["operating_point"]
        print(f"  {r['label']}: operating point tau {o['tau_s']:g} s, threshold {o['threshold']:g}: "
              f"{o['full_events']} full events, missed {o['missed']:.2f}, ineffective per full event "
              f"{o['ineffective_per_full_event']:.2f}, warned >= 0.5 s {o['warned_0_5s']:.2f}")
    print(f"wrote {out / 'tradeoff.md'}, tradeoff.json" + (", tradeoff.png" if res["figure"] else ""))
    return 0


# --------------------------------------------------------------------------------------------
# Table 5 of other models (the shipped broad pair by default)
# --------------------------------------------------------------------------------------------

def table5_models_main(a) -> int:
    """Table 5 (table5: the episode bootstrap on the verification conditions of categories 1 and 2) for
    each model of --table5-models, on the Table 1 datasets of --data-root, rows from that model's own
    pipeline warm-up (PipelineSettings.warmup_seconds, where the monitor starts deciding), beside the
    paper's. Writes table5.json and table5.md (report_markdown.section_table5) to --out."""
    from ..chain.model_file import settings_for
    seas = tuple(s for s in a.seas.split(",") if s)
    names = [m for m in a.table5_models.split(",") if m] or [config.default_model_name(), config.default_model_name(mru=True)]
    T5, info, verif = {}, None, None
    for name in names:
        booster, manifest, mpath = load_model(name)
        settings = settings_for(manifest)
        cfg = data.training_config()
        cfg = {**cfg, "rows": {**cfg["rows"], "warmup": max(cfg["rows"]["warmup"], settings.warmup_seconds)}}
        rows, info = data.load_rows(seas, settings, cfg, data_root=a.data_root)
        verif = data.held_out_conditions(info, cfg)
        ver = rows.take(np.isin(rows.cond, verif))
        pred = model.predict_state(booster, ver.X)
        T5[mpath.stem] = {"label": f"{mpath.name} ({settings.variant} features, rows from {cfg['rows']['warmup']:.1f} s)",
                          "seas": table5(ver, pred, a.bootstrap, a.bootstrap_seed)}
        print(f"table5 {mpath.name}: " + "; ".join(
            f"{sea} cat. {c}: per-state mean {r['point_per_state_mean']:.3f}, bootstrap mean {r['mean']:.3f}"
            for sea, by in T5[mpath.stem]["seas"].items() for c, r in by.items() if r and r.get("mean") is not None),
              flush=True)
    from .report_markdown import section_table5
    R = {"kind": "propvent-table5", "table5": T5, "bootstrap": {"B": a.bootstrap, "seed": a.bootstrap_seed},
         "verification_conditions": verif, "paper_verification": data.training_config()["splits"]["paper_verification"],
         "categories": info["categories"], "datasets": info["datasets"], "paper": PAPER["table5"]}
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "table5.json").write_text(json.dumps(R, indent=1, default=model.jsonable))
    cmd = ["propvent", "evaluate", "--table5-models", ",".join(names), "--seas", a.seas, "--out", config.shown(out)]
    if a.data_root:
        cmd += ["--data-root", config.shown(a.data_root)]
    (out / "table5.md").write_text("\n".join([f"Produced by `{' '.join(cmd)}`; verification conditions {verif} "
                                               "(the rule of propvent.training.data.verification_conditions).\n"]
                                              + section_table5(R)) + "\n")
    print(f"wrote {out / 'table5.md'}, table5.json")
    return 0


def main(a) -> int:
    if getattr(a, "tradeoff", False):
        return tradeoff_main(a)
    if getattr(a, "table5_models", None) is not None:
        return table5_models_main(a)
    if a.condition:
        return sea_state_main(a)
    return report_main(a)
