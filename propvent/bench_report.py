"""`propvent bench`'s results judged and shown: the issue-18 ratio targets (each against its limit, met
yes/no), the thruster count sustained at 1 kHz, bench.md's tables and the latency CDF. The runs are
propvent/bench.py's."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from propvent.core import config, realtime


# The three ratio targets (issue 18), each at its shape (rate Hz, thrusters, batch).
TARGETS = (
    ("cpu_over_floor", (1000.0, 40, 10), "monitor CPU per sample <= 2 x the arithmetic floor"),
    ("p99_vs_echo", (1000.0, 40, 10), "p99 scheduled time to state <= two batch periods + the echo's p99, 0 lost"),
    ("p50_vs_echo", (1000.0, 1, 1), "p50 scheduled time to state - the bare echo's p50 <= 100 us"),
)


def _judged_run(runs, shape):
    """The run a target is judged on: its own shape if measured, else the run of the same rate and
    batch with the nearest thruster count (a stand-in); the configured receive mode ([monitor] receive,
    what the monitor runs by default) before the others."""
    rate, k, batch = shape
    same = [r for r in runs if r["rate_hz"] == rate and r["batch"] == batch]
    if not same:
        return None
    default = config.load("runtime.toml")["monitor"]["receive"]
    return min(same, key=lambda r: (abs(r["thrusters"] - k), -r["thrusters"], r["receive"] != default))


def ratio_targets(runs, echoes) -> list[dict]:
    """Each target with the run it is judged on, its value, its limit and whether it is met (None: not measured)."""
    echo = {(e["rate_hz"], e["receive"]): e["one_way_us"] for e in echoes}
    out = []
    for key, shape, text in TARGETS:
        rate, k, batch = shape
        t = {"target": key, "text": text, "shape": f"{k} x {rate:g} Hz, batch {batch}", "run": None, "stand_in": None,
             "value": None, "limit": None, "met": None}
        out.append(t)
        r = _judged_run(runs, shape)
        e = echo.get((r["rate_hz"], r["receive"])) if r else None
        if r is None or (key != "cpu_over_floor" and e is None):
            continue
        lo = r["latency_to_monitor_output_us"]
        t["run"] = f"{r['thrusters']} x {r['rate_hz']:g} Hz, batch {r['batch']}, {r['receive']}"
        t["stand_in"] = r["thrusters"] != k
        if key == "cpu_over_floor":
            t["value"], t["limit"] = r.get("monitor_cpu_over_floor"), 2.0
        elif key == "p99_vs_echo":
            t["value"], t["limit"] = lo["p99"], 2 * r["batch"] / r["rate_hz"] * 1e6 + e["p99"]
        else:
            t["value"], t["limit"] = lo["p50"] - e["p50"], 100.0
        if t["value"] is not None and np.isfinite(t["value"]) and np.isfinite(t["limit"]):
            t["met"] = bool(t["value"] <= t["limit"] and (key != "p99_vs_echo" or (r["lost"] == 0 and r["missing"] == 0)))
    return out


def targets_text(targets) -> list[str]:
    """One line per target: its value, its limit, met yes/no (and the run it was judged on)."""
    lines = []
    for t in targets:
        if t["met"] is None:
            lines.append(f"- {t['text']} ({t['shape']}): not measured in this run")
            continue
        unit = "x" if t["target"] == "cpu_over_floor" else " us"
        fmt = ".2f" if unit == "x" else ".0f"
        where = f"on {t['run']}" + (f", a stand-in for {t['shape']}" if t["stand_in"] else "")
        lines.append(f"- {t['text']}: {t['value']:{fmt}}{unit} against {t['limit']:{fmt}}{unit}, "
                     f"met: {'yes' if t['met'] else 'no'} ({where})")
    return lines


def _p(d, key="p50"):
    return float("nan") if not d else d[key]


def markdown(res) -> str:
    from propvent.core.markdown import table
    lines = ["# propvent latency benchmark", "",
             f"Machine: {res['machine']}. Command: `{res['command']}`. Duration {res['duration_s']:g} s per run. "
             "All latencies from each sample's scheduled time; p50 / p99 in microseconds. `receive`: how the "
             "monitor (and the echo) receive: `block` (a callback per message wakes it), `poll` (Zenoh's queues, "
             "a sleep of [monitor] poll_wait when empty) or `spin` (poll without sleeping, one busy core).", "",
             *([f"**Real time:** {realtime.verdict(res['not_real_time'], res['load_average']['end'] or [])} (load "
                f"average at the start: {realtime.load_text(res['load_average']['start'] or [])})", ""]
               if "not_real_time" in res else []),
             *(["## Ratio targets (issue 18)", "",
                "Judged in this run: the monitor's CPU per sample over the arithmetic floor (its features, classifier "
                "and strategy alone on real plant streams of the run's shape, `propvent.bench_classifier.floor`, on the "
                "monitor's core; CPU time per sample against the monitor's CPU time), latencies against the bare echo of "
                "the same rate and receive mode.", "",
                *targets_text(res["targets"]), ""] if "targets" in res else []),
             "## Bare Zenoh echo (baseline, same run)", "",
             table(["rate Hz", "receive", "one-way p50", "one-way p99", "round trip p50", "lost"],
                   [[f"{e['rate_hz']:g}", e["receive"], f"{e['one_way_us']['p50']:.0f}", f"{e['one_way_us']['p99']:.0f}",
                     f"{e['round_trip_us']['p50']:.0f}", e["lost"]] for e in res["echo"]])]
    lines += ["", "## Thrusters x batch (issue 11)", "",
              "Per run: CPU % of a core of each process over the run; the monitor's CPU per sample is its process CPU "
              "from the moment its classifier was ready until the plant was done, divided by the samples, and of it the "
              "main thread's (the Python loop: decode, pipeline, classifier, strategy, puts; the rest is Zenoh's threads); "
              "compute per sample is the wall time in its pipeline stages (the split below; it includes waits for the "
              "core); the arithmetic floor is the monitor's features, classifier and strategy alone on the run's shape "
              "(above). The bench has no separate router: the monitor's session listens and routes (the demo and the "
              "drill run one).", ""]
    echo = {(e["rate_hz"], e["receive"]): e for e in res["echo"]}
    rows = []
    for r in res["runs"]:
        lo = r["latency_to_monitor_output_us"]
        e = echo.get((r["rate_hz"], r["receive"]))
        cpu, main = r.get("monitor_cpu_us_per_sample"), r.get("monitor_main_thread_cpu_us_per_sample")
        fl, over = r.get("arithmetic_floor_us_per_sample"), r.get("monitor_cpu_over_floor")
        rows.append([r["thrusters"], r["batch"], f"{r['rate_hz']:g}", r["receive"],
                     f"{r['cpu_percent']['sim']:.0f} / {r['cpu_percent']['monitor']:.0f}",
                     f"{'-' if cpu is None else f'{cpu:.1f}'} ({'-' if main is None else f'{main:.1f}'})",
                     f"{'-' if fl is None else f'{fl:.1f}'} ({'-' if over is None else f'{over:.1f}x'})",
                     f"{r['monitor_compute_us_per_sample']:.1f}", f"{lo['p50']:.0f} / {lo['p99']:.0f}",
                     f"{(lo['p50'] - e['one_way_us']['p50']) if e else float('nan'):+.0f}", r["lost"], r["missing"]])
    lines.append(table(["thrusters", "batch", "rate Hz", "receive", "CPU % plant / monitor",
                        "monitor CPU us/sample (main thread)", "arithmetic floor us/sample (CPU over it)",
                        "monitor compute us/sample",
                        "scheduled time to state p50 / p99 us", "p50 vs echo", "lost", "missing"], rows))
    rows = []
    for r in res["runs"]:
        lo, bk, cmd = r["latency_to_monitor_output_us"], r["latency_back_at_plant_us"], r["command_back_us"]
        e = echo.get((r["rate_hz"], r["receive"]))
        added = lo["p50"] - e["one_way_us"]["p50"] if e else float("nan")
        rows.append([f"{r['rate_hz']:g}", r["thrusters"], r["receive"], f"{lo['p50']:.0f} / {lo['p99']:.0f}", f"{added:+.0f}",
                     f"{_p(bk):.0f} / {_p(bk, 'p99'):.0f}", f"{_p(cmd):.0f} ({cmd['n'] if cmd else 0})", r["lost"], r["missing"]])
    lines += ["", "## Simulator + monitor: latency", "",
              table(["rate Hz", "thrusters", "receive", "to monitor output p50 / p99", "monitor-added p50 vs echo",
                     "state back at plant p50 / p99", "command back at plant p50 (n)", "lost", "missing"], rows)]
    stages = list(res["runs"][0]["stage_us_per_sample"]) if res["runs"] else []
    rows = [[f"{r['rate_hz']:g}", r["thrusters"], r["receive"], f"{r['monitor_compute_us_per_sample']:.1f}",
             *(f"{v:.1f}" for v in r["stage_us_per_sample"].values()),
             f"{r['cpu_percent']['sim']:.0f} / {r['cpu_percent']['monitor']:.0f}", f"{r['monitor_compute_percent']:.0f}"]
            for r in res["runs"]]
    lines += ["", "## Simulator + monitor: cost", "",
              table(["rate Hz", "thrusters", "receive", "monitor compute us/sample", *stages, "CPU % sim / monitor",
                     "monitor compute %"], rows)]
    ic = res.get("input_cost")
    if ic:
        lines += ["", "## Cost of hostile input (Monitor.process, Rerun recorder on)", "",
                  f"Good one-sample message: {ic['good_us_per_message']:.1f} us; hostile message, mean over the drill's "
                  f"categories: {ic['bad_mean_us']:.1f} us ({ic['bad_mean_us'] / ic['good_us_per_message']:.2f}x).", "",
                  table(["category", "us per message"], [[k, f"{v:.1f}"] for k, v in sorted(ic["bad_us_per_message"].items())])]
    lines += ["", "Monitor compute % = time in the pipeline stages / wall time (in `spin` mode the CPU % is ~100 by design).",
              "", f"**Thrusters at 1 kHz on this machine:** {res['sustained_at_1khz']}", ""]
    return "\n".join(lines)


def _monitor_load(r) -> float:
    """% of a core the monitor needs: its CPU % when it blocks; when it spins (CPU ~100 % by design),
    the time in its pipeline stages (this leaves out Zenoh's receive threads, so it is a lower bound)."""
    return (r["monitor_compute_percent"] if r["receive"] == "spin" else r["cpu_percent"]["monitor"]) or 0.0


def sustained(runs) -> str:
    at1k = [r for r in runs if r["rate_hz"] == 1000]
    if not at1k:
        return "not measured (no 1 kHz run)"
    ok = [r for r in at1k if r["lost"] == 0 and r["missing"] == 0 and _monitor_load(r) < 90
          and r["latency_to_monitor_output_us"]["p99"] < 1e4]
    best = max((r["thrusters"] for r in ok), default=0)
    per = max(_monitor_load(r) / r["thrusters"] for r in at1k)
    sim_per = max((r["cpu_percent"]["sim"] or 0) / r["thrusters"] for r in at1k)
    est = int(90 // max(per, 1e-9))
    return (f"{best} measured without loss and with p99 under 10 ms (largest tested count); ~{est} estimated for "
            f"the monitor alone on its core from its load per thruster ({per:.1f} % of a core, worst mode); the "
            f"simulator that stands in for the drives costs {sim_per:.1f} % of a core per thruster and is the "
            f"harness's limit")


def latency_figure(runs: list[dict], path: Path) -> Path | None:
    """The latency CDF of every run (sample's scheduled time to the monitor's output), if matplotlib
    is installed (the [reports] extra; it also comes with filterpy)."""
    try:
        from propvent.training import figures
        figures.plt()
    except RuntimeError:
        print("bench: no matplotlib, no latency CDF (pip install -e '.[reports]')", file=sys.stderr)
        return None
    curves = {f"{r['rate_hz']:g} Hz x {r['thrusters']}, batch {r['batch'] or 'auto'}, {r['receive']}":
              (r["latency_bins_us"]["upper_edges"], r["latency_bins_us"]["counts"]) for r in runs if r.get("latency_bins_us")}
    if not curves:
        return None
    return figures.latency_cdf(curves, path, "propvent bench: latency to the monitor's output")
