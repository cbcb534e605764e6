"""Microbenchmark: CPU cost of Recorder logging at the monitor's 1 kHz rate.

    python -m propvent.monitor.bench_recording [--rows 20000] [--columns 10]

For each send method ("columns" = one send_columns per entity, "record_batch" = one Arrow
batch for all entities) and flush_every 100/200/1000, logs `rows` samples x `columns`
scalars to a temporary .rrd, as fast as possible (the cost, not the pacing, is measured),
either one log_rows call per sample (the monitor's pattern) or 100 samples per call.
Prints, per row of `columns` scalars (flush and close amortised in):
  caller us/row -- time spent inside Recorder calls (what the 1 kHz loop pays),
  cpu us/row    -- process CPU time incl. Rerun's background encoder/writer threads,
                   minus the benchmark loop's own cost (measured with a disabled Recorder),
and the p50/p99/max of single calls (a flush is a spike the 1 kHz loop must absorb).
Each configuration runs --repeats times; the medians are printed.
A baseline of one rr.log per scalar is printed for contrast.
Timing noise on a shared VM is large: compare rows within one run.
"""
from __future__ import annotations

import argparse
import tempfile
import time
import uuid
from pathlib import Path

import numpy as np

from .recording import Recorder

KEYS = ["signals/i_a", "signals/i_b", "signals/i_c", "signals/speed_rpm", "features/rms",
        "features/rms_smooth", "features/speed_smooth", "features/rate", "state/predicted",
        "latency/total_us", "state/p/1", "state/p/2", "state/p/3", "state/p/4"]


def _keys(n: int) -> list[str]:
    return KEYS[:n] if n <= len(KEYS) else KEYS + [f"features/extra_{i}" for i in range(n - len(KEYS))]


def bench_recorder(path: Path | None, rows: int, ncols: int, flush_every: int, block: int = 1,
                   method: str = "columns") -> dict:
    keys = _keys(ncols)
    rng = np.random.default_rng(0)
    data = rng.standard_normal((ncols, rows))
    rec = Recorder(path if path is not None else None, flush_every=flush_every, method=method)
    calls = []
    cpu0 = time.process_time()
    t_start = time.perf_counter_ns()
    for i in range(0, rows, block):
        seq = np.arange(i, i + block)
        cols = {k: data[j, i:i + block] for j, k in enumerate(keys)}
        t0 = time.perf_counter_ns()
        rec.log_rows(seq, seq * 1e-3, cols)
        calls.append(time.perf_counter_ns() - t0)
    t_log = time.perf_counter_ns() - t_start
    t0 = time.perf_counter_ns()
    rec.close()
    t_close = time.perf_counter_ns() - t0
    cpu_us = (time.process_time() - cpu0) * 1e6
    c = np.asarray(calls) / 1e3
    total_us = (sum(calls) + t_close) / 1e3  # time inside the Recorder, incl. close
    return {"flush_every": flush_every, "block": block, "us_per_row": total_us / rows,
            "us_per_scalar": total_us / rows / ncols, "cpu_us_per_row": cpu_us / rows, "call_p50_us": float(np.percentile(c, 50)),
            "call_p99_us": float(np.percentile(c, 99)), "call_max_us": float(c.max()),
            "close_ms": t_close / 1e6, "loop_s": t_log / 1e9,
            "file_kb": path.stat().st_size / 1024 if path is not None else 0.0}


def bench_median(path: Path, rows: int, ncols: int, flush_every: int, block: int, method: str,
                 repeats: int, harness_cpu: float) -> dict:
    runs = []
    for k in range(repeats):
        p = path.with_name(f"{path.stem}_{k}.rrd")
        runs.append(bench_recorder(p, rows, ncols, flush_every, block, method))
        p.unlink()
    out = {key: float(np.median([r[key] for r in runs])) for key in runs[0]}
    out["cpu_us_per_row"] -= harness_cpu
    return out


def bench_rr_log(path: Path, rows: int, ncols: int) -> dict:
    import rerun as rr
    keys = _keys(ncols)
    rec = rr.RecordingStream("propvent-bench", recording_id=str(uuid.uuid4()))
    rec.save(str(path))
    data = np.random.default_rng(0).standard_normal((ncols, rows))
    cpu0 = time.process_time()
    t0 = time.perf_counter_ns()
    for i in range(rows):
        rec.set_time("seq", sequence=i)
        rec.set_time("sim_time", duration=i * 1e-3)
        for j, k in enumerate(keys):
            rec.log(k, rr.Scalars(data[j, i]))
    rec.flush()
    rec.disconnect()
    total_us = (time.perf_counter_ns() - t0) / 1e3
    return {"us_per_row": total_us / rows, "us_per_scalar": total_us / rows / ncols,
            "cpu_us_per_row": (time.process_time() - cpu0) * 1e6 / rows}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=20000, help="samples per configuration (20 s at 1 kHz)")
    ap.add_argument("--columns", type=int, default=10, help="scalars per sample")
    ap.add_argument("--baseline-rows", type=int, default=2000, help="rows for the rr.log baseline")
    ap.add_argument("--method", choices=["columns", "record_batch", "both"], default="both")
    ap.add_argument("--repeats", type=int, default=3, help="runs per configuration (median printed)")
    args = ap.parse_args(argv)
    methods = ["columns", "record_batch"] if args.method == "both" else [args.method]
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        print(f"Recorder: {args.rows} rows x {args.columns} scalars per configuration, to a temporary .rrd")
        print(f"{'method':>12} {'flush_every':>11} {'rows/call':>9} {'caller us/row':>13} {'us/scalar':>9} "
              f"{'cpu us/row':>10} {'call p50':>8} {'call p99':>8} {'call max':>8} {'close ms':>8} {'file kB':>7}")
        harness = {b: float(np.median([bench_recorder(None, args.rows, args.columns, 200, b)["cpu_us_per_row"]
                                       for _ in range(args.repeats)])) for b in (1, 100)}
        for method in methods:
            for block in (1, 100):
                for fe in (100, 200, 1000):
                    r = bench_median(d / f"{method}_fe{fe}_b{block}.rrd", args.rows, args.columns, fe,
                                     block, method, args.repeats, harness[block])
                    print(f"{method:>12} {fe:>11} {block:>9} {r['us_per_row']:>13.2f} {r['us_per_scalar']:>9.3f} "
                          f"{r['cpu_us_per_row']:>10.2f} {r['call_p50_us']:>8.1f} {r['call_p99_us']:>8.1f} "
                          f"{r['call_max_us']:>8.0f} {r['close_ms']:>8.2f} {r['file_kb']:>7.0f}")
        b = bench_rr_log(d / "rrlog.rrd", args.baseline_rows, args.columns)
        print(f"baseline rr.log per scalar ({args.baseline_rows} rows): {b['us_per_row']:.1f} us/row, "
              f"{b['us_per_scalar']:.2f} us/scalar, cpu {b['cpu_us_per_row']:.1f} us/row")
        print(f"(call p50/p99/max: single log_rows calls in us; with 100 rows/call they cover 100 rows; "
              f"loop cost subtracted from cpu: {harness[1]:.2f} / {harness[100]:.2f} us/row)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
