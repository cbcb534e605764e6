"""`propvent evaluate`, what it computes: the paper's numbers, the metrics helpers, the refits of every
tuned algorithm (Table 3), the paper's random split beside honest ones (Table 4), the episode block
bootstrap (Table 5), the tuning comparison, and the headline against the targets (configs/targets.toml).
Rendering: training/report_markdown.py, training/eval_figures.py; orchestration: training/evaluate.py."""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from ..core.series import grouped_runs
from . import data, metrics, model

ALGORITHMS = {"xgboost-default": "XGBoost (defaults)", "poa": "POA-XGBoost", "pso": "PSO-XGBoost",
              "ga": "GA-XGBoost", "tpe": "TPE-XGBoost", "random": "Random-search-XGBoost"}
OPTIMIZERS = ("poa", "pso", "ga", "tpe", "random")
SEA_NAMES = data.SEAS

# The paper's numbers (Yang et al., sections 3-4). Table 3's MAPE is printed as 0.045 etc.: with MAE
# 0.156 on labels 1..4, MAPE >= MAE/4 = 3.9 %, so the paper's MAPE is a fraction; shown here in %.
PAPER = {
    "table3": {
        "1": {"xgboost-default": (4.5, 0.332, 0.156), "poa": (2.8, 0.122, 0.093), "pso": (3.7, 0.234, 0.117),
              "ga": (3.6, 0.298, 0.122)},
        "2": {"xgboost-default": (13.4, 0.684, 0.228), "poa": (14.4, 0.594, 0.198), "pso": (11.9, 0.612, 0.204),
              "ga": (17.7, 0.720, 0.240)},
    },
    # Table 4 as extracted lost one digit of each diagonal entry (e.g. "507" for 5074); the diagonal
    # below is rebuilt from the row totals and per-state accuracies and gives exactly 6261/6300 = 99.38 %.
    "table4": {"confusion": [[5074, 2, 3, 4], [3, 150, 3, 0], [0, 4, 406, 3], [7, 3, 7, 631]],
               "per_state_pct": [99.8, 96.2, 98.3, 97.4], "accuracy_pct": 99.38, "train": 14667, "test": 6300},
    "table5": {"1": {"mean": 0.964, "sd": 0.022, "90": (0.950, 0.977), "95": (0.947, 0.980), "99": (0.943, 0.985)},
               "2": {"mean": 0.934, "sd": 0.018, "90": (0.916, 0.952), "95": (0.912, 0.956), "99": (0.905, 0.963)}},
    "verification_state_share_pct": {"1": (57.6, 5.8, 26.6, 10.0), "2": (90.2, 0.0, 0.0, 9.8)},
}
# issue 9's targets (held-out conditions, corrected plant)
MODEL_LABELS = {"states/paper": "4-state rule, the paper's features", "states/drive": "4-state rule, drive (current + speed)",
                "states/motion": "4-state rule, drive + motion (MRU)", "states/oracle": "4-state rule, past-truth oracle",
                "horizon/drive": "horizon trigger, drive", "horizon/motion": "horizon trigger, drive + motion",
                "horizon/oracle": "horizon trigger, past-truth oracle"}



# --------------------------------------------------------------------------------------------
# Metrics helpers
# --------------------------------------------------------------------------------------------

def states24_mean(y_true, y_pred):
    """Mean of the per-state accuracies (recalls) over the states 2-4 present (paper Table 5 point value)."""
    r = [v for s, v in metrics.per_state_recall(y_true, y_pred).items() if s != "1" and v is not None]
    return float(np.mean(r)) if r else None


def episodes(y_true, group=None) -> list[tuple[int, int]]:
    """Ventilation episodes: maximal runs [start, end) of rows whose true state is not 1, never
    crossing a change of `group` (a stream id: rows of different conditions/seas are not neighbours)."""
    return grouped_runs(np.asarray(y_true) != 1, group)


def _ci(x, levels):
    return {str(lv): [float(np.quantile(x, (1 - lv / 100) / 2)), float(np.quantile(x, 1 - (1 - lv / 100) / 2))]
            for lv in levels}


def episode_bootstrap(y_true, y_pred, group=None, B=1000, seed=0, levels=(90, 95, 99)) -> dict:
    """Block bootstrap over ventilation episodes of the accuracy over states 2-4 (state 1 excluded
    as in the paper's Table 5). Each replicate draws as many whole episodes as there are, with
    replacement; the statistic is the share of state-2..4 rows classified correctly (pooled), and
    also the mean of the per-state accuracies over the states present in the replicate. Percentile
    intervals. Rows of one episode are strongly correlated, so resampling rows would understate the spread."""
    y, p = np.asarray(y_true), np.asarray(y_pred)
    eps = episodes(y, group)
    out = {"B": int(B), "seed": int(seed), "n_episodes": len(eps), "n_rows": int(np.sum(y != 1)),
           "statistic": "accuracy over rows of states 2-4, whole ventilation episodes resampled",
           "point": None, "point_per_state_mean": states24_mean(y, p) if len(y) else None,
           "per_state": {s: v for s, v in metrics.per_state_recall(y, p).items() if s != "1"} if len(y) else {},
           "mean": None, "sd": None, "ci": {}, "per_state_mean_bootstrap": None}
    if not eps:
        return out
    c = np.zeros((len(eps), 3))
    k = np.zeros((len(eps), 3))
    for e, (a, b) in enumerate(eps):
        for j, s in enumerate((2, 3, 4)):
            m = y[a:b] == s
            c[e, j] = m.sum()
            k[e, j] = np.sum(m & (p[a:b] == s))
    out["point"] = float(k.sum() / c.sum())
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(eps), size=(int(B), len(eps)))
    C, K = c[idx].sum(axis=1), k[idx].sum(axis=1)          # (B, 3)
    pooled = K.sum(axis=1) / C.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        macro = np.nanmean(np.where(C > 0, K / np.where(C > 0, C, 1), np.nan), axis=1)
    out.update(mean=float(pooled.mean()), sd=float(pooled.std(ddof=1)) if B > 1 else 0.0, ci=_ci(pooled, levels),
               per_state_mean_bootstrap={"mean": float(macro.mean()), "sd": float(macro.std(ddof=1)) if B > 1 else 0.0,
                                         "ci": _ci(macro, levels)})
    return out


def _summary(y, p) -> dict | None:
    if len(y) == 0:
        return None
    s = metrics.summary(y, p)
    s["states24_mean"] = states24_mean(y, p)
    return s


# --------------------------------------------------------------------------------------------
# Data, tuning file, refits
# --------------------------------------------------------------------------------------------

class Context:
    """Rows of the seas evaluated, the verification conditions and the training rows."""

    def __init__(self, seas, data_root, nthread, cfg=None, weights: str = "none"):
        self.cfg = cfg or data.training_config()
        self.weights = weights    # the class weighting the tuned configurations were scored with
        self.seas = tuple(seas)
        self.rows, self.info = data.load_rows(self.seas, cfg=self.cfg, data_root=data_root)
        self.verif = data.held_out_conditions(self.info, self.cfg)
        is_v = np.isin(self.rows.cond, self.verif)
        self.train = self.rows.take(~is_v)
        self.ver = self.rows.take(is_v)
        self.nthread = nthread

    def fit(self, X, y, hyper, seed):
        return model.fit(X, y, hyper, self.cfg, seed=int(seed), nthread=self.nthread, weights=self.weights)


def load_tuning(path) -> dict | None:
    p = Path(path)
    if not path or not p.exists():
        return None
    t = json.loads(p.read_text())
    if "runs" not in t:
        raise ValueError(f"{p}: not a tuning file (no 'runs'); produce it with `propvent tune`")
    return t


def select_runs(tuning: dict | None) -> dict:
    """Per algorithm, the run with the lowest validation fitness over its seeds (ties: lowest seed).
    Without a tuning file only XGBoost's defaults are available."""
    from .tune import XGB_DEFAULTS
    if tuning is None:
        return {"xgboost-default": {"optimizer": "xgboost-default", "seed": 0, "best_params": dict(XGB_DEFAULTS),
                                    "best_validation": None}}
    chosen = {}
    for alg in ALGORITHMS:
        runs = [r for r in tuning["runs"] if r["optimizer"] == alg]
        if runs:
            chosen[alg] = min(runs, key=lambda r: (r["best_validation"], r["seed"]))
    return chosen


def by_sea_category(ver: data.Rows, pred) -> dict:
    """{sea: {category: summary + conditions}} on verification rows (category in that sea)."""
    out = {}
    for s_i, sea in enumerate(SEA_NAMES):
        m_sea = ver.sea == s_i
        if not m_sea.any():
            continue
        out[sea] = {}
        for cat in (1, 2, 3):
            m = m_sea & (ver.category == cat)
            s = _summary(ver.y[m], pred[m])
            if s is not None:
                s["conditions"] = sorted(int(c) for c in np.unique(ver.cond[m]))
                s["state_share"] = {str(k): float(np.mean(ver.y[m] == k)) for k in (1, 2, 3, 4)}
            out[sea][str(cat)] = s
        out[sea]["all"] = _summary(ver.y[m_sea], pred[m_sea])
    return out


def refit_algorithms(ctx: Context, chosen: dict, tuning: dict | None) -> dict:
    from tqdm import tqdm
    res = {}
    for alg, run in tqdm(chosen.items(), desc="refits", unit="model", leave=False):
        t0 = time.perf_counter()
        b = ctx.fit(ctx.train.X, ctx.train.y, run["best_params"], run["seed"])
        pred = model.predict_state(b, ctx.ver.X)
        pooled = metrics.summary(ctx.ver.y, pred)
        rec = {"label": ALGORITHMS[alg], "seed": run["seed"], "best_validation": run.get("best_validation"),
               "params": run["best_params"], "fit_s": round(time.perf_counter() - t0, 1),
               "verification": by_sea_category(ctx.ver, pred), "verification_pooled": pooled, "_pred": pred}
        if tuning is not None and "verification" in run and tuple(tuning.get("seas", ())) == ctx.seas:
            rec["reproduces_tuning_json"] = bool(abs(run["verification"]["accuracy"] - pooled["accuracy"]) < 1e-9)
        res[alg] = rec
    return res


# --------------------------------------------------------------------------------------------
# Table 4: the paper's random split of samples vs honest splits
# --------------------------------------------------------------------------------------------

def table4(ctx: Context, alg: str, run: dict) -> dict | None:
    if "regular" not in ctx.seas:
        return None
    reg = ctx.rows.sea == SEA_NAMES.index("regular")
    tr_rows = ctx.rows.take(reg & ~np.isin(ctx.rows.cond, ctx.verif))
    ver_rows = ctx.rows.take(reg & np.isin(ctx.rows.cond, ctx.verif))
    sp = ctx.cfg["splits"]
    hyper, seed = run["best_params"], run["seed"]
    out = {"algorithm": alg, "label": ALGORITHMS[alg], "params": hyper, "seed": seed, "sea": "regular"}
    a, b = data.random_split(len(tr_rows), sp["random_test_fraction"], sp["split_seed"])
    bst = ctx.fit(tr_rows.X[a], tr_rows.y[a], hyper, seed)
    out["random_split"] = {**_summary(tr_rows.y[b], model.predict_state(bst, tr_rows.X[b])),
                           "train_rows": int(a.sum()), "test_rows": int(b.sum()),
                           "test_fraction": sp["random_test_fraction"], "split_seed": sp["split_seed"]}
    a, b = data.time_block_split(tr_rows, sp["val_fraction"])
    bst = ctx.fit(tr_rows.X[a], tr_rows.y[a], hyper, seed)
    out["time_block"] = {**_summary(tr_rows.y[b], model.predict_state(bst, tr_rows.X[b])),
                         "train_rows": int(a.sum()), "test_rows": int(b.sum()), "val_fraction": sp["val_fraction"]}
    bst = ctx.fit(tr_rows.X, tr_rows.y, hyper, seed)
    out["verification"] = {**(_summary(ver_rows.y, model.predict_state(bst, ver_rows.X)) or {}),
                           "train_rows": int(len(tr_rows)), "conditions": ctx.verif}
    return out


# --------------------------------------------------------------------------------------------
# Table 5
# --------------------------------------------------------------------------------------------

def table5(ver: data.Rows, pred, B, seed) -> dict:
    out = {}
    for s_i, sea in enumerate(SEA_NAMES):
        if not (ver.sea == s_i).any():
            continue
        out[sea] = {}
        for cat in (1, 2):
            m = (ver.sea == s_i) & (ver.category == cat)
            if not m.any():
                out[sea][str(cat)] = None
                continue
            r = episode_bootstrap(ver.y[m], pred[m], group=ver.cond[m].astype(int) * 2 + s_i, B=B, seed=seed)
            r["conditions"] = sorted(int(c) for c in np.unique(ver.cond[m]))
            out[sea][str(cat)] = r
    return out


# --------------------------------------------------------------------------------------------
# Tuning comparison
# --------------------------------------------------------------------------------------------

def _paired(a, b):
    from scipy import stats
    a, b = np.asarray(a, float), np.asarray(b, float)
    d = a - b
    r = {"n": int(len(d)), "mean_diff": float(d.mean()) if len(d) else None,
         "median_diff": float(np.median(d)) if len(d) else None, "wilcoxon_p": None, "ttest_p": None}
    if len(d) >= 2:
        if np.allclose(d, 0):
            r["wilcoxon_p"] = r["ttest_p"] = 1.0
        else:
            try:
                r["wilcoxon_p"] = float(stats.wilcoxon(a, b).pvalue)
            except ValueError:
                pass
            if np.std(d) > 1e-12 * max(1.0, float(np.max(np.abs(d)))):   # t undefined for constant differences
                with np.errstate(all="ignore"):
                    p = stats.ttest_rel(a, b).pvalue
                r["ttest_p"] = None if not np.isfinite(p) else float(p)
    return r


def tuning_comparison(tuning: dict | None, n_val: int | None) -> dict | None:
    if tuning is None:
        return None
    runs = tuning["runs"]
    names = [o for o in ALGORITHMS if any(r["optimizer"] == o for r in runs)]
    val = {o: {r["seed"]: r for r in runs if r["optimizer"] == o} for o in names}
    quantities = {"best_validation": lambda r: r["best_validation"],
                  "verification_accuracy": lambda r: r["verification"]["accuracy"],
                  "verification_balanced_accuracy": lambda r: r["verification"]["balanced_accuracy"]}
    per = {}
    for o in names:
        rs = list(val[o].values())
        per[o] = {"seeds": sorted(val[o]), "fits": [r.get("fits") for r in rs]}
        for q, f in quantities.items():
            x = np.array([f(r) for r in rs], float)
            per[o][q] = {"mean": float(x.mean()), "sd": float(x.std(ddof=1)) if len(x) > 1 else None,
                         "values": x.tolist()}
    tests = {}
    for o in names:
        for base in ("random", "xgboost-default"):
            if o == base or base not in val or o == "xgboost-default":
                continue
            seeds = sorted(set(val[o]) & set(val[base]))
            tests[f"{o} vs {base}"] = {q: _paired([f(val[o][s]) for s in seeds], [f(val[base][s]) for s in seeds])
                                       for q, f in quantities.items()}
            tests[f"{o} vs {base}"]["seeds"] = seeds
    curves = {}
    for o in names:
        cs = [r["curve"] for r in val[o].values() if r.get("curve")]
        if cs:
            n = min(len(c) for c in cs)
            a = np.array([c[:n] for c in cs])
            curves[o] = {"mean": a.mean(axis=0).tolist(), "min": a.min(axis=0).tolist(), "max": a.max(axis=0).tolist()}
    opt_means = [per[o]["best_validation"]["mean"] for o in names if o != "xgboost-default"]
    sds = [per[o]["best_validation"]["sd"] for o in names if o != "xgboost-default" and per[o]["best_validation"]["sd"]]
    ps = [t[q][k] for t in tests.values() for q in quantities for k in ("wilcoxon_p", "ttest_p")
          if t[q][k] is not None]
    e = float(np.mean(opt_means)) if opt_means else None
    noise = {"spread_of_optimiser_means": float(max(opt_means) - min(opt_means)) if opt_means else None,
             "mean_seed_sd": float(np.mean(sds)) if sds else None,
             "validation_rows": n_val,
             "binomial_se": float(np.sqrt(e * (1 - e) / n_val)) if (e is not None and n_val) else None,
             "any_p_below_0.05": bool(any(p < 0.05 for p in ps)),
             "min_possible_wilcoxon_p": float(2 / 2 ** len(tuning.get("seeds") or [0] * 5))}
    return {"budget": tuning.get("budget"), "seeds": tuning.get("seeds"), "split": tuning.get("split"),
            "fitness": tuning.get("fitness"), "seas": tuning.get("seas"), "wall_s": tuning.get("wall_s"),
            "verification_conditions": tuning.get("verification_conditions"), "per_optimizer": per,
            "tests": tests, "curves": curves, "noise": noise}


# --------------------------------------------------------------------------------------------
# Headline: the figures the paper reports, and issue 19's targets (configs/targets.toml)
# --------------------------------------------------------------------------------------------

def _fmt(x, nd=3):
    return "—" if x is None else f"{x:.{nd}f}"


def _pc(x, nd=1):
    return "—" if x is None else f"{100 * x:.{nd}f} %"


def headline(R: dict) -> list[dict]:
    """Rows {quantity, paper, ours, target, met}: Tables 4 and 5 beside the paper's (Table 5 is reported
    beside the paper's 0.964 / 0.934, issue 19: no target), and the held-out sea states against issue 19's
    warning and regular-sea targets (R["targets"], configs/targets.toml)."""
    from . import targets
    T = R["targets"]
    H = []
    T4 = R["table4"]
    H.append({"quantity": "accuracy, random 30 % test samples of training conditions (regular seas)",
              "paper": "99.38 %", "ours": _pc(T4["random_split"]["accuracy"], 2) if T4 else "—",
              "target": "—", "met": "—"})
    if T4:
        H.append({"quantity": "same model class, time-blocked split / verification conditions (regular)",
                  "paper": "—", "ours": f"{_pc(T4['time_block']['accuracy'], 2)} / "
                                        f"{_pc(T4['verification'].get('accuracy'), 2)}", "target": "—", "met": "—"})
    for who in R["table5"]:
        T5 = R["table5"][who]
        for cat in ("1", "2"):
            c = T5["seas"].get("regular", {}).get(cat)
            ours = (f"{_fmt(c['mean'])} (bootstrap mean); per-state mean {_fmt(c['point_per_state_mean'])}" if c else "—")
            H.append({"quantity": f"Table 5 mean, category {cat}, regular verification, {T5['label']}",
                      "paper": f"{PAPER['table5'][cat]['mean']:.3f}", "ours": ours,
                      "target": "reported beside the paper's (issue 19)", "met": "—"})
    HO = R["heldout"]

    def got(key, sea="irregular"):
        return ((HO or {}).get("models", {}).get(key) or {}).get(sea)
    for v in ("drive", "motion"):
        g = got(f"states/{v}")
        H.append({"quantity": f"held-out sea states, irregular: balanced accuracy, {v}", "paper": "—",
                  "ours": _fmt(g and g["balanced_accuracy"]), "target": "—", "met": "—"})
    for key, mru in (("horizon/drive", False), ("horizon/motion", True)):
        g = got(key)
        w = targets.warned_at_ceiling(g and g["episodes"], mru, T)
        H.append({"quantity": f"held-out sea states, irregular, {MODEL_LABELS[key]}: full events warned ahead",
                  "paper": "—", "ours": w["ours"], "target": w["target"], "met": w["met"]})
    g = got("states/motion", "regular")
    r = targets.regular_states_mru(g and g["per_state_recall"], T)
    H.append({"quantity": f"held-out sea states, regular, {MODEL_LABELS['states/motion']}", "paper": "—",
              "ours": r["ours"], "target": r["target"], "met": r["met"]})
    return H
