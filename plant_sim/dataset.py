"""Batch generator: all conditions stepped together as arrays, one Parquet file per condition.

Same model code as the real-time publisher (propvent.plant_sim.plant.Plant); for the same seed a condition's
samples do not depend on the block size or on which other conditions run beside it.
"""
from __future__ import annotations

import functools
import json
import platform
import time
from pathlib import Path

import numpy as np

from ..core.conditions import Condition
from ..core.constants import MODES
from ..chain.debounce import DebouncedSwitch
from .plant import Plant, condition_seed
from .truth import category, label_states

# acc_z_stern [m/s^2, z up] and pitch_rate [rad/s, bow-up positive]: the motion reference unit at the stern
# (measured, with its noise and bias; configs/plant.toml [sensors])
SIGNAL_COLUMNS = ("seq", "t_sim", "i_a", "i_b", "i_c", "speed_rpm", "mode", "acc_z_stern", "pitch_rate")
# v: ventilated fraction [-]; h_on_R: inception submergence h/R [-]; z_stern: true vertical motion at the stern [m, z up]
TRUTH_COLUMNS = ("lam", "h_over_R", "beta_T", "beta_Q", "v", "h_on_R", "Q_m", "Q_p", "T_p", "Q_c", "shaft_rpm", "u",
                 "zeta_p", "heave", "pitch", "z_stern", "P_m", "level", "state")


class TruthSwitching:
    """Switch commands for training data, so the data hold both control modes the way a monitor in
    closed loop produces them (adverse mode changes the signals): each ventilation episode (true
    level >= partial) is answered with adverse mode with probability `p_act` (seeded), through the
    monitor's own DebouncedSwitch with its debounce and hold times. configs/plant.toml [dataset]."""

    def __init__(self, conditions, p_act: float, debounce: float, hold: float, seed: int, sea: str,
                 false_rate: float = 0.0, block_s: float = 0.01):
        n = len(conditions)
        # one generator per condition, so a condition's schedule does not depend on the others beside it
        self.rngs = [np.random.default_rng(condition_seed(seed, c, sea).spawn(5)[4]) for c in conditions]
        self.switches = [DebouncedSwitch(debounce, hold) for _ in range(n)]
        self.p_act = p_act
        self.prev = np.zeros(n, dtype=int)
        self.act = np.zeros(n, dtype=bool)
        self.p_false = false_rate * block_s   # chance per block of a false trigger outside ventilation
        self.false_until = np.zeros(n)

    def update(self, plant: Plant, t: float, level: np.ndarray):
        for c, sw in enumerate(self.switches):
            if level[c] > 0 and self.prev[c] == 0:
                self.act[c] = self.rngs[c].random() < self.p_act
            if level[c] == 0 and self.rngs[c].random() < self.p_false:
                self.false_until[c] = t + sw.debounce + 0.1   # a monitor's false alarm: adverse without ventilation
            trigger = (level[c] > 0 and self.act[c]) or t < self.false_until[c]
            plant.set_mode(sw.update(t, bool(trigger)), c)
        self.prev = level.copy()


def simulate(params, conditions, duration, rate=1000.0, sea="regular", seed=0, block=None, progress=False,
             switching: bool | None = None):
    """Run the plant for `duration` s and return one dict of columns per condition (numpy arrays).
    switching: apply TruthSwitching (default: configs/plant.toml [dataset] switching); commands take
    effect at block boundaries of `switch_block` samples."""
    plant = Plant(params, conditions, sea, seed, rate)
    total = int(round(duration * rate))
    ds = params.get("dataset", {})
    switching = ds.get("switching", False) if switching is None else switching
    sw = None
    if switching:
        sw = TruthSwitching(conditions, ds["p_act"], ds["debounce"], ds["hold"], seed, sea,
                            ds.get("false_switch_rate", 0.0), ds["switch_block"] / rate)
        block = ds["switch_block"]
    block = block or int(rate)
    parts = []
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=int(round(total / rate)), unit="sim-s", desc=f"{sea} x{len(conditions)}", leave=False,
                   mininterval=2.0)
        shown = 0
    done = 0
    while done < total:
        m = min(block, total - done)
        parts.append(plant.step(m))
        done += m
        if sw is not None:
            sw.update(plant, done / rate, parts[-1]["level"][:, -1])
        if bar is not None and int(done / rate) > shown:
            bar.update(int(done / rate) - shown)
            shown = int(done / rate)
    if bar is not None:
        bar.close()
    out = []
    for c in range(len(conditions)):
        cat = lambda k: np.concatenate([p[k][c] for p in parts])  # noqa: E731
        i_abc = cat("i_abc")
        cols = {"seq": cat("seq").astype(np.int64), "t_sim": cat("t_sim"), "i_a": i_abc[:, 0], "i_b": i_abc[:, 1],
                "i_c": i_abc[:, 2], "speed_rpm": cat("speed_rpm"),
                "mode": np.array(MODES, dtype=object)[cat("mode")],
                "acc_z_stern": cat("acc_z_stern"), "pitch_rate": cat("pitch_rate")}
        for k in TRUTH_COLUMNS[:-1]:
            cols[k] = cat(k).astype(np.int8 if k == "level" else np.float32)
        cols["state"] = label_states(cols["level"])
        out.append(cols)
    return out


def _simulate_part(job):
    params, conditions, duration, rate, sea, seed, switching, progress, reduce = job
    runs = simulate(params, conditions, duration, rate, sea, seed, progress=progress, switching=switching)
    return runs if reduce is None else [reduce(c, r) for c, r in zip(conditions, runs)]


def simulate_parallel(params, conditions, duration, rate=1000.0, sea="regular", seed=0, jobs=1, progress=False,
                      switching=None, reduce=None):
    """`simulate` with the conditions split over `jobs` processes (still arrays inside each). A
    condition's samples do not depend on which others run beside it, so the result is the same;
    the switching schedule's random draws are per condition too (TruthSwitching seeds per condition).
    reduce(condition, columns) -> result, if given, runs where the condition was simulated and only its
    result comes back (writing a file, a summary): 600 s of one condition is ~130 MB of columns, which
    a pickle back to the parent would spend seconds on."""
    jobs = max(1, min(int(jobs), len(conditions)))
    if jobs == 1:
        return _simulate_part((params, conditions, duration, rate, sea, seed, switching, progress, reduce))
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor
    parts = [conditions[i::jobs] for i in range(jobs)]
    with ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn")) as ex:
        results = list(ex.map(_simulate_part, [(params, p, duration, rate, sea, seed, switching, progress and i == 0,
                                                reduce) for i, p in enumerate(parts)]))
    by_cond = {}
    for p, res in zip(parts, results):
        for c, r in zip(p, res):
            by_cond[id(c)] = r
    return [by_cond[id(c)] for c in conditions]


def state_shares(state) -> dict:
    return {str(s): float(np.mean(state == s)) for s in (1, 2, 3, 4)}


def write_dataset(out_dir, params, conditions: list[Condition], duration, rate=1000.0, sea="regular", seed=0,
                  progress=True, jobs=1) -> dict:
    """Simulate and write <out_dir>/cond_XX_<sea>.parquet plus manifest.json; returns the manifest."""
    from ..core import config

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    entries = simulate_parallel(params, conditions, duration, rate, sea, seed, jobs, progress=progress,
                                reduce=functools.partial(_write_condition, str(out), sea, seed, rate))
    sim_wall = time.perf_counter() - t0
    manifest = {
        "kind": "propvent-dataset", "sea": sea, "seed": seed, "rate": rate, "duration": duration,
        "config_hash": config.digest(params), "plant_params": params,
        "versions": _versions(), "plant_backend": "numba" if _numba() else "numpy", "simulate_wall_s": round(sim_wall, 2),
        "realtime_factor": round(duration * len(conditions) / sim_wall, 1), "conditions": entries,
    }
    path = out / "manifest.json"
    existing = json.loads(path.read_text()) if path.exists() else {}
    runs_by_sea = existing.get("runs", {}) if existing.get("kind") == "propvent-dataset-dir" else {}
    runs_by_sea[sea] = manifest
    path.write_text(json.dumps({"kind": "propvent-dataset-dir", "runs": runs_by_sea}, indent=1))
    (out / f"conditions_{sea}.md").write_text(conditions_table(manifest))
    return manifest


def _write_condition(out: str, sea: str, seed: int, rate: float, c: Condition, cols: dict) -> dict:
    """One condition's columns -> <out>/cond_XX_<sea>.parquet (in the process that simulated it);
    returns its manifest entry."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    name = f"cond_{c.no:02d}_{sea}.parquet" if c.no else f"cond_w{c.wind:g}_T{c.period:g}_H{c.hs:g}_{sea}.parquet"
    table = pa.table({k: (pa.array(v.tolist()) if v.dtype == object else v) for k, v in cols.items()})
    meta = {"condition": json.dumps(c.__dict__), "sea": sea, "seed": str(seed), "rate": str(rate)}
    pq.write_table(table.replace_schema_metadata(meta), Path(out) / name, compression="zstd")
    return {"file": name, **c.__dict__, "category": category(cols["level"]),
            "state_share": state_shares(cols["state"]), "samples": len(cols["seq"])}


def conditions_table(manifest: dict) -> str:
    """Markdown table: each condition's Table 1 inputs, category and share of each state."""
    lines = [f"{manifest['sea']} seas, {manifest['duration']:g} s per condition at {manifest['rate']:g} Hz, seed "
             f"{manifest['seed']} (`propvent dataset --sea {manifest['sea']} --duration {manifest['duration']:g}`); "
             f"simulated and written at {manifest['realtime_factor']:g}x real time in aggregate", "",
             "| no | wind m/s | period s | Hs m | application | category | state 1 | state 2 | state 3 | state 4 |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for e in manifest["conditions"]:
        sh = e["state_share"]
        lines.append(f"| {e['no']} | {e['wind']:g} | {e['period']:g} | {e['hs']:g} | {e['application']} | {e['category']} | "
                     + " | ".join(f"{sh[k]:.3f}" for k in "1234") + " |")
    cats = [e["category"] for e in manifest["conditions"]]
    lines += ["", "Categories: " + ", ".join(f"{c}: {cats.count(c)} conditions" for c in (1, 2, 3)), ""]
    return "\n".join(lines)


def read_condition(path) -> dict:
    """Read one condition's Parquet file back into numpy columns (clear error if missing)."""
    import pyarrow.parquet as pq
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"dataset file {path} not found: generate it with `propvent dataset --out {path.parent}`")
    t = pq.read_table(path)
    return {k: t[k].to_numpy(zero_copy_only=False) for k in t.column_names}


def _numba() -> bool:
    from . import compiled
    return compiled.available()


def _versions() -> dict:
    import importlib.metadata as md
    v = {"python": platform.python_version()}
    for p in ("propvent", "numpy", "scipy", "xgboost", "pyarrow", "numba"):
        try:
            v[p] = md.version(p)
        except md.PackageNotFoundError:
            pass
    return v
