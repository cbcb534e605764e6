"""`python -m propvent.bench_put`: what one telemetry put costs the monitor's thread, the first of a burst
against the ones after it (monitor/inbox.py `StateOutbox` rests on it).

A publishing session listens on a free loopback port; a subscriber process connects and takes every
state. Every `--period` s the publisher packs and puts one monitor state on each of `--keys` keys
(`propvent.core.net.publisher` kind "telemetry", as the live monitor), back to back, for `--rounds`
rounds. Prints the wall time of the first put of a round (the sender idle since the last round) and of
the others, p50 / p90 in microseconds, and what the subscriber received. Timing on a shared VM is noisy:
compare the two rows of one run."""
from __future__ import annotations

import argparse
import subprocess
import sys
import time

import numpy as np

from propvent.core import net, wire


def subscribe(endpoint: str, seconds: float) -> None:
    """The subscriber process: counts the states it receives, prints the count."""
    s = net.open_session(connect=endpoint, mode="peer")
    got = [0]
    sub = s.declare_subscriber("propvent-bench-put/**", lambda _: got.__setitem__(0, got[0] + 1))
    time.sleep(seconds)
    sub.undeclare()
    s.close()
    print(got[0], flush=True)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--keys", type=int, default=40, help="keys put per round (the thrusters of one wake-up)")
    ap.add_argument("--rounds", type=int, default=600)
    ap.add_argument("--period", type=float, default=0.01, help="s between rounds (a batch of 10 at 1 kHz)")
    ap.add_argument("--subscriber", metavar="ENDPOINT", help=argparse.SUPPRESS)
    ap.add_argument("--seconds", type=float, default=0.0, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.subscriber:
        return subscribe(a.subscriber, a.seconds)
    endpoint = f"tcp/127.0.0.1:{net.free_port()}"
    session = net.open_session(listen=endpoint, mode="peer")
    seconds = 3.0 + a.rounds * a.period * 1.5 + 2.0
    sub = subprocess.Popen([sys.executable, "-m", "propvent.bench_put", "--subscriber", endpoint, "--seconds", str(seconds)],
                           stdout=subprocess.PIPE, text=True)
    try:
        time.sleep(3.0)                                  # the subscriber connects and declares
        pubs = [net.publisher(session, f"propvent-bench-put/t{k}/state", "telemetry") for k in range(a.keys)]
        probs = [0.7, 0.1, 0.1, 0.1]
        first, rest = [], []
        perf = time.perf_counter_ns
        for r in range(a.rounds):
            for k, pub in enumerate(pubs):
                payload = wire.pack(wire.monitor_state(1, 2, r, r * 10_000_000, probs, 1, "normal", 100.0))
                t0 = perf()
                pub.put(payload)
                (first if k == 0 else rest).append((perf() - t0) / 1e3)
            time.sleep(a.period)
        for p in pubs:
            p.undeclare()
        out, _ = sub.communicate(timeout=seconds + 30)
    finally:
        if sub.poll() is None:
            sub.kill()
        session.close()
    print(f"{a.keys} telemetry puts every {a.period * 1e3:g} ms, {a.rounds} rounds (wall time per put, us):")
    for name, v in (("first of a round", first), ("the others", rest)):
        if v:
            print(f"  {name:17s} p50 {np.median(v):7.1f}  p90 {np.percentile(v, 90):7.1f}  (n {len(v)})")
    print(f"  the subscriber received {out.strip() or '?'} of {a.keys * a.rounds}")


if __name__ == "__main__":
    main()
