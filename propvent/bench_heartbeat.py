"""`python -m propvent.bench_heartbeat`: how many heartbeats a loaded host loses, per way of sending them.

Issue 20 item 4 (spurious fail-safes under two busy loops) as a measurement: a router, a receiver
and `--load` busy loops on this machine; a sender beats K thruster keys at `[watchdog] heartbeat_rate`
for `--duration` s, once per variant:

- express-thread: express heartbeats (the kind before this fix) from a thread, beside a main thread
  that keeps the interpreter lock busy the way the monitor's loop does;
- batched-thread: the product's sender (monitor/heartbeat.py `Heartbeat.start(session)`, the kind
  propvent.core.net.publisher "heartbeat") as a thread beside that main thread, which marks it alive;
- batched-process: the product's forked sender (`Heartbeat.start()`) beside that main thread;
- batched-process-raised: the same with the whole heartbeat path at niceness RAISED (the sender,
  `[monitor] heartbeat_nice`; the router and the receiver, every thread), the busy loops and the main
  thread at normal priority: what raised priority buys where it is permitted (CAP_SYS_NICE).

Prints, per variant and key, heartbeats received of sent and gaps longer than `heartbeat_timeout`
(the drive's fallback), and the longest gap; --json FILE writes them. Timing on a shared machine is
noisy: compare the variants of one run, not runs of different days."""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time

import numpy as np
import zenoh

from propvent.core import config, net, wire
from propvent.core.realtime import set_niceness
from propvent.monitor.heartbeat import Heartbeat

VARIANTS = ("express-thread", "batched-thread", "batched-process", "batched-process-raised")
RAISED = -10       # niceness of the raised variant's heartbeat path


def _busy(end: float, mark=None) -> None:
    """The monitor's loop until `end`: short numpy calls and Python between them, holding the interpreter
    lock most of the time; `mark` (the heartbeat's loop_alive) called every pass."""
    x = np.zeros(400)
    while time.monotonic() < end:
        for _ in range(200):
            x = np.sin(x) + 1.0
        if mark is not None:
            mark()


def _send(ep: str, variant: str, k: int, period: float, loop_stall: float, duration: float) -> None:
    keys = [f"hb/pod{j + 1}" for j in range(k)]
    end = time.monotonic() + duration
    if variant == "express-thread":     # the kind before issue 20 item 4, which the product no longer has
        s = net.open_session(connect=ep)
        pubs = [s.declare_publisher(key, priority=zenoh.Priority.REAL_TIME,
                                    congestion_control=zenoh.CongestionControl.DROP, express=True) for key in keys]
        stop = threading.Event()

        def beat():
            t, seq = time.monotonic(), 0
            while not stop.is_set():
                seq += 1
                for p in pubs:
                    p.put(wire.heartbeat(1, seq))
                t += period
                stop.wait(max(0.0, t - time.monotonic()))
        th = threading.Thread(target=beat, daemon=True)
        th.start()
        _busy(end)
        stop.set()
        th.join()
        s.close()
        return
    # the product's sender (monitor/heartbeat.py), forked before this process's session as the monitor does it
    raised = variant.endswith("-raised")
    if raised:              # started from the raised receiver: this process's loop back to normal, the sender alone raised
        set_niceness(0)
    hb = Heartbeat(wire.new_id(), period, loop_stall, k, connect=ep, nice=RAISED if raised else 0)
    s = None
    if variant.startswith("batched-process"):
        hb.start()
    else:
        s = net.open_session(connect=ep)
        hb.start(s)
    for key in keys:
        hb.add(key)
    _busy(end, hb.loop_alive)
    hb.stop()
    if s is not None:
        s.close()


def _receive(ep: str, seconds: float, timeout: float) -> dict:
    s = net.open_session(connect=ep)
    last, n, gaps, longest = {}, {}, {}, {}

    def cb(x):
        key, t = str(x.key_expr), time.monotonic()
        if key in last:
            g = t - last[key]
            longest[key] = max(longest.get(key, 0.0), g)
            gaps[key] = gaps.get(key, 0) + (g > timeout)
        last[key], n[key] = t, n.get(key, 0) + 1
    sub = s.declare_subscriber("hb/*", cb)
    time.sleep(seconds)
    sub.undeclare()
    s.close()
    return {key: {"received": n[key], "gaps_over_timeout": gaps.get(key, 0),
                  "longest_gap_ms": round(1e3 * longest.get(key, 0.0), 1)} for key in sorted(n)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m propvent.bench_heartbeat", description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0, help="s per variant (default 60)")
    ap.add_argument("--load", type=int, default=2, help="busy loops beside (default 2)")
    ap.add_argument("--thrusters", type=int, default=4, help="heartbeat keys (default 4)")
    ap.add_argument("--json", default=None, metavar="FILE", help="also write the figures here")
    ap.add_argument("--variants", default=",".join(VARIANTS), help=f"comma-separated, of {', '.join(VARIANTS)} (default all)")
    ap.add_argument("--role", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--ep", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--variant", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    rt = config.load("runtime.toml")
    wd = rt["watchdog"]
    period, timeout = 1.0 / float(wd["heartbeat_rate"]), float(wd["heartbeat_timeout"])
    me = [sys.executable, "-m", "propvent.bench_heartbeat"]
    if a.role == "router":
        r = net.open_session(conf=net.router_config(a.ep, None, "hb"))
        time.sleep(a.duration)
        r.close()
        return 0
    if a.role == "send":
        _send(a.ep, a.variant, a.thrusters, period, float(rt["monitor"]["loop_stall"]), a.duration)
        return 0
    variants = [v.strip() for v in a.variants.split(",") if v.strip()]
    if not variants or any(v not in VARIANTS for v in variants):
        ap.error(f"--variants: some of {', '.join(VARIANTS)}")
    ep = net.check_loopback(f"tcp/127.0.0.1:{net.free_port()}")
    total = len(variants) * (a.duration + 4) + 10
    procs = [subprocess.Popen(me + ["--role", "router", "--ep", ep, "--duration", str(total)])]
    results = {"command": " ".join(["python -m propvent.bench_heartbeat"] + (argv if argv is not None else sys.argv[1:])),
               "load_average_before": list(os.getloadavg()), "variants": {}}
    try:
        time.sleep(1.5)
        procs += [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(a.load)]
        for v in variants:
            raised = v.endswith("-raised")
            if raised:          # the router's and this receiver's threads; the sender raises itself
                why = set_niceness(RAISED, procs[0].pid) or set_niceness(RAISED)
                if why:
                    print(f"{v}: skipped: {why}", flush=True)
                    results["variants"][v] = {"skipped": why}
                    continue
            out: dict = {}
            rx = threading.Thread(target=lambda: out.update(_receive(ep, a.duration + 2.5, timeout)))
            rx.start()
            time.sleep(1.0)
            subprocess.run(me + ["--role", "send", "--ep", ep, "--variant", v, "--thrusters", str(a.thrusters),
                                 "--duration", str(a.duration)], check=True)
            rx.join()
            if raised:
                set_niceness(0, procs[0].pid)
                set_niceness(0)
            sent = int(a.duration / period)
            results["variants"][v] = {"sent_per_key": sent, "keys": out}
            print(f"{v:16s} " + "  ".join(f"{key.split('/')[-1]} {r['received']}/{sent} "
                                          f"gaps>{timeout * 1e3:.0f}ms {r['gaps_over_timeout']} "
                                          f"max {r['longest_gap_ms']:.0f} ms" for key, r in out.items()), flush=True)
    finally:
        for p in procs:
            p.kill()
            p.wait()
    if a.json:
        with open(a.json, "w") as f:
            json.dump(results, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
