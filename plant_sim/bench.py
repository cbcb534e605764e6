"""`propvent bench-plant`: how fast the batch simulator runs all 32 conditions (no file I/O)."""
from __future__ import annotations

import json
import os
import time

from plant_sim.dataset import simulate_parallel
from propvent import config


def main(a):
    conds = config.conditions()
    t0 = time.perf_counter()
    simulate_parallel(config.plant_params(), conds, a.duration, a.rate, a.sea, a.seed, jobs=a.jobs, switching=False)
    wall = time.perf_counter() - t0
    res = {"conditions": len(conds), "sim_seconds_each": a.duration, "rate_hz": a.rate, "sea": a.sea,
           "wall_s": round(wall, 2), "realtime_factor_aggregate": round(len(conds) * a.duration / wall, 1),
           "target": ">= 320x (32 x 600 s in <= 60 s)", "cpus": os.cpu_count(), "jobs": a.jobs}
    print(json.dumps(res))
    return 0
