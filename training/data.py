"""Training rows: simulated streams replayed through the monitor's own pipeline, labels from truth.

Rows are pipeline outputs subsampled to `train_rate` after a warm-up; labels are the look-ahead
states 1..4 of propvent.plant_sim.truth. Splits: the paper's (29 training conditions + verification, random
70/30 inside training), time-blocked validation inside training conditions, leave-one-condition-out.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core.constants import FULL
from ..chain.pipeline import FeaturePipeline, PipelineSettings
from ..chain.stages import mode_values
from ..plant_sim.dataset import read_condition
from ..core import config
from ..core.wire import MRU_FIELDS


def training_config() -> dict:
    return config.load("training.toml")


ROWS_SCHEMA = 2   # bump when Rows gains or changes a field (the rows cache is keyed by it)
ORACLE_FEATURES = ("h_over_R", "h_over_R_lag0.25", "h_over_R_lag0.5", "h_over_R_lag1", "v", "beta_T", "dbeta_T",
                   "mode")   # the past truth a model could see only in simulation (the ceiling, not a monitor input)
ORACLE_LAGS = (0.25, 0.5, 1.0)   # s, lags of h/R in ORACLE_FEATURES


@dataclass
class Rows:
    """Feature rows with their labels and provenance (all arrays of equal length)."""
    X: np.ndarray          # (N, F) features, PipelineSettings.feature_names
    y: np.ndarray          # (N,) states 1..4
    cond: np.ndarray       # (N,) Table 1 condition number
    sea: np.ndarray        # (N,) 0 regular, 1 irregular
    t: np.ndarray          # (N,) simulation time, s
    category: np.ndarray   # (N,) category of the row's condition in its sea (1..3)
    ttf: np.ndarray        # (N,) time to the next full-ventilation sample, s (0 while full; inf if none follows)
    oracle_X: np.ndarray   # (N, len(ORACLE_FEATURES)) past truth at the row (evaluation ceiling only)

    def group(self) -> np.ndarray:
        """Stream id per row (condition and sea): rows of different streams are not neighbours."""
        return self.cond.astype(np.int64) * 2 + self.sea

    def full_within(self, horizon: float) -> np.ndarray:
        """Label of the horizon trigger: full ventilation within `horizon` s (or now)."""
        return self.ttf <= horizon

    def take(self, mask) -> "Rows":
        return Rows(*(getattr(self, f)[mask] for f in self.__dataclass_fields__))

    def __len__(self):
        return len(self.y)

    @staticmethod
    def concat(parts: list["Rows"]) -> "Rows":
        return Rows(*(np.concatenate([getattr(p, f) for p in parts]) for f in Rows.__dataclass_fields__))


SEAS = ("regular", "irregular")


def time_to_full(level, rate: float) -> np.ndarray:
    """Per sample, the time [s] until the next full-ventilation sample (0 while full, inf if none follows)."""
    level = np.asarray(level)
    idx = np.arange(len(level))
    full = np.flatnonzero(level == FULL)
    j = np.searchsorted(full, idx)
    nxt = np.append(full, np.iinfo(np.int64).max)[j]
    return np.where(j < len(full), (nxt - idx) / rate, np.inf)


def oracle_features(cols: dict, keep: np.ndarray, rate: float) -> np.ndarray:
    """ORACLE_FEATURES at the kept samples, from the simulation's truth columns (past values only)."""
    h = np.asarray(cols["h_over_R"], float)
    lagged = [h[np.maximum(keep - int(round(lag * rate)), 0)] for lag in ORACLE_LAGS]
    beta = np.asarray(cols["beta_T"], float)
    d = max(1, int(round(0.1 * rate)))                   # rate of beta_T over the last 0.1 s
    dbeta = (beta[keep] - beta[np.maximum(keep - d, 0)]) * rate / d
    v = np.asarray(cols["v"], float)[keep] if "v" in cols else np.full(len(keep), np.nan)
    return np.column_stack([h[keep], *lagged, v, beta[keep], dbeta, mode_values(cols["mode"])[keep]])


def stream_mru(cols: dict, settings: PipelineSettings):
    """A dataset stream's MRU channels (n, 2): acc_z_stern [m/s^2], pitch_rate [rad/s], as the wire's `mru`
    field carries them, when the settings read them; else None."""
    if not settings.inputs:
        return None
    missing = [c for c in MRU_FIELDS if c not in cols]
    if missing:
        raise ValueError(f"the {settings.variant} pipeline needs the dataset columns {missing}: regenerate the data "
                         "with `propvent dataset`")
    return np.column_stack([cols[c] for c in MRU_FIELDS])


def stream_rows(cols: dict, settings: PipelineSettings, train_rate: float, warmup: float, cond_no: int, sea: str,
                cat: int) -> Rows:
    """Replay one condition's 1 kHz stream through the pipeline and subsample it."""
    rate = settings.sample_rate
    step = max(1, int(round(rate / train_rate)))
    i_abc = np.column_stack([cols["i_a"], cols["i_b"], cols["i_c"]])
    mru = stream_mru(cols, settings)
    if settings.heave and mru is not None:      # the motion variant: its heave estimate settles first
        warmup = max(warmup, float(settings.heave["settle"]))
    feats = FeaturePipeline(settings).replay(i_abc, cols["speed_rpm"], cols["mode"], mru)
    keep = np.arange(int(round(warmup * rate)), len(feats), step)
    n = len(keep)
    return Rows(feats[keep], cols["state"][keep].astype(np.int8), np.full(n, cond_no, np.int16),
                np.full(n, SEAS.index(sea), np.int8), cols["t_sim"][keep], np.full(n, cat, np.int8),
                time_to_full(cols["level"], rate)[keep], oracle_features(cols, keep, rate))


def dataset_manifest(data_dir: Path, sea: str) -> dict:
    path = Path(data_dir) / "manifest.json"
    if not path.exists():
        raise FileNotFoundError(f"{path} not found: generate the data with "
                                f"`propvent dataset --sea {sea} --out {data_dir}`")
    runs = json.loads(path.read_text())["runs"]
    if sea not in runs:
        raise FileNotFoundError(f"{path} has no {sea} run: `propvent dataset --sea {sea} --out {data_dir}`")
    return runs[sea]


def load_rows(seas=SEAS, settings: PipelineSettings | None = None, cfg: dict | None = None,
              data_root: str | None = None, use_cache=True) -> tuple[Rows, dict]:
    """All conditions of the given seas as Rows, plus provenance (dataset hashes, categories).
    Cached as an .npz next to the data, keyed by dataset and pipeline settings."""
    cfg = cfg or training_config()
    settings = settings or PipelineSettings.from_config()
    root = Path(data_root or cfg["data"]["root"])
    parts, info = [], {"datasets": {}, "categories": {}}
    for sea in seas:
        d = root / sea
        man = dataset_manifest(d, sea)
        if float(man["rate"]) != settings.sample_rate:
            raise ValueError(f"{d / 'manifest.json'}: the {sea} dataset was generated at {man['rate']:g} Hz but the "
                             f"pipeline (configs/pipeline.toml sample_rate) is designed for {settings.sample_rate:g} Hz; "
                             f"regenerate it with `propvent dataset --rate {settings.sample_rate:g}` or change sample_rate "
                             f"(and retrain)")
        key = config.digest({"data": man["config_hash"], "seed": man["seed"], "dur": man["duration"],
                             "conds": [c["no"] for c in man["conditions"]], "pipe": settings.as_dict(),
                             "rate": cfg["rows"]["train_rate"], "warm": cfg["rows"]["warmup"], "schema": ROWS_SCHEMA})
        info["datasets"][sea] = {"dir": str(d), "config_hash": man["config_hash"], "seed": man["seed"],
                                 "duration": man["duration"], "rows_key": key}
        info["categories"][sea] = {str(c["no"]): c["category"] for c in man["conditions"]}
        cache = d / f"rows_{key}.npz"
        if use_cache and cache.exists():
            z = np.load(cache)
            parts.append(Rows(*(z[f] for f in Rows.__dataclass_fields__)))
            continue
        sea_parts = []
        for c in man["conditions"]:
            cols = read_condition(d / c["file"])
            sea_parts.append(stream_rows(cols, settings, cfg["rows"]["train_rate"], cfg["rows"]["warmup"], c["no"],
                                         sea, c["category"]))
        rows = Rows.concat(sea_parts)
        if use_cache:
            np.savez(cache, **{f: getattr(rows, f) for f in Rows.__dataclass_fields__})
        parts.append(rows)
    return Rows.concat(parts), info


# --- splits -------------------------------------------------------------------------------------

def verification_conditions(categories: dict, cfg: dict | None = None) -> list[int]:
    """The paper holds out one condition of each category (5, 26, 31 in its model). Rule here, fixed
    before any model is trained: per category, the paper's condition if it has that category in our
    regular-sea model, else the highest-numbered Table 1 condition of that category."""
    cfg = cfg or training_config()
    paper = cfg["splits"]["paper_verification"]
    cats = {int(k): v for k, v in categories.items()}
    chosen = []
    for cat in (1, 2, 3):
        members = [n for n in sorted(cats) if cats[n] == cat]
        if not members:
            continue
        from_paper = [n for n in paper if cats.get(n) == cat and n not in chosen]
        chosen.append(from_paper[0] if from_paper else members[-1])
    return sorted(chosen)


def held_out_conditions(info: dict, cfg: dict | None = None) -> list[int]:
    """`verification_conditions` for the rows `load_rows` returned: categories of the regular sea
    when it was loaded, else of the one sea there is (the same rule for tune, train and evaluate)."""
    cats = info["categories"].get("regular") or next(iter(info["categories"].values()))
    return verification_conditions(cats, cfg)


def random_split(n: int, test_fraction: float, seed: int):
    """The paper's random split of samples (it leaks neighbouring samples of one series into both sides)."""
    rng = np.random.default_rng(seed)
    idx = rng.permutation(n)
    k = int(round(n * (1 - test_fraction)))
    train = np.zeros(n, bool)
    train[idx[:k]] = True
    return train, ~train


def time_block_split(rows: Rows, val_fraction: float):
    """Honest validation inside training conditions: the last val_fraction of each (condition, sea)
    stream in time is validation, the rest training."""
    val = np.zeros(len(rows), bool)
    for c in np.unique(rows.cond):
        for s in np.unique(rows.sea):
            m = (rows.cond == c) & (rows.sea == s)
            if m.any():
                t = rows.t[m]
                cut = t.min() + (1 - val_fraction) * (t.max() - t.min())
                val[np.flatnonzero(m)[t > cut]] = True
    return ~val, val
