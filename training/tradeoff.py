"""The switch's trade-off curve (issue 19 item 5), written by `propvent evaluate --tradeoff`: for the
shipped P(full within tau) trigger of each feature set, ineffective switches per full event against missed
full events, and lead time, over the trigger's threshold and tau, with the configured operating point
(configs/strategy.toml [operating_point]) marked. Validation split only (training/broad.py: the split every
choice is made on); the test split is never read here.

tau of the shipped trigger: the shipped model itself; the other taus of [operating_point] taus: refitted on
the train split exactly as training/broad.py trigger_choice fits its candidates (broad.trigger_fit, the
shipped trigger's hyperparameters). The curve's points are broad.tradeoff_curve's, the thresholds
broad.threshold_candidates': one implementation for the choice and this report."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from . import broad, targets

VARIANTS = ("forecast", "motion_forecast")
LABELS = {"forecast": "drive only (current + speed)", "motion_forecast": "drive + MRU"}


def compute(root: Path, variant: str, nthread: int = 1, progress=print) -> dict:
    """The curve of one feature set's shipped trigger on the validation split."""
    from ..chain.model_file import load_model, settings_for, shipped_name
    from . import data, model
    _, sman, _ = load_model(shipped_name("states", variant))
    settings = settings_for(sman)
    tb, tman, tpath = load_model(shipped_name("horizon", variant), settings)
    trig = tman["trigger"]
    tau0, thr0 = float(trig["horizon_s"]), float(trig["threshold"])
    op = broad.operating_config()
    cands = broad.threshold_candidates(op)
    va, _ = broad.load_split(root, "validation", settings)
    tr = None
    curves = []
    for tau in [float(x) for x in op["taus"]]:
        if tau == tau0:
            b, source = tb, f"the shipped trigger {Path(tpath).name}"
        else:
            if tr is None:
                tr, _ = broad.load_split(root, "train", settings)
            b = broad.trigger_fit(tr, tau, data.training_config(), tman["hyperparameters"], nthread)
            source = "refitted on the train split as training/broad.py trigger_choice does"
        p = model.predict_proba(b, va.X)[:, 1]
        curve = broad.tradeoff_curve(va.y, p, va.t, va.group(), cands)
        curves.append({"tau_s": tau, "model": source, "points": curve})
        progress(f"tradeoff {variant}: tau {tau:g} s done ({len(curve)} thresholds)")
    shipped = next(c for c in curves if c["tau_s"] == tau0)
    point = next(q for q in shipped["points"] if abs(q["threshold"] - thr0) < 1e-9)
    T = targets.load()
    return {"variant": variant, "label": LABELS.get(variant, variant), "rows": len(va),
            "sea_states": int(len(np.unique(va.group()))), "split": "validation",
            "operating_point": {"tau_s": tau0, "threshold": thr0, "rule": (
                f"the most full events warned >= 0.5 s at <= {op['false_alarms_per_min']:g} false alarms per minute of "
                "clean water (configs/strategy.toml [operating_point], training/broad.py trigger_choice)"),
                **point, "manifest_validation": trig.get("validation")},
            "target_ceiling": {"false_alarms_per_min": T["warning"]["false_alarms_per_min"],
                               "warned": T["warning"]["warned_mru" if "motion" in variant else "warned_drive"]},
            "curves": curves}


def render_markdown(res: dict, command: str) -> str:
    """One section per feature set: the operating point, then a table per tau (every 5th threshold and the
    operating point's)."""
    f = lambda x, nd=2: "-" if x is None else f"{x:.{nd}f}"        # noqa: E731
    pct = lambda x: "-" if x is None else f"{100 * x:.0f} %"        # noqa: E731
    L = ["# The switch's trade-off curve (validation split)", "",
         f"Produced by `{command}`. Open loop on the broad validation sea states (configs/training.toml [broad]; "
         "every choice is made on them, nothing here is a test score): a warning is P(full within tau) >= threshold; "
         "every warning run is a switch, one without full ventilation is ineffective; a full event unwarned at its onset "
         "is missed; lead: from the start of the warning to the onset (training/episodes.py). Numbers in tradeoff.json"
         + ("; figure tradeoff.png." if res.get("figure") else "."), ""]
    for v, r in res["variants"].items():
        o = r["operating_point"]
        L += [f"## {r['label']}", "",
              f"{r['rows']} rows, {r['sea_states']} sea-state streams. **Operating point**: tau {o['tau_s']:g} s, "
              f"threshold {o['threshold']:g} ({o['rule']}): {pct(o['missed'])} of {o['full_events']} full events missed, "
              f"{f(o['ineffective_per_full_event'])} ineffective switches per full event, warned >= 0.5 s "
              f"{pct(o['warned_0_5s'])}, >= 1 s {pct(o['warned_1s'])}, median lead {f(o['median_lead_warned_s'])} s, "
              f"{f(o['false_alarms_per_min'])} false alarms / min.", ""]
        for c in r["curves"]:
            mark = c["tau_s"] == o["tau_s"]
            L += [f"tau {c['tau_s']:g} s ({c['model']}):", "",
                  "| threshold | missed | ineffective / full event | warned >= 0.5 s | warned >= 1 s | median lead s | "
                  "false alarms / min |", "|---|---|---|---|---|---|---|"]
            for q in c["points"]:
                op = mark and abs(q["threshold"] - o["threshold"]) < 1e-9
                if not op and round(q["threshold"] * 100) % 5:
                    continue
                L.append(f"| {'**' + format(q['threshold'], 'g') + '** (operating point)' if op else format(q['threshold'], 'g')} "
                         f"| {pct(q['missed'])} | {f(q['ineffective_per_full_event'])} | {pct(q['warned_0_5s'])} | "
                         f"{pct(q['warned_1s'])} | {f(q['median_lead_warned_s'])} | {f(q['false_alarms_per_min'])} |")
            L.append("")
    return "\n".join(L) + "\n"


def figure(res: dict, path: Path) -> bool:
    """Per feature set: ineffective switches per full event, and median lead, against missed full events,
    one line per tau, the operating point marked. False without matplotlib."""
    from . import figures
    try:
        plt = figures.plt()
    except RuntimeError:
        return False
    vs = list(res["variants"].values())
    fig, axes = plt.subplots(2, len(vs), figsize=(6 * len(vs), 7.5), squeeze=False)
    for j, r in enumerate(vs):
        o = r["operating_point"]
        for c in r["curves"]:
            pts = [q for q in c["points"] if q["missed"] is not None]
            x = [q["missed"] for q in pts]
            axes[0, j].plot(x, [q["ineffective_per_full_event"] for q in pts], label=f"tau {c['tau_s']:g} s")
            axes[1, j].plot(x, [np.nan if q["median_lead_warned_s"] is None else q["median_lead_warned_s"] for q in pts],
                            label=f"tau {c['tau_s']:g} s")
        for i, key in ((0, "ineffective_per_full_event"), (1, "median_lead_warned_s")):
            axes[i, j].plot([o["missed"]], [o[key]], "k*", ms=13, label=f"operating point (tau {o['tau_s']:g} s, "
                                                                           f"threshold {o['threshold']:g})")
            axes[i, j].grid(alpha=0.3)
            axes[i, j].set_xlabel("missed full events (share)")
        axes[0, j].set_yscale("symlog", linthresh=1.0)
        axes[0, j].set_ylabel("ineffective switches per full event")
        axes[1, j].set_ylabel("median lead of warned events [s]")
        axes[0, j].set_title(f"{r['label']}: validation, {r['operating_point']['full_events']} full events", fontsize=10)
        axes[0, j].legend(fontsize=7)
    fig.suptitle("P(full within tau) >= threshold over the threshold, per tau (open loop)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def write(root: Path, out: Path, variants=VARIANTS, nthread: int = 1, command: str = "propvent evaluate --tradeoff") -> dict:
    """tradeoff.json, tradeoff.md (and tradeoff.png with matplotlib) in `out`."""
    res = {"kind": "propvent-tradeoff", "command": command, "root": str(root),
           "variants": {v: compute(root, v, nthread) for v in variants}}
    out.mkdir(parents=True, exist_ok=True)
    res["figure"] = "tradeoff.png" if figure(res, out / "tradeoff.png") else None
    (out / "tradeoff.json").write_text(json.dumps(res, indent=1))
    (out / "tradeoff.md").write_text(render_markdown(res, command))
    return res
