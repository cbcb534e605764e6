"""Issue 19's targets, from the one place that holds them (configs/targets.toml), and the verdicts the
reports print beside each measured value (`propvent evaluate`, `python -m propvent.training.broad report`).

A verdict is "yes", "no", or "-" (nothing measured, or a figure that is reported without a target)."""
from __future__ import annotations

from ..core import config


def load() -> dict:
    return config.load("targets.toml")


def calm_false_alarm_budget() -> float:
    """False alarms per minute of clean water: the calm-sea target, and the budget the Table 1 horizon
    trigger's threshold is chosen for on validation rows (training/tune.py, training/heldout.py)."""
    return float(load()["calm"]["false_alarms_per_min"])


def verdict(ok: bool | None) -> str:
    return "-" if ok is None else ("yes" if ok else "no")


def at_least(value, target) -> str:
    return verdict(None if value is None else value >= target)


def at_most(value, target) -> str:
    return verdict(None if value is None else value <= target)


def warned_at_ceiling(episode_scores: dict | None, mru: bool, T: dict | None = None) -> dict:
    """Irregular seas: full events warned >= lead_s ahead at <= the false-alarm ceiling, for a warning's
    episode scores (training/episodes.score): {"target", "ours", "met"}."""
    w = (T or load())["warning"]
    share = w["warned_mru"] if mru else w["warned_drive"]
    target = (f">= {100 * share:.0f} % warned >= {w['lead_s']:g} s at <= {w['false_alarms_per_min']:g} false "
              f"alarms / min ({'with the MRU' if mru else 'drive only'})")
    e = episode_scores
    if not e or e.get("warned_0_5s") is None:
        return {"target": target, "ours": "-", "met": "-"}
    fa = e.get("false_alarms_per_min")
    ok = fa is not None and fa <= w["false_alarms_per_min"] and e["warned_0_5s"] >= share
    ours = f"{100 * e['warned_0_5s']:.0f} % at {fa:.2f} / min" if fa is not None else f"{100 * e['warned_0_5s']:.0f} %"
    return {"target": target, "ours": ours, "met": verdict(ok)}


def regular_states_mru(recall: dict | None, T: dict | None = None) -> dict:
    """Regular seas with the MRU: mean recall of states 2-4 and state 1's, against their targets."""
    r = (T or load())["regular"]
    target = f"mean recall 2-4 >= {r['mean_recall_2_4_mru']:g}, state 1 >= {r['recall_1_mru']:g}"
    vals = [recall.get(k) for k in ("2", "3", "4")] if recall else []
    vals = [v for v in vals if v is not None]
    if not vals or recall.get("1") is None:
        return {"target": target, "ours": "-", "met": "-"}
    m = sum(vals) / len(vals)
    return {"target": target, "ours": f"{m:.2f} (state 1 {recall['1']:.3f})",
            "met": verdict(m >= r["mean_recall_2_4_mru"] and recall["1"] >= r["recall_1_mru"])}
