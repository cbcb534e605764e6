"""`propvent bench-plant`: how fast the batch simulator runs all 32 conditions (no file I/O), and
`propvent bench-publisher`: the real-time publisher against a plain Zenoh subscriber."""
from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path

from propvent.core import conditions, config
from propvent.plant_sim import compiled
from propvent.plant_sim.dataset import simulate_parallel


def _summary(c, cols) -> dict:
    """What comes back from a worker: the samples simulated and a checksum of the speed (the columns stay
    where they were made: bench-plant times the simulator, not a pickle of its output)."""
    return {"no": c.no, "samples": len(cols["seq"]), "speed_sum": float(cols["speed_rpm"].sum())}


def main(a):
    conds = conditions.table()
    t0 = time.perf_counter()
    sums = simulate_parallel(config.plant_params(), conds, a.duration, a.rate, a.sea, a.seed, jobs=a.jobs,
                             switching=False, reduce=_summary)
    wall = time.perf_counter() - t0
    got, expected = sum(s["samples"] for s in sums), len(conds) * round(a.duration * a.rate)
    if got != expected:
        raise RuntimeError(f"bench-plant: {got} samples simulated, expected {expected}")
    res = {"conditions": len(conds), "sim_seconds_each": a.duration, "rate_hz": a.rate, "sea": a.sea,
           "wall_s": round(wall, 2), "realtime_factor_aggregate": round(len(conds) * a.duration / wall, 1),
           "target": ">= 1000x (32 x 600 s in <= 19 s)", "cpus": os.cpu_count(), "jobs": a.jobs,
           "plant_backend": "numba" if compiled.available() else "numpy"}
    print(json.dumps(res))
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps(res, indent=1) + "\n")
    return 0


def soak_main(a):
    """`propvent bench-publisher`: the real-time publisher as its own process for --duration s at
    --rate, received by a plain Zenoh subscriber here: sequence gaps, rate held, lateness."""
    import subprocess

    from propvent.core import net, wire
    import tempfile

    from propvent.demo import propvent_cmd
    ep = f"tcp/127.0.0.1:{net.free_port()}"
    work = Path(tempfile.mkdtemp(prefix="propvent-soak-"))    # the publisher writes its statistics here
    sim = subprocess.Popen(propvent_cmd("sim", "--condition", a.condition, "--rate", str(a.rate), "--duration",
                                        str(a.duration), "--listen", ep, "--summary-json", str(work / "sim.json")),
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    session = net.open_session(connect=ep)
    top = config.load("runtime.toml")["topics"]   # the topics the sim publishes on by default
    sub = session.declare_subscriber(wire.key(top["prefix"], top["vessel"], top["thruster"], "motor"))
    truth = session.declare_subscriber(wire.key(top["prefix"], top["vessel"], top["thruster"], "truth"))
    first = last = None
    gaps = lost = n = 0
    t_first = t_last = None
    while True:
        s = sub.try_recv()
        if s is None and sim.poll() is not None:
            time.sleep(0.2)
            if (s := sub.try_recv()) is None:
                break
        while truth.try_recv() is not None:  # drain: an undrained channel blocks the session
            pass
        if s is None:
            time.sleep(0.0005)
            continue
        m = wire.decode_motor(s.payload.to_bytes())
        for seq in range(m.seq, m.seq + m.n):
            if last is not None and seq != last + 1:
                gaps += 1
                lost += max(0, seq - last - 1)
            if first is None:
                first, t_first = seq, time.monotonic()
            last, t_last = seq, time.monotonic()
            n += 1
    _, err = sim.communicate()
    sub.undeclare()
    truth.undeclare()
    session.close()
    try:
        stats = json.loads((work / "sim.json").read_text())["sim"]
    except (OSError, ValueError, KeyError):
        stats = {}
    shutil.rmtree(work, ignore_errors=True)
    if not stats:
        raise RuntimeError(f"the publisher did not report: {err[-2000:]}")
    res = {"rate_hz": a.rate, "duration_s": a.duration, "published": stats["samples"], "received": n,
           "first_seq": first, "last_seq": last, "gaps": gaps, "lost": lost,
           "received_rate_hz": round((n - 1) / (t_last - t_first), 2) if n > 1 else None,
           "lateness_us": {k: stats[f"lateness_us_{k}"] for k in ("p50", "p99", "max")},
           "late_over_one_period": stats["late_over_period"], "sim_cpu_percent": round(stats["cpu_percent"], 1)}
    print(json.dumps(res))
    return 0 if gaps == 0 else 1
