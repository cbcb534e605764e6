"""`propvent bench`: end-to-end latency and cost of the live monitor, beside a bare Zenoh echo.

For every rate, receive mode (`block`, `poll`, `spin`) and thruster count: the simulator (pinned to core 0) and the monitor (core 1) run as
separate processes over Zenoh on loopback. Measured, all from each sample's *scheduled* time
(CLOCK_MONOTONIC, one machine, so no coordinated omission):
- latency to the monitor's output (the monitor's own clock when its output for the sample is out);
- latency until that output arrives back at the plant: the monitor runs as deployed, publishing its
  state every `decimate_state`-th sample (configs/strategy.toml); a probe process beside the plant
  (core 0) stamps the arrival of those states and of every command (the plant's own loop only sees
  a command at its next step, reported separately as "command applied");
- per-stage monitor cost (decode, features, classifier, strategy, publish, logging), CPU % per
  process, losses (sequence gaps);
- a bare Zenoh echo in the same run (source on core 0, echo on core 1) as the transport baseline;
- the arithmetic floor of every run's shape (the monitor's features, classifier and strategy alone,
  propvent.bench_classifier.floor) and the issue-18 ratio targets judged on this run
  (propvent/bench_report.py, with bench.md's tables).
Timing on this VM is noisy (docs/sources.md): compare p50s and ratios within one run.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from propvent.core import config, net, realtime, wire
from propvent.core.series import percentiles
from propvent.bench_report import latency_figure, markdown, ratio_targets, sustained
from propvent.demo import propvent_cmd


def _env(cpu):
    env = dict(os.environ)
    if (os.cpu_count() or 1) > 1:
        env["PROPVENT_CPU"] = str(cpu)
    return env


def _cpu_s(pid: int, task: int | None = None) -> float | None:
    """User + system CPU seconds of a process (or of its thread `task`) so far (Linux /proc), None elsewhere."""
    try:
        path = f"/proc/{pid}/task/{task}/stat" if task else f"/proc/{pid}/stat"
        fields = Path(path).read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def _wait_for_monitor(ep: str, names: list[str], timeout: float) -> None:
    """Until the monitor's liveliness token is there for every thruster (its classifier is built)."""
    rt = config.load("runtime.toml")["topics"]
    session = net.open_session(connect=ep)
    try:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            seen = sum(any(r.ok is not None for r in session.liveliness().get(
                wire.key(rt["prefix"], rt["vessel"], n, "alive") + "/monitor/*", timeout=0.5)) for n in names)
            if seen == len(names):
                return
            time.sleep(0.1)
    finally:
        session.close()


def _child(path: Path, key: str) -> dict:
    """What a child process wrote to its output file ({key: figures}); {} if it wrote nothing."""
    try:
        return json.loads(path.read_text())[key]
    except (OSError, ValueError, KeyError):
        return {}


def run_pair(rate, thrusters, duration, model, receive="block", recording=None, batch=None):
    """One simulator + monitor run (+ the arrival probe beside the plant); returns the measured figures.
    batch: samples per motor message (default: one per ms). The monitor's process CPU is read from
    /proc from the moment its classifier is ready until the plant is done, so it covers streaming only."""
    ep = f"tcp/127.0.0.1:{net.free_port()}"
    work = Path(tempfile.mkdtemp(prefix="propvent-bench-"))     # each child writes its figures to a file here
    batch = int(batch) if batch else max(1, int(round(rate / 1000.0)))
    mon_args = ["monitor", "--model", str(config.model_path(model)), "--listen", ep, "--thrusters", str(thrusters), "--receive", receive,
                "--idle-timeout", "10", "--json", str(work / "monitor.json")]
    if recording:
        mon_args += ["--rerun", recording]
    procs = []
    try:
        mon = subprocess.Popen(propvent_cmd(*mon_args), env=_env(1), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        procs.append(mon)
        probe = subprocess.Popen([sys.executable, "-m", "propvent.bench", "probe", ep, str(rate), str(duration + 300),
                                  str(work / "probe.json")],
                                 env=_env(0), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        procs.append(probe)
        _wait_for_monitor(ep, wire.thruster_names(config.load("runtime.toml")["topics"]["thruster"], thrusters), 120)
        cpu0, main0 = _cpu_s(mon.pid), _cpu_s(mon.pid, mon.pid)     # the process, and its main (Python loop) thread
        condition = config.load("runtime.toml")["demo"]["condition"]
        sim = subprocess.Popen(propvent_cmd("sim", "--condition", condition, "--rate", str(rate), "--batch", str(batch),
                                            "--duration", str(duration), "--thrusters", str(thrusters), "--connect", ep,
                                            "--wait-monitor", "60", "--summary-json", str(work / "sim.json")),
                               env=_env(0), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        procs.append(sim)
        _, s_err = sim.communicate(timeout=duration + 180)
        cpu1, main1 = _cpu_s(mon.pid), _cpu_s(mon.pid, mon.pid)
        _, m_err = mon.communicate(timeout=120)
        probe.send_signal(signal.SIGTERM)
        _, p_err = probe.communicate(timeout=30)
    except subprocess.TimeoutExpired as e:
        raise RuntimeError(f"bench run rate {rate} x{thrusters} ({receive}) timed out: {e}") from None
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.communicate()
    s, m, pr = (_child(work / f"{k}.json", k) for k in ("sim", "monitor", "probe"))
    shutil.rmtree(work, ignore_errors=True)
    if not s or not m or not pr:
        raise RuntimeError(f"bench run rate {rate} x{thrusters} failed:\nsim: {s_err[-2000:]}\nmonitor: {m_err[-2000:]}"
                           f"\nprobe: {p_err[-2000:]}")
    expected = int(round(rate * duration)) * thrusters
    n = max(1, m["counts"]["samples"])
    return {
        "rate_hz": rate, "thrusters": thrusters, "receive": receive, "batch": batch, "duration_s": duration,
        "samples_expected": expected, "samples_received": m["counts"]["samples"], "lost": m["counts"]["lost"],
        "missing": expected - m["counts"]["samples"],
        "latency_to_monitor_output_us": m["latency_us"], "latency_bins_us": m.get("latency_bins_us"),
        "latency_back_at_plant_us": pr["state_back_us"], "command_back_us": pr["command_back_us"],
        "command_applied_us": s.get("command_applied_us"),
        "monitor_compute_us_per_sample": m["compute_us_per_sample"], "stage_us_per_sample": m["stage_us_per_sample"],
        "monitor_cpu_us_per_sample": (cpu1 - cpu0) / n * 1e6 if cpu0 is not None and cpu1 is not None else None,
        # the main thread runs the Python loop (decode, pipeline, classifier, strategy, puts); the others are
        # Zenoh's (network I/O, routing) and the subscriber callbacks' queueing
        "monitor_main_thread_cpu_us_per_sample": (main1 - main0) / n * 1e6 if main0 is not None and main1 is not None else None,
        "classifier_backend": m["classifier_backend"],
        "cpu_percent": {"sim": s.get("cpu_percent"), "monitor": m.get("cpu_percent")},
        "monitor_compute_percent": m.get("compute_percent"),
        "publisher_lateness_us": {"p50": s["lateness_us_p50"], "p99": s["lateness_us_p99"]},
        "plant_failsafes": s.get("failsafes", 0),
    }


def run_floor(model, thrusters, batch, repeat=3) -> dict | None:
    """The arithmetic floor of a run's shape, measured in this bench run: the monitor's own features,
    classifier and strategy (the configured default, the one the bench's monitor runs) on K real plant
    streams in blocks of `batch` (propvent.bench_classifier.floor, no Zenoh, no decoding; one thruster in
    batches of 1 on the per-sample path, as the monitor runs it), in a helper process on the monitor's
    core. us per sample per stage and "total"; None if the helper failed."""
    work = Path(tempfile.mkdtemp(prefix="propvent-bench-"))
    strategy = config.load("strategy.toml")["switching"]["default"]
    try:
        p = subprocess.run([sys.executable, "-m", "propvent.bench", "floor", str(config.model_path(model)), str(thrusters),
                            str(batch), str(repeat), strategy, str(work / "floor.json")],
                           env=_env(1), capture_output=True, text=True, timeout=600)
        f = _child(work / "floor.json", "floor")
        if not f:
            print(f"  arithmetic floor failed: {p.stderr[-2000:]}", file=sys.stderr)
        return f or None
    finally:
        shutil.rmtree(work, ignore_errors=True)


def with_floor(run: dict, floor: dict | None) -> dict:
    """The run with its arithmetic floor and the monitor's CPU per sample over it. The floor is the CPU
    time of the floor's loop per sample (CPU against CPU: on a loaded machine the wall-clock stages
    count preemption too); arithmetic_floor_stages_us holds the wall-clock stages and their total."""
    cpu, floor_cpu = run.get("monitor_cpu_us_per_sample"), (floor or {}).get("cpu")
    run["arithmetic_floor_us_per_sample"] = floor_cpu
    run["arithmetic_floor_stages_us"] = floor
    run["monitor_cpu_over_floor"] = cpu / floor_cpu if cpu is not None and floor_cpu else None
    return run


def _plant_stats(run: dict) -> dict:
    """A bench run's plant figures in the plant's own statistics' names (propvent.core.realtime.plant_evidence)."""
    lat = run.get("publisher_lateness_us") or {}
    return {"lateness_us_p50": lat.get("p50"), "lateness_us_p99": lat.get("p99"), "failsafes": run.get("plant_failsafes", 0)}


def _probe(ep, rate, timeout, out):
    """Beside the plant (core 0): time the arrival of the monitor's state and commands for every thruster.
    Zenoh callbacks only stamp the arrival; this process's main thread sleeps, so they run at once.
    Stops on SIGTERM (the bench, once the plant is done) or after `timeout` s."""
    import gc
    gc.disable()        # the arrivals list grows for the whole run: a full collection over it would pause the
                        # callbacks, and a paused subscriber is not what the bench measures
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    rt = config.load("runtime.toml")["topics"]
    arrivals = []
    session = net.open_session(connect=ep)
    subs = [session.declare_subscriber(wire.key(rt["prefix"], rt["vessel"], "*", topic),
                                       lambda smp, kind=kind: arrivals.append((kind, time.monotonic_ns(), smp.payload.to_bytes())))
            for kind, topic in ((0, "state"), (1, "cmd"))]
    deadline = time.monotonic() + timeout
    while not stop and time.monotonic() < deadline:
        time.sleep(0.05)
    for sub in subs:
        sub.undeclare()
    session.close()
    period = 1e9 / rate
    state_us, cmd_us, t0 = [], [], None
    for kind, now, b in arrivals:
        if kind == 0:
            try:
                st = wire.decode_monitor_state(b)
            except wire.WireError:
                continue
            state_us.append((now - st["t_ns"]) / 1e3)
            t0 = st["t_ns"] - st["seq"] * period if t0 is None else t0   # the plant's schedule origin
    for kind, now, b in arrivals:
        if kind == 1 and t0 is not None:
            try:
                cmd = wire.decode_command(b)
            except wire.WireError:
                continue
            cmd_us.append((now - t0 - cmd["sample_seq"] * period) / 1e3)
    config.write_json(out, {"probe": {"state_back_us": percentiles(state_us), "command_back_us": percentiles(cmd_us)}})


def run_echo(rate, duration, receive="block"):
    """Bare Zenoh baseline: source (core 0) publishes timestamped messages, echo (core 1) republishes them,
    receiving as the monitor does (`receive`: blocking recv or a spinning try_recv)."""
    ep = f"tcp/127.0.0.1:{net.free_port()}"
    work = Path(tempfile.mkdtemp(prefix="propvent-bench-"))     # each child writes its figures to a file here
    echo = subprocess.Popen([sys.executable, "-m", "propvent.bench", "echo", ep, str(duration + 30), receive,
                             str(work / "echo.json")], env=_env(1), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    src = subprocess.Popen([sys.executable, "-m", "propvent.bench", "source", ep, str(rate), str(duration),
                            str(work / "source.json")], env=_env(0), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _, s_err = src.communicate(timeout=duration + 120)
    echo.communicate(timeout=60)
    s, e = _child(work / "source.json", "source"), _child(work / "echo.json", "echo")
    shutil.rmtree(work, ignore_errors=True)
    if not s or not e:
        raise RuntimeError(f"echo baseline failed: {s_err[-2000:]}")
    return {"rate_hz": rate, "receive": receive, "one_way_us": e["one_way_us"], "round_trip_us": s["round_trip_us"], "lost": s["lost"],
            "cpu_percent": {"source": s["cpu_percent"], "echo": e["cpu_percent"]}}


_NO_TIMES = {"n": 0, "p50": float("nan"), "p99": float("nan")}     # an echo that saw nothing


def _source(ep, rate, duration, out):
    session = net.open_session(listen=ep)
    pub = session.declare_publisher("propvent/bench/ping")
    sub = session.declare_subscriber("propvent/bench/pong")
    time.sleep(1.0)  # let the echo connect and declare its subscriber
    n = int(rate * duration)
    period = 1e9 / rate
    t0 = time.monotonic_ns() + 200_000_000
    rtt, seen = [], set()

    def drain():
        """Take every pong that has arrived; True if there was one."""
        got = False
        while (s := sub.try_recv()) is not None:
            m = wire.unpack(s.payload.to_bytes())
            rtt.append((time.monotonic_ns() - m["t_ns"]) / 1e3)
            seen.add(m["seq"])
            got = True
        return got
    cpu0 = time.process_time()
    for i in range(n):
        due = t0 + int(i * period)
        wait = (due - time.monotonic_ns()) / 1e9
        if wait > 0:
            time.sleep(wait)
        pub.put(wire.pack({"v": wire.VERSION, "seq": i, "t_ns": due}))
        drain()
    end = time.monotonic() + 1.0
    while time.monotonic() < end:
        if not drain():
            time.sleep(0.001)
    cpu = 100.0 * (time.process_time() - cpu0) / max(1e-9, (time.monotonic_ns() - t0) / 1e9)
    pub.put(b"stop")
    time.sleep(0.2)
    session.close()
    config.write_json(out, {"source": {"round_trip_us": percentiles(rtt) or _NO_TIMES, "lost": n - len(seen), "cpu_percent": cpu}})


def _echo(ep, timeout, receive, out):
    session = net.open_session(connect=ep)
    sub = session.declare_subscriber("propvent/bench/ping")
    pub = session.declare_publisher("propvent/bench/pong")
    one_way = []
    poll_wait = float(config.load("runtime.toml")["monitor"]["poll_wait"])
    cpu0, t0 = time.process_time(), time.monotonic()
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if receive == "spin":
            while (s := sub.try_recv()) is None:
                pass
        elif receive == "poll":        # as monitor/inbox.py ChannelInbox: sleep poll_wait while the queue is empty
            while (s := sub.try_recv()) is None:
                time.sleep(poll_wait)
        else:
            s = sub.recv()
        b = s.payload.to_bytes()
        if b == b"stop":
            break
        now = time.monotonic_ns()
        pub.put(b)
        one_way.append((now - wire.unpack(b)["t_ns"]) / 1e3)
    cpu = 100.0 * (time.process_time() - cpu0) / max(1e-9, time.monotonic() - t0)
    session.close()
    config.write_json(out, {"echo": {"one_way_us": percentiles(one_way) or _NO_TIMES, "cpu_percent": cpu}})


def input_cost(model, n=3000, record=True) -> dict:
    """us per message through Monitor.process: good one-sample messages vs hostile ones (each drill
    category), with the Rerun recorder on (bad messages are logged as counts per second, so a flood
    costs what decoding costs). No timing asserts anywhere: these are printed figures."""
    import random
    import tempfile

    from propvent.monitor.thruster import Monitor
    from propvent.monitor.recording import Recorder
    from propvent.drill.attacks import hostile
    work = Path(tempfile.mkdtemp(prefix="propvent-bench-"))
    rec = Recorder(work / "cost.rrd", segment_s=60.0) if record else None
    mon = Monitor(config.model_path(model), "predict", recorder=rec, publish_state=lambda b: None,
                  publish_cmd=lambda b: None)
    rng = np.random.default_rng(0)
    sid = 99
    good = [wire.encode_motor(sid, i, i * 1_000_000, 1_000_000, i / 1e3, "normal",
                              np.array([[*rng.normal(0.0, 500.0, 3), 120.0 + rng.normal()]])) for i in range(2 * n)]
    for b in good[:n]:
        mon.process(b)
    t = time.perf_counter_ns()
    for b in good[n:]:
        mon.process(b)
    good_us = (time.perf_counter_ns() - t) / n / 1e3
    r = random.Random(0)
    by_cat: dict = {}
    for i in range(19 * 200):
        topic, payload, cat = hostile(r, sid, mon.newest, i)
        if cat == "oversize":
            continue
        fn = mon.process if topic == "motor" else mon.on_truth
        t = time.perf_counter_ns()
        fn(payload)
        by_cat.setdefault(cat, []).append(time.perf_counter_ns() - t)
    if rec is not None:
        mon.flush_log()
        rec.close()
    shutil.rmtree(work, ignore_errors=True)
    bad = {k: float(np.mean(v)) / 1e3 for k, v in by_cat.items()}
    return {"good_us_per_message": good_us, "bad_us_per_message": bad,
            "bad_mean_us": float(np.mean([x for v in by_cat.values() for x in v])) / 1e3, "recorder": record}


def main(a) -> int:
    rates = [float(r) for r in a.rates.split(",")]
    counts = [int(k) for k in a.thrusters.split(",")]
    batches = [int(b) for b in a.batch.split(",")] if a.batch else []
    modes = a.receive.split(",")
    from propvent.monitor.inbox import RECEIVE
    if any(m not in RECEIVE for m in modes):
        raise SystemExit(f"propvent bench: --receive takes {', '.join(RECEIVE)} (comma-separated), not {a.receive!r}")
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    res = {"command": "propvent " + " ".join(sys.argv[1:]) if sys.argv[0].endswith("propvent") else "propvent bench",
           "machine": f"{os.cpu_count()} cores, {os.uname().machine}, Python {sys.version.split()[0]}",
           "duration_s": a.duration, "echo": [], "runs": []}
    floors: dict = {}
    load0 = realtime.load_average()
    print("bench: cost of good and hostile messages in the monitor", flush=True)
    res["input_cost"] = input_cost(a.model) if a.input_cost else None
    for rate in rates:
        for mode in modes:
            print(f"bench: echo baseline at {rate:g} Hz ({mode})", flush=True)
            res["echo"].append(run_echo(rate, a.echo_duration or a.duration, mode))
            for k in counts:
                for b in batches or [None]:
                    print(f"bench: simulator + monitor at {rate:g} Hz x {k} thruster(s), batch {b or 'auto'} ({mode})",
                          flush=True)
                    try:
                        run = run_pair(rate, k, a.duration, a.model, mode, batch=b)
                    except RuntimeError as e:
                        print(f"  failed: {e}", file=sys.stderr)
                        continue
                    if (k, run["batch"]) not in floors:
                        print(f"bench: arithmetic floor of {k} thruster(s) in blocks of {run['batch']}", flush=True)
                        floors[k, run["batch"]] = run_floor(a.model, k, run["batch"])
                    res["runs"].append(with_floor(run, floors[k, run["batch"]]))
    res["load_average"] = {"start": load0, "end": realtime.load_average()}
    res["not_real_time"] = realtime.echo_evidence(res["echo"]) + [
        f"the plant of the run at {r['rate_hz']:g} Hz x {r['thrusters']}: {why}"
        for r in res["runs"] for why in realtime.plant_evidence(_plant_stats(r), r["rate_hz"])]
    res["targets"] = ratio_targets(res["runs"], res["echo"])
    res["sustained_at_1khz"] = sustained(res["runs"])
    if res["not_real_time"]:
        res["sustained_at_1khz"] += " (this run was not real time: see the real-time line above)"
    (out / "bench.json").write_text(json.dumps(res, indent=1))
    md = markdown(res)
    (out / "bench.md").write_text(md)
    print(md)
    cdf = latency_figure(res["runs"], out / "latency_cdf.png")
    if cdf:
        print(f"bench: latency CDF {cdf}")
    return 0


if __name__ == "__main__":  # helper processes of the echo baseline
    from propvent.cli import pin_cpu
    pin_cpu()
    role = sys.argv[1]
    if role == "source":
        _source(sys.argv[2], float(sys.argv[3]), float(sys.argv[4]), sys.argv[5])
    elif role == "floor":
        from propvent.bench_classifier import floor
        K, n = int(sys.argv[3]), int(sys.argv[4])
        # a lone thruster's one-sample messages take the per-sample path in the monitor (monitor/inbox.py)
        config.write_json(sys.argv[7], {"floor": floor(sys.argv[2], K, n, repeat=int(sys.argv[5]), strategy=sys.argv[6],
                                                       per_sample=K == 1 and n == 1)})
    elif role == "probe":
        _probe(sys.argv[2], float(sys.argv[3]), float(sys.argv[4]), sys.argv[5])
    else:
        _echo(sys.argv[2], float(sys.argv[3]), sys.argv[4], sys.argv[5])
