"""Per-call cost of one-row classification: XGBoost inplace_predict vs the compiled and ONNX paths;
the block path's cost per stage.

    python -m propvent.bench_classifier [--calls 5000] [--depth 4] [--rounds 50 200] [--cpu 1] [--gap-ms 1]
    python -m propvent.bench_classifier --monitor-path [--model default] [--cpu 1] [--gap-ms 1]
    python -m propvent.bench_classifier --rows-vs-block [--model default] [--gap-ms 1]
    python -m propvent.bench_classifier --blocks [--thrusters 1 4 40] [--block 1 10] [--model default] [--gap-ms 1]
        [--strategy predict|horizon]

Trains synthetic multi:softprob models (4 features, 4 classes, nthread=1) and times single-row
calls with time.perf_counter_ns, GC disabled during each loop. Rows cycle through 1000 different
inputs. With --gap-ms the loop sleeps between calls as the monitor does between 1 kHz samples, so
the numbers include the cold-cache cost of waking up. Timing noise on the 2-vCPU VM is large:
compare medians and p90 within one run.

Rows:
  xgb inplace_predict   Booster.inplace_predict(row.reshape(1, -1)), nthread=1 (the raw baseline)
  Classifier[xgboost]   the fallback backend through the Classifier API
  ort session.run       onnxruntime InferenceSession.run with a feed dict (for reference; [onnx] extra)
  Classifier[onnx]      pre-bound io_binding ([onnx] extra)
  compiled one          Classifier[compiled].predict_proba_one(list): what the monitor pays

--monitor-path instead feeds 5000 encoded samples through `propvent.monitor.thruster.Monitor.process` (decode,
pipeline, classifier, strategy, decimated state publishing into a no-op) with the given model, once
per exact backend, and prints the per-stage cost per sample: the call in its real surroundings.

--rows-vs-block times the model's compiled classifier on one row (`predict_proba_one`) against one
call per block of 10 / 40 / 400 rows (`predict_proba`), in us per row.

--blocks runs the monitor's one detection loop on real plant streams (propvent.plant_sim.plant.Plant, K
conditions): chain/detector.py `step_block` over K Detectors on (K, n) blocks (the pipeline bank, one
classifier call per block, the strategies per sample), as the live monitor calls it, and prints us per
sample per stage for every K and n (wall clock; "cpu": the thread's CPU time over the same loop, which
a loaded machine does not inflate; no Zenoh, no decoding; --gap-ms g sleeps g x n ms between blocks,
the pace of samples arriving at 1 kHz). The K = 1, n = 1 row is also timed on the per-sample path
(each Detector's `one` and `decide`).
"""
from __future__ import annotations

import argparse
import gc
import os
import time

import numpy as np
import xgboost as xgb

from propvent.chain.classifier import Classifier, onnx_available

N_FEATURES, N_CLASSES = 4, 4


def _data(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, N_FEATURES)).astype(np.float32)
    score = X[:, 0] + 0.6 * X[:, 1] * X[:, 2] + 0.4 * X[:, 3] + 0.3 * rng.normal(size=n)
    return X, np.digitize(score, [-1.0, 0.0, 1.0])


def train(rounds: int, depth: int) -> xgb.Booster:
    X, y = _data(4000)
    params = {"objective": "multi:softprob", "num_class": N_CLASSES, "max_depth": depth,
              "eta": 0.1, "nthread": 1, "seed": 0}
    return xgb.train(params, xgb.DMatrix(X, y), rounds)


def time_calls(fn, rows: np.ndarray, calls: int, warmup: int = 300, gap_s: float = 0.0) -> tuple[float, float]:
    """(median, p90) microseconds per fn(row) call, sleeping gap_s between calls."""
    n = len(rows)
    for i in range(warmup):
        fn(rows[i % n])
    ts = np.empty(calls, np.int64)
    clock = time.perf_counter_ns
    gc_was_enabled = gc.isenabled()
    gc.disable()
    try:
        for i in range(calls):
            r = rows[i % n]
            t0 = clock()
            fn(r)
            ts[i] = clock() - t0
            if gap_s:
                time.sleep(gap_s)
    finally:
        if gc_was_enabled:
            gc.enable()
    us = ts / 1e3
    return float(np.median(us)), float(np.percentile(us, 90))


def bench(rounds: int, depth: int, calls: int, gap_s: float = 0.0) -> list[tuple[str, float, float]]:
    booster = train(rounds, depth)
    booster.set_param({"nthread": 1})
    rows = list(_data(1000, seed=1)[0])

    xgb_clf = Classifier(booster, backend="xgboost")
    compiled_clf = Classifier(booster, backend="compiled")
    lists = [r.tolist() for r in rows]
    few = max(calls // 3, 500)
    out = []
    out.append(("xgb inplace_predict", *time_calls(lambda r: booster.inplace_predict(r.reshape(1, -1)),
                                                   rows, few, gap_s=gap_s)))
    out.append(("Classifier[xgboost]", *time_calls(xgb_clf.predict_proba, rows, few, gap_s=gap_s)))
    fast = [("compiled", compiled_clf)]
    if onnx_available():
        onnx_clf = Classifier(booster, backend="onnx")
        runner = onnx_clf._runner
        sess, in_name, prob_name = runner.session, runner.input_name, runner.prob_name
        buf = np.zeros((1, N_FEATURES), np.float32)

        def ort_run(r):
            buf[0] = r
            return sess.run([prob_name], {in_name: buf})[0][0]
        out.append(("ort session.run", *time_calls(ort_run, rows, calls, gap_s=gap_s)))
        out.append(("Classifier[onnx]", *time_calls(onnx_clf.predict_proba, rows, calls, gap_s=gap_s)))
        fast.insert(0, ("onnx", onnx_clf))
    out.append(("compiled one", *time_calls(compiled_clf.predict_proba_one, lists, calls, gap_s=gap_s)))

    X = np.stack(rows)
    ref = booster.inplace_predict(X)
    for name, clf in fast:
        err = float(np.max(np.abs(clf.predict_proba(X) - ref)))
        out.append((f"({name} max |dp| on 1000 rows = {err:.2g})", float("nan"), float("nan")))
    return out


def monitor_path(model: str, backend: str, gap_s: float, n: int = 5000, warmup: int | None = None) -> dict:
    """Per-stage us per sample of Monitor.process on synthetic samples, with `backend` classifying; `warmup`
    samples run untimed first (default: the pipeline's warm-up and 0.5 s, so the timed samples are decided)."""
    from propvent.monitor.thruster import Monitor
    from propvent.core import wire

    mon = Monitor(model, "predict", publish_state=lambda b: None, publish_cmd=lambda b: None)
    if warmup is None:
        warmup = int(np.ceil(mon.settings.warmup_seconds * 1000)) + 500
    mon.classifier = Classifier(mon.classifier._booster, backend=backend)
    rng = np.random.default_rng(0)
    mru = mon.needs_mru            # an MRU model's stream carries the motion channels (else it is refused)
    payloads = [wire.encode_motor(1, i, i * 1_000_000, 1_000_000, i / 1000.0, "normal",
                                  np.array([[*rng.normal(0.0, 500.0, 3), 120.0 + rng.normal()]]),
                                  np.array([[rng.normal(0.0, 0.5), rng.normal(0.0, 0.02)]]) if mru else None)
                for i in range(n + warmup)]
    for b in payloads[:warmup]:
        mon.process(b)
    mon.stage_ns.update(dict.fromkeys(mon.stage_ns, 0))     # in place: the monitor's detector adds to it
    for b in payloads[warmup:]:
        mon.process(b)
        if gap_s:
            time.sleep(gap_s)
    out = {k: v / n / 1e3 for k, v in mon.stage_ns.items()}
    out["total"] = sum(out.values())
    return out


def rows_vs_block(model: str, gap_s: float, blocks=(1, 10, 40, 400), rows_total: int = 4000) -> list[tuple]:
    """(what, us per row median, p90) for the model's compiled classifier: one row per call
    (`predict_proba_one`) and one `predict_proba` call per block of n rows."""
    from propvent.chain.model_file import load_model, settings_for
    booster, manifest, _ = load_model(model)
    clf = Classifier(booster, backend="compiled")
    X = _plant_features(4, 1000, settings=settings_for(manifest))[0].reshape(-1, clf.n_features)
    lists = [r.tolist() for r in X]
    out = [("predict_proba_one (1 row)", *time_calls(clf.predict_proba_one, lists, rows_total, gap_s=gap_s))]
    for n in blocks:
        chunks = [X[i:i + n] for i in range(0, len(X) - n + 1, n)]
        med, p90 = time_calls(clf.predict_proba, chunks, max(200, rows_total // n), gap_s=gap_s)
        out.append((f"predict_proba block of {n}", med / n, p90 / n))
    return out


def _plant_features(K: int, samples: int, warmup: int = 500, seed: int = 0, settings=None):
    """K real plant streams (the 32 conditions, repeated), their features (with `settings`: a model's
    pipeline settings; default: the configured ones), and raw samples, the MRU's channels included (an
    MRU model's features read them)."""
    from propvent.chain.pipeline import PipelineBank
    from propvent.plant_sim.plant import Plant
    from propvent.core import conditions, config
    conds = conditions.parse("all")
    plant = Plant(config.plant_params(), [conds[k % len(conds)] for k in range(K)], "regular", seed, 1000.0)
    out = plant.step(warmup + samples)
    i_abc, speed, mode = out["i_abc"], out["speed_rpm"], out["mode"].astype(float)
    mru = np.stack([out["acc_z_stern"], out["pitch_rate"]], axis=2)        # (K, N, 2)
    feats = PipelineBank(settings, K=K).update_block(i_abc, speed, mode, mru=mru)
    return feats[:, warmup:], i_abc, speed, mode, mru, out["t_sim"], warmup


def blocks(model: str, K: int, n: int, gap_s: float, samples: int = 2000, per_sample: bool = False,
           strategy: str = "predict") -> dict:
    """us per sample per stage of the monitor's one detection loop (chain/detector.py: `step_block` on
    (K, n) blocks, or per_sample=True each Detector's `one` and `decide`) for K thrusters in blocks of n
    samples: the same objects and calls the live monitor makes, without Zenoh or decoding. strategy
    "horizon": with the shipped trigger model of the model's feature set, as the live monitor builds it.
    "strategy" is the loop's time less the pipeline's and the classifier's (the decisions and the
    loop's own Python)."""
    from propvent.chain.detector import Detector, step_block
    from propvent.chain.model_file import check_trigger, load_model, settings_for, shipped_name
    from propvent.chain.pipeline import PipelineBank

    booster, manifest, _ = load_model(model)       # checked against, and run with, the model's own feature set
    settings = settings_for(manifest)
    clf = Classifier(booster, backend="compiled")
    # untimed: the pipeline's warm-up (its windows and the strategy's no-decision time) and 0.5 s more, so
    # the timed samples are decided (a floor timed inside the warm-up has no strategy in it)
    lead = int(np.ceil(settings.warmup_seconds * settings.sample_rate)) + 500
    _, i_abc, speed, mode, mru, t_sim, warmup = _plant_features(K, samples, warmup=lead, settings=settings)
    trigger = None
    if strategy == "horizon":
        trig, thr, _ = check_trigger(shipped_name("horizon", settings.variant), settings)
        trigger = (Classifier(trig, backend="compiled"), thr)
    bank = PipelineBank(settings, K)
    stage = {"features": 0, "classifier": 0}
    dets = [Detector(strategy, settings, clf, trigger, bank, k, stage_ns=stage) for k in range(K)]
    ns = dict.fromkeys(("features", "classifier", "strategy"), 0)
    clock = time.perf_counter_ns
    ts = t_sim[0].tolist()
    if per_sample:
        ia, sp, md, mr = i_abc.tolist(), speed.tolist(), mode.tolist(), mru.tolist()
    cpu0 = None          # this thread's CPU time from the first timed block (a loaded machine's preemption
                         # inflates the wall-clock stages, not this)
    gc_was_enabled = gc.isenabled()
    gc.disable()
    try:
        for a in range(0, warmup + samples - n + 1, n):
            timed = a >= warmup
            if timed and cpu0 is None:
                cpu0 = time.thread_time_ns()
            f0, c0 = stage["features"], stage["classifier"]
            t0 = clock()
            if per_sample:
                for j in range(a, a + n):
                    for k, d in enumerate(dets):
                        FS, _, PS = d.one(ia[k][j], sp[k][j], md[k][j], mr[k][j])
                        d.decide([ts[j]], FS, PS)
            else:
                step_block(dets, ts[a:a + n], i_abc[:, a:a + n], speed[:, a:a + n], mode[:, a:a + n], mru[:, a:a + n])
            t3 = clock()
            if timed:
                df, dc = stage["features"] - f0, stage["classifier"] - c0
                ns["features"] += df
                ns["classifier"] += dc
                ns["strategy"] += t3 - t0 - df - dc
            if gap_s:
                time.sleep(gap_s * n)
    finally:
        if gc_was_enabled:
            gc.enable()
    cpu = time.thread_time_ns() - cpu0
    count = K * (samples // n) * n
    out = {k: v / count / 1e3 for k, v in ns.items()}
    out["total"] = sum(out.values())
    out["cpu"] = cpu / count / 1e3       # CPU time of the whole timed loop (the stages and the loop itself)
    return out


def floor(model: str, K: int, n: int, gap_s: float = 0.0, samples: int = 2000, repeat: int = 3,
          per_sample: bool = False, strategy: str = "predict") -> dict:
    """The arithmetic floor of K thrusters in blocks of n: `blocks` run `repeat` times, the median per stage
    (us per sample; what `--blocks` prints and `propvent bench` divides the monitor's CPU by)."""
    rs = [blocks(model, K, n, gap_s, samples, per_sample=per_sample, strategy=strategy) for _ in range(repeat)]
    return {k: float(np.median([x[k] for x in rs])) for k in rs[0]}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=5000, help="timed calls per ONNX row")
    ap.add_argument("--depth", type=int, default=4, help="max_depth of the trees")
    ap.add_argument("--rounds", type=int, nargs="+", default=[50, 200])
    ap.add_argument("--cpu", type=int, default=None, help="pin this process to one CPU")
    ap.add_argument("--gap-ms", type=float, default=0.0, help="sleep between calls (1 = a 1 kHz monitor)")
    ap.add_argument("--monitor-path", action="store_true", help="time Monitor.process per stage with --model instead")
    ap.add_argument("--model", default="default", help="with --monitor-path/--blocks/--rows-vs-block: a model name or path")
    ap.add_argument("--rows-vs-block", action="store_true", help="the model's classifier: one row per call vs blocks")
    ap.add_argument("--blocks", action="store_true", help="per-stage cost of the block path per K and n")
    ap.add_argument("--thrusters", type=int, nargs="+", default=[1, 4, 40], help="with --blocks: values of K")
    ap.add_argument("--block", type=int, nargs="+", default=[1, 10], help="with --blocks: samples per block n")
    ap.add_argument("--samples", type=int, default=2000, help="with --blocks: timed samples per thruster")
    ap.add_argument("--repeat", type=int, default=3, help="with --blocks: runs per row (the median is shown)")
    ap.add_argument("--strategy", choices=("predict", "horizon"), default="predict",
                    help="with --blocks: the strategy (horizon: with the shipped trigger model)")
    args = ap.parse_args(argv)
    if args.cpu is not None:
        os.sched_setaffinity(0, {args.cpu})   # before xgboost/onnxruntime start threads

    if args.rows_vs_block:
        print(f"compiled classifier, model {args.model}, us per row, {args.gap_ms:g} ms between calls")
        print(f"  {'call':<28} {'median':>8} {'p90':>8}")
        for name, med, p90 in rows_vs_block(args.model, args.gap_ms / 1e3):
            print(f"  {name:<28} {med:8.2f} {p90:8.2f}")
        return
    if args.blocks:
        print(f"monitor compute without Zenoh, model {args.model}, strategy {args.strategy}, us per sample per stage (median of "
              f"{args.repeat} runs), {args.gap_ms:g} ms per sample between blocks")
        print(f"  {'K':>3} {'n':>3} {'path':<11} {'features':>9} {'classifier':>11} {'strategy':>9} {'total':>7} {'cpu':>7}")
        for K in args.thrusters:
            for n in args.block:
                runs = [("block", False)] + ([("per-sample", True)] if n == 1 else [])
                for name, per in runs:
                    r = floor(args.model, K, n, args.gap_ms / 1e3, args.samples, args.repeat, per_sample=per,
                              strategy=args.strategy)
                    print(f"  {K:>3} {n:>3} {name:<11} {r['features']:9.2f} {r['classifier']:11.2f} "
                          f"{r['strategy']:9.2f} {r['total']:7.2f} {r['cpu']:7.2f}", flush=True)
        return
    if args.monitor_path:
        print(f"Monitor.process per sample, model {args.model}, us per stage, {args.gap_ms:g} ms between samples")
        for backend in ("compiled", "onnx") if onnx_available() else ("compiled",):
            r = monitor_path(args.model, backend, args.gap_ms / 1e3)
            print(f"  {backend:<9} " + "  ".join(f"{k} {v:.1f}" for k, v in r.items()))
        return

    print(f"single-row predict_proba, {N_FEATURES} features, {N_CLASSES} classes, "
          f"max_depth {args.depth}, per-call microseconds, {args.gap_ms:g} ms between calls")
    print(f"{'rounds':>6} {'trees':>5}  {'path':<24} {'median':>8} {'p90':>8}")
    for rounds in args.rounds:
        for name, med, p90 in bench(rounds, args.depth, args.calls, args.gap_ms / 1e3):
            if np.isnan(med):
                print(f"{'':>6} {'':>5}  {name}")
            else:
                print(f"{rounds:>6} {rounds * N_CLASSES:>5}  {name:<24} {med:8.1f} {p90:8.1f}")


if __name__ == "__main__":
    main()
