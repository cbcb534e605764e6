"""drill.md: the table of measures against targets (scoring.table) and what was injected."""
from __future__ import annotations

import os

from propvent.drill.scoring import table


def markdown(r) -> str:
    rec = r["recovery_s"]
    fs = r["failsafe_ms"]
    rows = table(r)
    lines = ["# propvent fault drill", "", f"Command: `{r['command']}`. Machine: {os.cpu_count()} cores.", "",
             "| measure | value | target | met |", "|---|---|---|---|"]
    for name, v, target, ok in rows:
        lines.append(f"| {name} | {v} | {target} | {'' if ok is None else ('yes' if ok else '**no**')} |")
    lines += ["", "## Faults injected", "", "| kind | count |", "|---|---|"]
    lines += [f"| {k} | {v} |" for k, v in sorted(r["faults"].items())]
    lines += ["", f"Fail-safe times (ms): {fs}", f"Plant's own detection delays (ms): {r['plant_failsafe_detect_ms']}",
              f"Recovery (s): {rec}", f"Monitor restart to first heartbeat (s): {r['monitor_restart_to_heartbeat_s']}",
              f"Commands the plant rejected: {r['commands_rejected_by_plant']}; plant fail-safes: {r['plant_failsafes']}"]
    ins = r.get("insider")
    if ins:
        lines += ["", "## The insider (issue 20)", "",
                  f"Impostor rounds: {ins['impostor_rounds']}", f"Lie rounds: {ins['lie_rounds']}",
                  f"Foreign-id flood rounds: {ins['flood_rounds']}"]
    if r["crashes"]:
        lines += ["", "Crashes: " + "; ".join(r["crashes"])]
    if r["notes"]:
        lines += ["", "Notes: " + "; ".join(r["notes"])]
    return "\n".join(lines) + "\n"
