"""`propvent control-eval`: the closed-loop evaluation of the switching strategies, every strategy on
every (sea, seed) group, in worker processes, then the reports. Does switching to the adverse-sea
controller when the monitor says so actually help, and does predicting full ventilation (the paper's
idea) switch less often in vain than switching on any ventilation?

The loop, the strategies' inputs and every metric's definition: training/closed_loop.py (its
docstring); the aggregation, targets and tables: training/control_report.py.

CLI: `propvent control-eval` writes reports/control_eval.json (every run, every metric, the
configuration and timings) and reports/control_eval.md (one table per sea model, strategies as rows,
counts summed and continuous metrics averaged over conditions and seeds, plus the same over the runs
with full ventilation, and the three targets: predict has >= 80 % fewer ineffective switches than
identify, misses no full-ventilation event, and cuts the power-fluctuation sd of `never` by >= 30 %
on the runs with full ventilation).
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from .closed_loop import (CLASSIFIER_STRATEGIES, DEFAULT_WARMUP, SEAS, STRATEGIES, Models,
                                  run_closed_loop)
from .control_report import adverse_table, render_markdown, summarise, sweep_table, targets
from .model import jsonable


# --- CLI -----------------------------------------------------------------------------------------

class _Clamped:
    """A tqdm bar that float sums of sim-seconds never push past its total."""

    def __init__(self, bar):
        self.bar = bar

    def update(self, x):
        x = min(x, self.bar.total - self.bar.n)
        if x > 0:
            self.bar.update(x)

    def set_description(self, d):
        self.bar.set_description(d, False)


class _QueueProgress:
    """progress.update(sim_s) from a worker process, forwarded in ~1 s chunks through a queue."""

    def __init__(self, q):
        self.q, self.acc = q, 0.0

    def update(self, x):
        self.acc += x
        if self.acc >= 1.0:
            self.q.put(self.acc)
            self.acc = 0.0

    def flush(self):
        if self.acc:
            self.q.put(self.acc)
            self.acc = 0.0


def label(strategy: str, variant: str, default_variant: str) -> str:
    """A run's strategy label: the classifier strategies of a feature set other than the first carry it."""
    if strategy in CLASSIFIER_STRATEGIES and variant != default_variant:
        return f"{strategy}+{variant}"
    return strategy


def evaluate_group(sea, seed, strategies, conditions, duration, variants=("drive",), model=None, trigger_model=None,
                   rate=1000.0, block=10, warmup=DEFAULT_WARMUP, transition_time=None, adverse=None,
                   progress=None, backup=True) -> list[dict]:
    """All strategies on one (sea, seed); `never` first so the oracle starts from its levels. The
    classifier strategies run once per feature set; `model`/`trigger_model` override the first one's.
    `transition_time` / `adverse` override configs/plant.toml [control] for this run. backup: an MRU
    feature set runs with the shipped drive-only models beside it, as the live monitor does
    (Models.with_backup)."""
    from ..core import config
    params = config.plant_params()
    if transition_time is not None:
        params = {**params, "control": {**params["control"], "transition_time": float(transition_time)}}
    if adverse is not None:
        params = {**params, "control": {**params["control"], "adverse": str(adverse)}}
    scfg = config.load("strategy.toml")
    order = [s for s in STRATEGIES if s in strategies]
    models = {}
    if any(s in CLASSIFIER_STRATEGIES for s in order):
        for k, v in enumerate(variants):
            models[v] = Models(v, model if k == 0 else None, trigger_model if k == 0 else None)
            if backup:
                models[v].with_backup()
    results, level = [], None
    for s in order:
        for v in (variants if s in CLASSIFIER_STRATEGIES else (None,)):
            if s == "horizon" and models[v].trigger is None:
                continue
            name = label(s, v, variants[0]) if v else s
            if progress is not None and hasattr(progress, "set_description"):
                progress.set_description(f"{sea} seed {seed} {name}")
            rs = run_closed_loop(s, conditions, sea, seed, duration, models.get(v), rate, block, warmup,
                                 params=params, true_level=level, strategy_cfg=scfg,
                                 keep_series=(s == "never"), progress=progress)
            if s == "never":
                level = np.stack([r.pop("series")["level"] for r in rs])
            for r in rs:
                r["strategy"], r["variant"] = name, v
                r["transition_time"] = params["control"]["transition_time"]
            results += rs
    if progress is not None and hasattr(progress, "flush"):
        progress.flush()
    return results


def _worker(args):
    q = args.pop("queue")
    return evaluate_group(**args, progress=_QueueProgress(q) if q is not None else None)


def evaluate(strategies, conditions, seas, seeds, duration, variants=("drive",), model=None, trigger_model=None,
             rate=1000.0, block=10, warmup=DEFAULT_WARMUP, progress=True, jobs=1, transition_time=None,
             adverse=None, backup=True) -> list[dict]:
    """Every (sea, seed, strategy) run over all conditions. With jobs > 1 the (sea, seed) groups run
    in that many worker processes (each single-threaded: ONNX Runtime on one thread)."""
    groups = [(sea, seed) for sea in seas for seed in seeds]
    n_strat = sum(len(variants) if s in CLASSIFIER_STRATEGIES else 1 for s in STRATEGIES if s in strategies)
    bar = None
    if progress:
        from tqdm import tqdm
        bar = _Clamped(tqdm(total=len(groups) * n_strat * duration, unit="sim-s", smoothing=0.1,
                            bar_format="{desc} {percentage:3.0f}%|{bar}| {n:.0f}/{total:.0f} sim-s "
                                       "[{elapsed}<{remaining}]"))
    common = dict(strategies=strategies, conditions=list(conditions), duration=duration, variants=tuple(variants),
                  model=model, trigger_model=trigger_model, rate=rate, block=block, warmup=warmup,
                  transition_time=transition_time, adverse=adverse, backup=backup)
    results = []
    if jobs <= 1 or len(groups) == 1:
        for sea, seed in groups:
            results += evaluate_group(sea, seed, progress=bar, **common)
    else:
        import multiprocessing as mp
        import queue as queue_mod
        from concurrent.futures import ProcessPoolExecutor, wait
        ctx = mp.get_context("spawn")   # fresh interpreters: no forked ONNX Runtime / XGBoost thread state
        with ctx.Manager() as man, ProcessPoolExecutor(max_workers=min(jobs, len(groups)), mp_context=ctx) as ex:
            q = man.Queue() if bar is not None else None
            futs = [ex.submit(_worker, dict(sea=sea, seed=seed, queue=q, **common)) for sea, seed in groups]
            pending = set(futs)
            while pending:
                if q is not None:
                    try:
                        bar.update(q.get(timeout=0.5))
                    except queue_mod.Empty:
                        pass
                _, pending = wait(pending, timeout=0 if q is not None else 1.0)
                if bar is not None:
                    bar.set_description(f"{len(groups) - len(pending)}/{len(groups)} sea-seed groups done")
            while q is not None and not q.empty():
                bar.update(q.get())
            for f in futs:
                results += f.result()
    if bar is not None:
        bar.bar.close()
    return results


def episode_figures(out: Path, models: "Models", seed: int, rate: float, block: int, warmup: float,
                    duration: float = 60.0) -> list[Path]:
    """One closed-loop `predict` run per category of the regular sea (the verification conditions,
    training/data.py), drawn as a time series (training/figures.py episode_timeseries)."""
    from ..core import conditions as cond_mod
    from . import data, figures
    info = data.dataset_manifest(Path(data.training_config()["data"]["root"]) / "regular", "regular")
    cats = {str(c["no"]): c["category"] for c in info["conditions"]}
    verif = data.verification_conditions(cats)
    conds = [c for c in cond_mod.table() if c.no in verif]
    rs = run_closed_loop("predict", conds, "regular", seed, duration, models, rate, block, warmup, keep_series=True)
    paths = []
    for c, r in zip(conds, rs):
        p = out / f"episode_category{cats[str(c.no)]}.png"
        figures.episode_timeseries(r["series"], p, f"Condition {c.no} (category {cats[str(c.no)]}, regular sea, seed {seed}): "
                                   f"predict strategy, {models.variant} features", rate, (warmup + 15.0, duration))
        paths.append(p)
    return paths


def main(args) -> int:
    from ..core import config
    from ..core.conditions import parse as parse_conditions
    t0 = time.perf_counter()
    strategies = [s.strip() for s in args.strategies.split(",") if s.strip()]
    bad = [s for s in strategies if s not in STRATEGIES]
    if bad:
        raise ValueError(f"unknown strategies {bad}; choose from {', '.join(STRATEGIES)}")
    seas = SEAS if args.sea == "both" else (args.sea,)
    seeds = [int(s) for s in str(args.seeds).split(",") if s.strip()]
    conditions = parse_conditions(args.conditions)
    variants = tuple(v for v in args.variants.split(",") if v)
    T0 = float(config.plant_params()["control"]["transition_time"])
    sweep = sorted({float(x) for x in args.transition_times.split(",") if x.strip()}) if args.transition_times else []
    run = dict(strategies=strategies, conditions=conditions, seas=seas, seeds=seeds, duration=args.duration,
               variants=variants, model=args.model, trigger_model=args.trigger_model, rate=args.rate,
               block=args.block, warmup=args.warmup, progress=not args.quiet, jobs=args.jobs,
               backup=getattr(args, "backup", True))
    adverse0 = str(config.plant_params()["control"].get("adverse", "power"))
    adverse_modes = list(dict.fromkeys(x.strip() for x in getattr(args, "adverse_modes", "").split(",") if x.strip()))
    from ..plant_sim.control import ADVERSE_MODES
    bad = [a for a in adverse_modes if a not in ADVERSE_MODES]
    if bad:
        raise ValueError(f"unknown adverse modes {bad}; choose from {', '.join(ADVERSE_MODES)}")
    results = evaluate(**run)
    compared = list(results)
    for a in adverse_modes:
        if a != adverse0:
            compared += evaluate(**run, adverse=a)
    swept = []
    for T in sweep:
        if abs(T - T0) < 1e-12:
            swept += results
            continue
        swept += evaluate(**{**run, "strategies": [s for s in strategies if s != "observer"]}, transition_time=T)
    wall = time.perf_counter() - t0
    summary = summarise(results)
    models = {}
    if any(s in CLASSIFIER_STRATEGIES for s in strategies):
        from ..chain.model_file import shipped_name
        for k, v in enumerate(variants):
            models[v] = {"states": config.shown(config.model_path(args.model if k == 0 and args.model else
                                                                  shipped_name("states", v))),
                         "horizon": config.shown(config.model_path(args.trigger_model if k == 0 and args.trigger_model
                                                                   else shipped_name("horizon", v)))}
    meta = {"conditions": args.conditions, "seas": list(seas), "seeds": seeds, "duration": args.duration,
            "warmup": args.warmup, "rate": args.rate, "block": args.block, "model": models, "variants": list(variants),
            "transition_time": T0, "transition_sweep": sweep, "adverse": adverse0, "adverse_modes": adverse_modes,
            "strategies": strategies, "jobs": args.jobs, "wall_s": wall,
            "backup": (config.shown(config.model_path(config.default_model_name(mru=False)))
                       if getattr(args, "backup", True) else None),
            "condition_sim_s_per_wall_s": len(results) * args.duration / wall if wall > 0 else None,
            # wall seconds one run (all conditions at once) takes per simulated second, per sea and strategy
            "cost_s_per_sim_s": {sea: {s: sum(r["wall_s"] for r in results if r["sea"] == sea and r["strategy"] == s)
                                       / (args.duration * len(seeds)) for s in summary.get(sea, {}).get("all", {})}
                                 for sea in seas},
            # the same in CPU seconds of the process (robust to other jobs sharing the cores)
            "cpu_s_per_sim_s": {sea: {s: sum(r["cpu_s"] for r in results if r["sea"] == sea and r["strategy"] == s)
                                      / (args.duration * len(seeds)) for s in summary.get(sea, {}).get("all", {})}
                                for sea in seas},
            "n_conditions": len(conditions)}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    doc = {"meta": meta, "summary": summary, "targets": {sea: targets(s) for sea, s in summary.items()},
           "runs": results, "sweep": [r for r in swept if r["transition_time"] != T0] if sweep else [],
           "adverse_comparison": [r for r in compared if r["adverse"] != adverse0]}
    (out / "control_eval.json").write_text(json.dumps(doc, indent=1, default=jsonable))
    md = render_markdown(summary, meta)
    if sweep:
        md += "\n## Transition time sweep\n\nThe switch's ramp (configs/plant.toml transition_time) decides what a " \
              "warning is worth; the same runs at each ramp time (observer left out):\n\n" + "\n".join(sweep_table(swept)) + "\n"
    if len(adverse_modes) > (adverse0 in adverse_modes):
        md += ("\n## Adverse modes compared\n\nThe same runs (conditions, seas, seeds, strategies) with each adverse-mode "
               f"controller (configs/plant.toml [control] adverse; the configured one is {adverse0!r}); all runs, counts "
               "summed, continuous metrics averaged (overshoot max: the largest). Torque travel = sum |Delta Q_m| / "
               "Q_rated per minute (the wear proxy); full-vent. share = fraction of samples in full ventilation.\n\n"
               + "\n".join(adverse_table(compared)) + "\n")
    (out / "control_eval.md").write_text(md + "\n")
    try:
        from . import figures
        figures.control_eval_comparison(summary, out / "control_eval.png")
        if args.figures and any(s in CLASSIFIER_STRATEGIES for s in strategies):
            episode_figures(out, Models(variants[0], args.model, args.trigger_model), seeds[0], args.rate, args.block,
                            args.warmup)
    except (RuntimeError, FileNotFoundError) as e:   # no matplotlib or no dataset: the tables are written all the same
        print(f"control-eval: figures left out ({e})")
    if not args.quiet:
        print(md)
    print(f"wrote {out / 'control_eval.json'} and {out / 'control_eval.md'} ({wall:.0f} s)")
    return 0
