"""The closed-loop evaluation's aggregation and tables (reports/control_eval.md): counts summed and
continuous metrics averaged over runs, the three targets, the tables per sea, the transition-time
sweep and the adverse modes compared. The runs are training/closed_loop.py's."""
from __future__ import annotations

import math

import numpy as np

from ..core import markdown
from .closed_loop import COUNT_KEYS, MEAN_KEYS, SEAS, _median


def aggregate(results: list[dict]) -> dict:
    """Counts summed, continuous metrics averaged over the given runs, lead/lag medians pooled over events."""
    if not results:
        return {"runs": 0}
    a = {"runs": len(results)}
    for k in COUNT_KEYS:
        a[k] = int(sum(r[k] for r in results))
    for k in MEAN_KEYS:
        v = [r[k] for r in results if r.get(k) is not None]
        a[k] = float(np.mean(v)) if v else None
    a["overshoot_max_pct"] = float(max(r["overshoot_pct"] for r in results))
    a["adverse_share"] = float(np.mean([r["adverse_share"] for r in results]))
    lead = [x for r in results for x in r["lead_s"]]
    lag = [x for r in results for x in r["lag_s"]]
    a["median_lead_s"], a["n_lead"] = _median(lead), len(lead)
    a["median_lag_s"], a["n_lag"] = _median(lag), len(lag)
    return a


def summarise(results: list[dict]) -> dict:
    """{sea: {"all": {strategy: agg}, "full": {strategy: agg}}}; "full" = runs whose condition had at
    least one full-ventilation event in the evaluation window (the same set for every strategy)."""
    out = {}
    for sea in SEAS:
        rs = [r for r in results if r["sea"] == sea]
        if not rs:
            continue
        full_keys = {(r["condition"], r["seed"]) for r in rs if r["full_events"] > 0}
        strategies = list(dict.fromkeys(r["strategy"] for r in rs))   # in the order they ran
        out[sea] = {
            "all": {s: aggregate([r for r in rs if r["strategy"] == s]) for s in strategies},
            "full": {s: aggregate([r for r in rs if r["strategy"] == s and (r["condition"], r["seed"]) in full_keys])
                     for s in strategies},
            "full_conditions": sorted({c for c, _ in full_keys}),
        }
    return out


def targets(summary_sea: dict) -> list[dict]:
    """The three targets (issue 4, kept in issue 9) for every switching candidate of one sea model:
    predict and horizon in each feature set. None where a strategy needed for a target was not run."""
    al, fu = summary_sea["all"], summary_sea["full"]
    out = []
    for cand in [s for s in al if s.split("+")[0] in ("predict", "horizon")]:
        if "identify" in al:
            i, p = al["identify"]["ineffective"], al[cand]["ineffective"]
            red = (1 - p / i) if i else None
            ok = (red is not None and red >= 0.8) or (i == 0 and p == 0)
            text = (f"identify {i}, {cand} {p} ineffective switches: "
                    + (f"{red * 100:.0f} % fewer" if red is not None else "identify has none"))
            out.append({"key": "ineffective", "strategy": cand, "reached": bool(ok), "identify": i, "candidate": p,
                        "reduction": red, "target": f"{cand}: >= 80 % fewer ineffective switches than identify",
                        "text": text})
        mi, ev = al[cand]["missed"], al[cand]["full_events"]
        out.append({"key": "missed", "strategy": cand, "target": f"{cand}: misses no full-ventilation event",
                    "reached": mi == 0, "missed": mi, "full_events": ev, "text": f"missed {mi} of {ev} full-ventilation events"})
        if cand in fu and "never" in fu and fu["never"].get("runs"):
            sn, sp = fu["never"]["power_sd_pct"], fu[cand]["power_sd_pct"]
            red = 1 - sp / sn
            an, ap = al["never"]["power_sd_pct"], al[cand]["power_sd_pct"]
            out.append({"key": "power_sd", "strategy": cand, "reached": red >= 0.3, "never": sn, "candidate": sp,
                        "target": f"{cand}: power-fluctuation sd >= 30 % below never (runs with full ventilation)",
                        "reduction": red, "reduction_all_runs": 1 - ap / an,
                        "text": (f"sd {sn:.2f} -> {sp:.2f} % of rated: {red * 100:.0f} % lower "
                                 f"(over all runs {an:.2f} -> {ap:.2f}: {(1 - ap / an) * 100:.0f} %)")})
        else:
            out.append({"key": "power_sd", "strategy": cand, "reached": None,
                        "target": f"{cand}: power-fluctuation sd >= 30 % below never (runs with full ventilation)",
                        "text": "no run with full ventilation, or `never` not run"})
    return out


def _fmt(v, nd=2):
    if v is None:
        return "-"
    if isinstance(v, float) and math.isnan(v):
        return "-"
    return f"{v:.{nd}f}" if isinstance(v, float) else str(v)


COLUMNS = (("runs", "runs", 0), ("full_events", "full events", 0), ("switches", "switches", 0),
           ("ineffective", "ineffective", 0), ("late", "late", 0), ("missed", "missed", 0),
           ("prearmed", "pre-armed", 0), ("median_lead_s", "median lead s", 2), ("median_lag_s", "median lag s", 2),
           ("adverse_share", "adverse share", 3), ("power_sd_pct", "P sd %", 2), ("power_ptp_pct", "P p-p %", 1),
           ("overshoot_pct", "overshoot %", 2), ("overshoot_max_pct", "overshoot max %", 2),
           ("thrust_kN", "thrust kN", 1), ("power_mean_pct", "P mean %", 2), ("speed_kn", "speed kn", 3))


def _table(agg: dict) -> list[str]:
    rows = [[s] + [_fmt(a.get(k), nd) for k, _, nd in COLUMNS] for s, a in agg.items() if a.get("runs")]
    return markdown.table(["strategy"] + [c[1] for c in COLUMNS], rows, "l" + "r" * len(COLUMNS)).splitlines()


def render_markdown(summary: dict, meta: dict) -> str:
    L = ["# Closed-loop control evaluation", "",
         f"Conditions `{meta['conditions']}`, seeds {meta['seeds']}, {meta['duration']:g} s per run "
         f"(the first {meta['warmup']:g} s not counted), {meta['rate']:g} Hz, decisions applied at the next "
         f"{meta['block']}-sample block boundary (<= {meta['block'] / meta['rate'] * 1e3:g} ms delay). "
         f"Model `{meta['model']}`"
         + (f"; an MRU feature set with `{meta['backup']}` beside it, deciding until the MRU model is warm (as the "
            f"live monitor)" if meta.get("backup") else "") + f". Wall time {meta['wall_s']:.0f} s.", "",
         "Counts are summed and continuous metrics averaged over conditions and seeds; lead/lag medians "
         "pooled over events. Definitions: training/control_eval.py docstring (switch = normal->adverse; "
         "ineffective = adverse episode without full ventilation; late = full-ventilation onset with the "
         "controller blend lam < 1; missed = full-ventilation event without any adverse command during it; "
         "lead = onset minus switch-on within the same ventilation episode; P = motor power / rated).", ""]
    for key, what in (("cost_s_per_sim_s", "wall"), ("cpu_s_per_sim_s", "CPU")):
        if meta.get(key):
            L.append(f"Cost, {what} s per simulated s of one run of all {meta.get('n_conditions', '?')} conditions: "
                     + "; ".join(f"{sea} " + ", ".join(f"{k} {v:.2f}" for k, v in d.items())
                                 for sea, d in meta[key].items()) + ".")
    L.append("")
    for sea, s in summary.items():
        L += [f"## {sea} sea", "", "All runs:", ""] + _table(s["all"]) + [""]
        L += [f"Runs with full ventilation (conditions {s['full_conditions'] or 'none'}):", ""]
        L += _table(s["full"]) + [""]
        L += ["Targets:", ""]
        for t in targets(s):
            mark = {True: "reached", False: "NOT reached", None: "not evaluable"}[t["reached"]]
            L.append(f"- {t['target']}: **{mark}** ({t['text']})")
        L.append("")
    return "\n".join(L)


def sweep_table(results: list[dict]) -> list[str]:
    """Per sea and strategy: ineffective switches, missed events and power sd against transition_time."""
    rows = []
    for sea in SEAS:
        for T in sorted({r["transition_time"] for r in results}):
            s = summarise([r for r in results if r["sea"] == sea and r["transition_time"] == T]).get(sea)
            if not s:
                continue
            for name, a in s["all"].items():
                f = s["full"].get(name, {})
                rows.append([sea, name, f"{T:g}", a["switches"], a["ineffective"], f"{a['missed']} / {a['full_events']}",
                             _fmt(f.get("power_sd_pct"))])
    return markdown.table(["sea", "strategy", "transition time s", "switches", "ineffective", "missed / full events",
                           "P sd % (runs with full)"], rows, "llrrrrr").splitlines()


ADVERSE_COLUMNS = (("switches", "switches", 0), ("ineffective", "ineffective", 0), ("missed", "missed", 0),
                   ("full_events", "full events", 0), ("full_share", "full-vent. share", 4),
                   ("adverse_share", "adverse share", 3), ("power_sd_pct", "P sd %", 2),
                   ("power_ptp_pct", "P p-p %", 1), ("overshoot_pct", "overshoot %", 2),
                   ("overshoot_max_pct", "overshoot max %", 2), ("speed_sd_pct", "speed sd %", 2),
                   ("torque_sd_pct", "torque sd %", 2), ("torque_travel_per_min", "torque travel /min", 2),
                   ("thrust_kN", "thrust kN", 1), ("power_mean_pct", "P mean %", 2), ("speed_kn", "speed kn", 3))


def adverse_table(results: list[dict]) -> list[str]:
    """Per sea and strategy, one row per adverse mode (configs/plant.toml [control] adverse), over all
    runs: what the grid (power) and the shaft (speed, torque, wear proxy) see, and the switching counts."""
    rows = []
    modes = list(dict.fromkeys(r.get("adverse", "power") for r in results))
    for sea in SEAS:
        per = {a: summarise([r for r in results if r["sea"] == sea and r.get("adverse", "power") == a]).get(sea)
               for a in modes}
        if not any(per.values()):
            continue
        strategies = list(dict.fromkeys(s for v in per.values() if v for s in v["all"]))
        for name in strategies:
            for a in modes:
                ag = (per[a] or {}).get("all", {}).get(name)
                if ag and ag.get("runs"):
                    rows.append([sea, name, a, *(_fmt(ag.get(k), nd) for k, _, nd in ADVERSE_COLUMNS)])
    return markdown.table(["sea", "strategy", "adverse mode", *(c[1] for c in ADVERSE_COLUMNS)], rows,
                          "lll" + "r" * len(ADVERSE_COLUMNS)).splitlines()
