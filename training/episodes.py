"""Episode-level scores: what a user of the warning gets, beside the per-state tables.

A warning is a boolean per row (10 Hz evaluation rows): the 4-state rule warns while the predicted
state is 2 or 3 (the paper's switching rule); a horizon trigger warns while p(full within H s) is
at or above its threshold. Definitions (rows of different streams never join: `group`):
- full-ventilation event: a maximal run of rows whose true state is 3; its onset is its first row.
- lead time of an event: if a warning stands on the row before the onset and holds until it, the
  time from the start of that warning run to the onset, counted at most back to the end of the
  previous full event of the stream (a warning left standing from the last event is not foresight);
  0 if the warning starts only at the onset row; unwarned (None) if it is off at the onset.
- warned >= X s: events whose lead time is at least X.
- false alarm: a warning run that neither overlaps a full event nor ends at a full onset; rate per
  minute of clean water (rows whose true state is 1).
- recovery tail: partial rows after a full event and before the propeller is clean again (state 4
  by definition, easy to recognise, and irrelevant for a switch); scored as their own row.
- 2-vs-4 at episode starts: the first row of every partial episode that does not follow a full
  event, scored on whether the prediction there is the true 2 or 4.
"""
from __future__ import annotations

import numpy as np

from ..core.series import grouped_runs


def _group(n, group):
    return np.zeros(n, np.int64) if group is None else np.asarray(group)


def full_event_leads(y, warn, t, group=None) -> list[float | None]:
    """Lead time [s] of each full-ventilation event (in order), None where unwarned."""
    y, warn, t = np.asarray(y), np.asarray(warn, bool), np.asarray(t, float)
    g = _group(len(y), group)
    events = grouped_runs(y == 3, g)
    runs = grouped_runs(warn, g)
    run_start = np.full(len(y), -1, np.int64)        # for each warned row: first row of its warning run
    for a, b in runs:
        run_start[a:b] = a
    leads, prev_end, prev_group = [], 0, None
    for a, b in events:
        if g[a] != prev_group:
            prev_end = int(np.flatnonzero(g == g[a])[0])   # start of this stream
            prev_group = g[a]
        if a > prev_end and warn[a - 1]:
            s = max(int(run_start[a - 1]), prev_end)
            leads.append(float(t[a] - t[s]))
        elif warn[a]:
            leads.append(0.0)
        else:
            leads.append(None)
        prev_end = b
    return leads


def false_alarms(y, warn, group=None) -> int:
    """Warning runs that neither overlap a full event nor end at a full onset."""
    y, warn = np.asarray(y), np.asarray(warn, bool)
    g = _group(len(y), group)
    full = y == 3
    n = 0
    for a, b in grouped_runs(warn, g):
        ends_at_onset = b < len(y) and g[b] == g[a] and full[b]
        if not full[a:b].any() and not ends_at_onset:
            n += 1
    return n


def recovery_tail(y, group=None) -> np.ndarray:
    """Rows of partial ventilation (state 4) that follow a full event before the propeller is clean."""
    y = np.asarray(y)
    g = _group(len(y), group)
    tail = np.zeros(len(y), bool)
    for a, b in grouped_runs(y != 1, g):      # ventilation episodes
        seen_full = False
        for k in range(a, b):
            if y[k] == 3:
                seen_full = True
            elif seen_full:
                tail[k] = True
    return tail


def partial_episode_starts(y, group=None) -> np.ndarray:
    """Indices of the first row of every partial episode (states 2/4) that does not follow a full event."""
    y = np.asarray(y)
    g = _group(len(y), group)
    tail = recovery_tail(y, g)
    partial = ((y == 2) | (y == 4)) & ~tail
    return np.array([a for a, _ in grouped_runs(partial, g)], np.int64)


def score(y, pred, warn, t, group=None, row_dt: float = 0.1) -> dict:
    """Episode-level scores of one warning on one set of rows (see the module docstring).
    y: true states 1..4; pred: predicted states (for the 2-vs-4 and tail rows); warn: bool per row."""
    y, pred = np.asarray(y), np.asarray(pred)
    g = _group(len(y), group)
    leads = full_event_leads(y, warn, t, g)
    warned = [x for x in leads if x is not None]
    n_ev = len(leads)
    clean_min = float(np.sum(y == 1)) * row_dt / 60.0
    fa = false_alarms(y, warn, g)
    tail = recovery_tail(y, g)
    starts = partial_episode_starts(y, g)

    def share(x):
        return float(np.mean([v is not None and v >= x for v in leads])) if n_ev else None

    def recall(mask, state):
        m = mask & (y == state)
        return float(np.mean(pred[m] == state)) if m.any() else None
    st_y, st_p = y[starts], pred[starts]
    r2 = float(np.mean(st_p[st_y == 2] == 2)) if np.any(st_y == 2) else None
    r4 = float(np.mean(st_p[st_y == 4] == 4)) if np.any(st_y == 4) else None
    return {
        "full_events": n_ev, "warned": len(warned), "warned_0_5s": share(0.5), "warned_1s": share(1.0),
        "median_lead_s": float(np.median([v if v is not None else 0.0 for v in leads])) if n_ev else None,
        "median_lead_warned_s": float(np.median(warned)) if warned else None,
        "false_alarms": fa, "clean_minutes": clean_min,
        "false_alarms_per_min": fa / clean_min if clean_min > 0 else None,
        "tail_rows": int(tail.sum()), "tail_recall_4": recall(tail, 4),
        "pre_full_partial_recall": {"2": recall(~tail, 2), "4": recall(~tail, 4)},
        "episode_starts": {"n": int(len(starts)), "recall_2": r2, "recall_4": r4,
                           "balanced_2v4": float(np.mean([r for r in (r2, r4) if r is not None]))
                           if (r2 is not None or r4 is not None) else None},
    }


def threshold_for_false_alarm_rate(y, p, t, group=None, max_per_min: float = 0.1, row_dt: float = 0.1,
                                   candidates=None) -> dict:
    """The lowest probability threshold whose warnings (p >= thr) raise at most `max_per_min` false
    alarms per minute of clean water on these rows (chosen on validation rows, never on reported
    ones); returns {"threshold", "false_alarms_per_min", "warned_0_5s", "warned_1s"} of the choice."""
    p = np.asarray(p, float)
    cands = np.asarray(candidates if candidates is not None else np.round(np.linspace(0.05, 0.95, 19), 3))
    s = None
    for thr in sorted(cands):
        s = score(y, y, p >= thr, t, group, row_dt)
        fa = s["false_alarms_per_min"]
        if fa is not None and fa <= max_per_min:
            return {"threshold": float(thr), "false_alarms_per_min": fa, "warned_0_5s": s["warned_0_5s"],
                    "warned_1s": s["warned_1s"]}
    # none meets the budget: the highest candidate (the fewest alarms), with what it does score
    return {"threshold": float(max(cands)), "false_alarms_per_min": s and s["false_alarms_per_min"],
            "warned_0_5s": s and s["warned_0_5s"], "warned_1s": s and s["warned_1s"],
            "note": f"no candidate reaches <= {max_per_min} false alarms per minute"}
