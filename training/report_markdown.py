"""`propvent evaluate`'s report as markdown (reports/evaluation.md): one function per section, each
from the evaluation's numbers (the dict also written as evaluation.json), nothing computed here."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .eval_tables import ALGORITHMS, PAPER, SEA_NAMES, MODEL_LABELS

def _f(x, nd=3):
    if x is None or (isinstance(x, float) and not np.isfinite(x)):
        return "—"
    return f"{x:.{nd}f}"


def _pct(x, nd=1):
    return "—" if x is None else f"{100 * x:.{nd}f} %"


def _table(header, rows) -> str:
    from ..core import markdown
    return markdown.table(header, rows)


def _p(x):
    return "—" if x is None else (f"{x:.3f}" if x >= 0.001 else f"{x:.1e}")


def section_intro(R: dict) -> list[str]:
    L: list[str] = []
    add = L.append
    add("# propvent evaluation: the paper's results beside ours\n")
    add(f"Produced by `{R['command']}` on {R['created']} ({R['wall_s']:.0f} s wall, {R['host']}). "
        f"Numbers in evaluation.json; figures beside this file.\n")
    add(f"Model `{R['model']['path']}` (hyperparameters from {R['model']['hyperparameter_source']}). "
        f"Seas {', '.join(R['seas'])}; verification conditions {R['verification_conditions']} "
        f"(held out of every fit and every selection; rule of propvent.training.data.verification_conditions).")
    for w in R["warnings"]:
        add(f"\n**Warning:** {w}")
    add("")
    cats = R["categories"]
    add("Verification conditions and their category in each sea (category = maximum ventilation level in that "
        "sea: 1 full occurs, 2 only partial, 3 none):\n")
    add(_table(["condition"] + [f"{s} seas" for s in cats],
               [[c] + [cats[s].get(str(c), "—") for s in cats] for c in R["verification_conditions"]]))
    add("")
    return L


def section_headline(R: dict) -> list[str]:
    L: list[str] = []
    add = L.append
    H = R["headline"]
    add("## Headline\n")
    add(_table(["quantity", "paper", "ours", "target", "met"],
               [[h["quantity"], h["paper"], h["ours"], h["target"], h["met"]] for h in H]))
    add("")
    return L


def section_table3(R: dict) -> list[str]:
    L: list[str] = []
    add = L.append
    add("## Table 3: MAPE, MSE, MAE on the verification conditions\n")
    add("Labels 1..4 treated as numbers, as the paper does (MAPE in %; the paper prints MAPE as a fraction, "
        "e.g. 0.045, shown here as 4.5 %). *Algorithm X* = XGBoost refitted on all training rows "
        f"(training conditions, seas {', '.join(R['seas'])}) with the configuration of X's run with the lowest "
        "validation fitness over its seeds, and the class weighting the tuning scored every configuration with "
        f"({R.get('refit_class_weighting', 'none')}); verification data chose nothing. Accuracy added for reading.\n")
    for sea in R["table3"]:
        for cat in ("1", "2"):
            rows = []
            for alg, r in R["table3"][sea].items():
                s = r.get(cat)
                pap = PAPER["table3"][cat].get(alg) if sea == "regular" else None
                rows.append([ALGORITHMS[alg],
                             _f(s["MAPE"], 2) if s else "—", pap and f"{pap[0]:.1f}" or "—",
                             _f(s["MSE"]) if s else "—", pap and f"{pap[1]:.3f}" or "—",
                             _f(s["MAE"]) if s else "—", pap and f"{pap[2]:.3f}" or "—",
                             _f(s["accuracy"]) if s else "—", s["n"] if s else 0])
            conds = next((r[cat]["conditions"] for r in R["table3"][sea].values() if r.get(cat)), None)
            title = f"**{sea.capitalize()} seas, category {cat}**" + (f" (condition {', '.join(map(str, conds))})"
                                                                      if conds else "")
            add(title + ("" if sea == "regular" else " — the paper has no irregular-sea results") + "\n")
            if conds is None:
                add(f"No verification condition has category {cat} in {sea} seas.\n")
                continue
            add(_table(["algorithm", "MAPE %", "paper", "MSE", "paper", "MAE", "paper", "accuracy", "rows"], rows))
            add("")
    add("Selected configurations (run with lowest validation fitness per algorithm):\n")
    add(_table(["algorithm", "seed", "validation fitness", "params", "refit reproduces tuning.json"],
               [[r["label"], r["seed"], _f(r["best_validation"], 4),
                 "`" + json.dumps({k: (round(v, 3) if isinstance(v, float) else v) for k, v in r["params"].items()}) + "`",
                 {True: "yes", False: "no", None: "n/a"}[r.get("reproduces_tuning_json")]]
                for r in R["algorithms"].values()]))
    add("")
    return L


def section_table4(R: dict) -> list[str]:
    L: list[str] = []
    add = L.append
    T4 = R["table4"]
    add("## Table 4: the paper's random split of samples, and honest splits\n")
    if T4 is None:
        add("Not computed: needs regular-sea data.\n")
    else:
        rs = T4["random_split"]
        add(f"{T4['label']} (seed {T4['seed']}) trained on a random {100 * (1 - rs['test_fraction']):.0f} % of the "
            f"rows of the training conditions in regular seas ({rs['train_rows']} rows; paper {PAPER['table4']['train']}), "
            f"tested on the other {100 * rs['test_fraction']:.0f} % ({rs['test_rows']} rows; paper {PAPER['table4']['test']}).\n")
        pc = PAPER["table4"]["confusion"]
        rows = []
        for i in range(4):
            row = rs["confusion"][i]
            rec = rs["per_state_recall"][str(i + 1)]
            rows.append([f"true {i + 1}"] + [f"{row[j]} ({pc[i][j]})" for j in range(4)]
                        + [f"{sum(row)} ({sum(pc[i])})", f"{_pct(rec)} ({PAPER['table4']['per_state_pct'][i]} %)"])
        add(_table(["ours (paper)", "pred 1", "pred 2", "pred 3", "pred 4", "total", "accuracy"], rows))
        add(f"\nTotal accuracy **{_pct(rs['accuracy'], 2)}** (paper {PAPER['table4']['accuracy_pct']} %). The paper's "
            "printed matrix lost a digit of each diagonal entry (\"507\" for 5074); its diagonal here is rebuilt from "
            "the row totals and per-state accuracies, which gives exactly 6261/6300 = 99.38 %.\n")
        add("A random split of samples is optimistic: the rows are a time series sampled at "
            f"{R['row_rate']:g} Hz, so almost every test row has a training row a fraction of a second away "
            "(same condition, same wave, same episode) on the other side of the split, and the model is scored on "
            "near-copies of what it was trained on. The time-blocked split (last "
            f"{100 * T4['time_block']['val_fraction']:.0f} % of each training stream held out) and the unseen "
            "verification conditions measure generalisation instead:\n")
        rows = []
        for key, name in (("random_split", "random 70/30 of samples (paper)"),
                          ("time_block", "time-blocked, training conditions"),
                          ("verification", f"verification conditions {T4['verification'].get('conditions')}")):
            s = T4[key]
            if not s or "accuracy" not in s:
                rows.append([name, "—", "—", "—", "—", "—", "—", "—"])
                continue
            rows.append([name, s["n"], _pct(s["accuracy"], 2), _f(s["balanced_accuracy"]), _f(s["macro_f1"])]
                        + [_f(s["per_state_recall"][str(k)]) for k in (2, 3, 4)])
        add(_table(["evaluation (regular seas)", "test rows", "accuracy", "balanced acc.", "macro-F1",
                    "recall 2", "recall 3", "recall 4"], rows))
        add("")
    return L


def section_table5(R: dict) -> list[str]:
    L: list[str] = []
    add = L.append
    add("## Table 5: accuracy over states 2-4 on verification data, with intervals\n")
    add(f"Block bootstrap over ventilation episodes (maximal runs of rows whose true state is not 1, within one "
        f"condition and sea): each of B = {R['bootstrap']['B']} replicates (seed {R['bootstrap']['seed']}) "
        "resamples whole episodes with replacement; the statistic is the accuracy over the rows of states 2-4 "
        "(state 1 excluded as in the paper); percentile intervals. Resampling single rows would treat the "
        "strongly correlated rows of one episode as independent and make the intervals far too narrow. "
        "The point value *mean of per-state accuracies over states 2-4 present* is the paper's kind of number "
        "and the one the targets use.\n")
    for who, T in R["table5"].items():
        add(f"**{T['label']}**\n")
        header = ["", "paper cat. 1", "paper cat. 2"]
        cols = []
        for sea in T["seas"]:
            for cat in ("1", "2"):
                header.append(f"{sea} cat. {cat}")
                cols.append(T["seas"][sea].get(cat))
        p1, p2 = PAPER["table5"]["1"], PAPER["table5"]["2"]

        def row(name, f, pv1, pv2):
            return [name, pv1, pv2] + [f(c) if c else "no condition" for c in cols]
        rows = [row("per-state mean, states 2-4 (point)", lambda c: _f(c["point_per_state_mean"]), "—", "—"),
                row("pooled accuracy, states 2-4 (point)", lambda c: _f(c["point"]), "—", "—"),
                row("bootstrap mean", lambda c: _f(c["mean"]), f"{p1['mean']:.3f}", f"{p2['mean']:.3f}"),
                row("bootstrap sd", lambda c: _f(c["sd"]), f"{p1['sd']:.3f}", f"{p2['sd']:.3f}")]
        for lv in ("90", "95", "99"):
            rows.append(row(f"{lv} % interval", lambda c, lv=lv: (f"[{c['ci'][lv][0]:.3f}, {c['ci'][lv][1]:.3f}]"
                                                                  if c["ci"] else "—"),
                            f"[{p1[lv][0]:.3f}, {p1[lv][1]:.3f}]", f"[{p2[lv][0]:.3f}, {p2[lv][1]:.3f}]"))
        rows.append(row("episodes / state 2-4 rows", lambda c: f"{c['n_episodes']} / {c['n_rows']}", "—", "—"))
        rows.append(row("conditions", lambda c: ", ".join(map(str, c["conditions"])), "one of 5, 26, 31",
                        "one of 5, 26, 31"))
        rows.append(row("per-state accuracy 2 / 3 / 4",
                        lambda c: " / ".join(_f(c["per_state"].get(s), 2) for s in ("2", "3", "4")), "—", "—"))
        add(_table(header, rows))
        add("")
    pv = R["paper_verification"]
    add("The paper holds out conditions " + ", ".join(map(str, pv)) + " (one per category, which is which not "
        "stated); in our plant their categories are " + "; ".join(
            f"{sea}: " + ", ".join(f"{c} → {R['categories'][sea].get(str(c), '—')}" for c in pv) for sea in R["categories"])
        + ". Where a paper condition lacks the needed category here, the rule takes the highest-numbered "
        "condition of that category instead (the table at the top).\n")
    return L


def section_figures(R: dict) -> list[str]:
    L: list[str] = []
    add = L.append
    add("## Figures 10 and 11: per-state accuracy per algorithm on verification data\n")
    sh = PAPER["verification_state_share_pct"]
    for cat, fig in (("1", "fig10_category1.png"), ("2", "fig11_category2.png")):
        add(f"![category {cat}]({fig})\n")
        rows = []
        for sea in R["table3"]:
            s = next((r.get(cat) for r in R["table3"][sea].values() if r.get(cat)), None)
            if s:
                rows.append([f"ours, {sea} seas"] + [_pct(s["state_share"][str(k)]) for k in (1, 2, 3, 4)])
        rows.append(["paper"] + [f"{v} %" for v in sh[cat]])
        add(f"State shares, category {cat} verification data:\n")
        add(_table(["", "state 1", "state 2", "state 3", "state 4"], rows))
        add("")
        rows = []
        for sea in R["table3"]:
            for alg, r in R["table3"][sea].items():
                s = r.get(cat)
                if s:
                    rows.append([sea, ALGORITHMS[alg]] + [_f(s["per_state_recall"][str(k)]) for k in (1, 2, 3, 4)]
                                + [_f(s["accuracy"]), _f(s["states24_mean"])])
        if rows:
            add(_table(["sea", "algorithm", "state 1", "state 2", "state 3", "state 4", "total", "mean 2-4"], rows))
            add("")
    return L


def section_shipped_model(R: dict) -> list[str]:
    L: list[str] = []
    add = L.append
    add("## The shipped model on verification conditions\n")
    add(f"`{R['model']['path']}` as shipped (no refit): balanced accuracy, macro-F1 and per-state recall.\n")
    rows = []
    for sea, s in R["model_verification"].items():
        for cat, v in s.items():
            if v:
                rows.append([sea, cat if cat == "all" else f"cat. {cat}", ", ".join(map(str, v.get("conditions", [])))
                             if cat != "all" else ", ".join(map(str, R["verification_conditions"])), v["n"],
                             _f(v["accuracy"]), _f(v["balanced_accuracy"]), _f(v["macro_f1"])]
                            + [_f(v["per_state_recall"][str(k)]) for k in (1, 2, 3, 4)])
    add(_table(["sea", "category", "conditions", "rows", "accuracy", "balanced acc.", "macro-F1",
                "recall 1", "recall 2", "recall 3", "recall 4"], rows))
    add("")
    return L


def section_tuning(R: dict) -> list[str]:
    L: list[str] = []
    add = L.append
    C = R["tuning"]
    add("## Tuning comparison\n")
    if C is None:
        add(f"No tuning file ({R['tuning_path']} not found): only XGBoost defaults were evaluated.\n")
    else:
        nz = C["noise"]
        add(f"From `{R['tuning_path']}`: budget **{C['budget']} fits per run**, seeds {C['seeds']}, validation split "
            f"`{C['split']}` inside the training conditions, fitness `{C['fitness']}`, seas {C['seas']}. Mean and sd "
            "over seeds; verification scores (pooled over the verification conditions of both seas) are shown, "
            "never used to choose.\n")
        rows = []
        for o, p in C["per_optimizer"].items():
            rows.append([ALGORITHMS[o], len(p["seeds"])] + [
                f"{_f(p[q]['mean'], 4)} ± {_f(p[q]['sd'], 4)}" for q in
                ("best_validation", "verification_accuracy", "verification_balanced_accuracy")])
        add(_table(["algorithm", "seeds", "best validation fitness", "verification accuracy",
                    "verification balanced acc."], rows))
        add("\nPaired tests across seeds (same seed = same pair; p-values two-sided; diff = algorithm − baseline, "
            "lower validation fitness is better, higher accuracy is better):\n")
        rows = []
        for name, t in C["tests"].items():
            for q, lab in (("best_validation", "validation fitness"), ("verification_accuracy", "verif. accuracy"),
                           ("verification_balanced_accuracy", "verif. balanced acc.")):
                rows.append([name, lab, t[q]["n"], _f(t[q]["mean_diff"], 4), _p(t[q]["wilcoxon_p"]), _p(t[q]["ttest_p"])])
        add(_table(["comparison", "quantity", "pairs", "mean diff", "Wilcoxon p", "paired t p"], rows))
        add("\n(— : test undefined, e.g. the same difference on every seed leaves the t-test no variance.)\n")
        add("![convergence](tuning_convergence.png)\n")
        verdict = (f"Spread of the optimisers' mean best validation fitness: {_f(nz['spread_of_optimiser_means'], 4)}; "
                   f"typical sd over seeds: {_f(nz['mean_seed_sd'], 4)}")
        if nz["binomial_se"]:
            verdict += (f"; binomial standard error of one validation error on {nz['validation_rows']} rows: "
                        f"{_f(nz['binomial_se'], 4)} (a lower bound, the rows are autocorrelated)")
        verdict += ". "
        if nz["any_p_below_0.05"]:
            verdict += ("Some paired differences reach p < 0.05 (see the table); with this few seeds and many "
                        "comparisons, treat single p-values with care.")
        else:
            verdict += ("No paired difference reaches p < 0.05: the optimisers are indistinguishable within the "
                        "seed-to-seed noise at this budget - a finding, not a failure.")
        verdict += (f" With {len(C['seeds'] or [])} seeds the two-sided Wilcoxon test cannot go below "
                    f"p = {nz['min_possible_wilcoxon_p']:.4f}.")
        add(verdict + "\n")
    return L


def section_heldout(R: dict) -> list[str]:
    L: list[str] = []
    add = L.append
    add("## Held-out sea states: every feature set, both triggers, and the past-truth oracle\n")
    HO = R["heldout"]
    if HO is None:
        add("Not run (`--no-heldout`).\n")
    else:
        add(f"Sea states (period, Hs) in folds of {R['heldout_per_fold']}, each fold held out at both winds and in both "
            f"seas; hyperparameters and class weighting of the shipped model ({HO['class_weighting']}); the horizon "
            f"trigger's threshold chosen per fold on an inner time-blocked validation of the training folds "
            f"(false-alarm budget {R['targets']['calm']['false_alarms_per_min']}/min); scores pooled over the held-out "
            f"rows from {HO['scored_from_s']:g} s into each stream (this section ran {HO['wall_s']:.0f} s). Warning: predicted state 2 or 3 "
            f"(4-state rule) or p(full within H) >= threshold (trigger). Lead: time from the start of a warning that "
            f"stands until full ventilation begins (training/episodes.py).\n")
        rows = []
        for key, m in HO["models"].items():
            for sea in SEA_NAMES:
                s_ = m.get(sea)
                if not s_:
                    continue
                e, r = s_["episodes"], s_["per_state_recall"]
                kind = key.split("/")[0]
                rows.append([MODEL_LABELS.get(key, key), sea,
                             _f(s_["balanced_accuracy"]) if kind == "states" else "—",
                             _f(r["2"], 2) if kind == "states" else "—", _f(r["4"], 2) if kind == "states" else "—",
                             e["full_events"], _pct(e["warned_0_5s"], 0), _pct(e["warned_1s"], 0),
                             _f(e["median_lead_s"], 2), _f(e["false_alarms_per_min"], 3),
                             _f(e["episode_starts"]["balanced_2v4"], 2) if kind == "states" else "—",
                             _f(e["tail_recall_4"], 2) if kind == "states" else "—"])
        add(_table(["model", "sea", "balanced acc.", "recall 2", "recall 4", "full events", "warned >= 0.5 s",
                    "warned >= 1 s", "median lead s", "false alarms / min", "2 vs 4 at episode start",
                    "recovery tail: recall 4"], rows))
        th = {k: v.get("thresholds_per_fold") for k, v in HO["models"].items() if v.get("thresholds_per_fold")}
        if th:
            add("\nHorizon thresholds chosen per fold: " + "; ".join(f"{MODEL_LABELS.get(k, k)} {v}" for k, v in th.items())
                + " (0.99: no candidate met the false-alarm budget on validation).\n")
        add("")
    return L


def section_reproduce(R: dict) -> list[str]:
    L: list[str] = []
    add = L.append
    add("---\nReproduce: `" + R["command"] + "`. Fits seeded (each algorithm with its tuning run's seed; "
        "bootstrap seed given above); XGBoost `hist` is deterministic for a fixed thread count.\n")
    return L


SECTIONS = (section_intro, section_headline, section_table3, section_table4, section_table5, section_figures,
            section_shipped_model, section_tuning, section_heldout, section_reproduce)


def write_markdown(R: dict, path: Path):
    L = [line for section in SECTIONS for line in section(R)]
    path.write_text("\n".join(L))
