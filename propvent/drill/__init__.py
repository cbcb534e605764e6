"""`propvent drill`: a fault drill against the running system, with figures.

The router (its own process, with user/password authentication and configs/acl.json5), the plant
(`propvent sim --thrusters K`) and the monitor (`propvent monitor --thrusters K`) run as processes
with throw-away credentials. On a schedule (one round per `cycle` s, configs/runtime.toml [drill])
the drill:
- floods `--flood` hostile messages on motor and truth with the plant's identity (a broken or
  compromised drive: they reach the monitor, which must count every one and change nothing), and
  a tenth as many with the observer's identity (the router must drop them);
- forges commands with the observer's identity (valid-looking, copying the live ids: the router
  must drop them) and sends invalid commands with the monitor's identity (stale, not yet sent,
  another stream, out of range: the plant must reject them); every forged command has seq >= 10^9,
  so one applied would show in the plant's applied_seq_max;
- freezes the monitor (SIGSTOP) and kills it (-9) and restarts it, timing the plant's fail-safe
  from its motor stream (the mode it reports) and the recovery (the new monitor's states);
- kills (-9) and restarts the plant and the router, timing the recovery.
It writes drill.json and drill.md under --out and prints the table.

Layout: orchestration.py (processes, schedule, attacks), outages.py (kills, freezes, restarts),
attacks.py (the hostile messages and commands), watch.py (the observer), scoring.py (figures and
targets), report.py (drill.md); the router is `propvent router` (propvent/router.py), the product's own.
"""
from __future__ import annotations

import json
import shutil

from propvent.drill.attacks import FORGED_SEQ, forged_commands, hostile, invalid_commands
from propvent.drill.orchestration import Drill
from propvent.drill.report import markdown

__all__ = ["FORGED_SEQ", "Drill", "forged_commands", "hostile", "invalid_commands", "main", "markdown"]


def main(a) -> int:
    drill = Drill(a)
    try:
        res = drill.run()
    finally:
        for p in list(drill.procs.values()) + drill.loaders:
            if p.poll() is None:
                p.kill()
                p.wait()
        # its throw-away credentials and recording (~2 GB for 10 min), verified by now: gone, as the demo's
        shutil.rmtree(drill.work, ignore_errors=True)
    (drill.out / "drill.json").write_text(json.dumps(res, indent=1))
    md = markdown(res)
    (drill.out / "drill.md").write_text(md)
    print(md)
    return 0
