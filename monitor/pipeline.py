"""The streaming feature pipeline: phase currents and speed in, the paper's four features out.

One implementation, three drivers (principle 1). Each recursion is written once, as a function of
plain numbers that works unchanged on Python floats and on numpy arrays (`kalman_step`,
`ordered_sum`, `mean_square`); every driver calls those functions, so the drivers cannot disagree:
- `FeaturePipeline.update` / `PipelineBank.update`: one sample of one thruster, Python floats (the
  live batch-1 path, ~2 us; numpy float32 scalars would compute in float32: pass floats);
- `PipelineBank.update_block`: n samples of K thrusters as arrays, state carried across blocks
  (the live block path; numpy across thrusters, or the float recursion per thruster when there are
  few of them, whichever is faster for the shape: both give the same bits);
- `FeaturePipeline.replay`: a whole stream (training), which is `update_block` on a fresh pipeline.
IEEE-754 double arithmetic is the same in Python and numpy (no fused multiply-add, no reordering),
so the three give bit-for-bit identical features; tests/test_pipeline.py proves it on real plant
streams with random block sizes, restarts and mode changes.

Stages. The pipeline is a chain of `Stage`s over named signals. The raw inputs are ``i_a``, ``i_b``,
``i_c`` [A], ``speed_rpm`` and ``drive_mode`` ("normal"/"adverse" or 0/1); each stage reads named
signals and adds its own outputs; the features are the signals named in
`PipelineSettings.feature_names`. A stage holds the state of all K thrusters of a bank and has:
- ``step(k, *x) -> tuple``: one sample of thruster k, floats in, floats out;
- ``block(rows, *X) -> tuple``: X are (m, n) arrays for the thrusters ``rows`` (m,), out the same
  shape. The default runs ``step`` per thruster and sample (correct, slow); override it with a
  vectorised form that calls the same recursion function;
- ``reset(k)``: thruster k starts a new stream.
tests/test_pipeline.py::test_every_stage_block_equals_step runs every stage of the configured
pipeline both ways with random blocks and restarts, so a stage whose block form is wrong fails there.
To add a feature: write a Stage, append it in `build_stages`, name its output in
configs/pipeline.toml feature_names (models trained before then are refused: the manifest records
the settings).

Default stages:
- `RollingRMS`: per-phase RMS of the three phase currents over a fixed window (``i_rms_raw``);
- `SteadyKalman`: constant-velocity Kalman filter (value, rate) at its steady-state gain (filterpy's
  design, `design_kalman`); smooths speed and RMS current and gives their rates;
- `ControlMode`: the drive's own control mode as a number.
Features (SI): omega [rad/s], domega [rad/s^2], i_rms [A], di_rms [A/s] (the paper's four), and
mode (0 normal, 1 adverse): the drive's own control mode, carried by every sample, because adverse
mode (power control) changes how a ventilation looks in current and speed.
"""
from __future__ import annotations

import functools
import math
from dataclasses import asdict, dataclass
from typing import Sequence

import numpy as np

from core import drive
from core.constants import RPM

# raw signals of every sample: phase currents [A], measured speed [rpm], the drive's mode, and the
# optional motion reference unit's vertical acceleration at the stern [m/s^2, z up] (0 when absent:
# only the "motion" variant's stages read it, and a model records which inputs it needs)
INPUTS = ("i_a", "i_b", "i_c", "speed_rpm", "drive_mode", "acc_z_stern")
OPTIONAL_INPUTS = ("acc_z_stern",)
# block() runs numpy across thrusters when a block has at least this many of them, else the float
# recursion thruster by thruster (both exact; measured crossover on this VM, monitor.bench_classifier)
VECTOR_ROWS = 8
# update_block runs blocks of at most this many samples (m x n) through the per-sample path, which is
# cheaper than the ~25 us fixed cost of the array path at that size (measured on this VM)
SMALL_BLOCK = 12


PAPER_FEATURES = ("omega", "domega", "i_rms", "di_rms", "mode")


@dataclass(frozen=True)
class PipelineSettings:
    """Everything that shapes the features; stored in every model manifest. `variant` names the
    feature set (configs/pipeline.toml [variants]); `inputs` the optional raw inputs it needs."""
    sample_rate: float
    rms_window: float
    speed_q: float
    speed_r: float
    current_q: float
    current_r: float
    feature_names: tuple = PAPER_FEATURES
    variant: str = "paper"
    inputs: tuple = ()
    drive_model: dict | None = None    # the drive's and ship's constants (monitor/features.py TorqueLoss)
    episode: dict | None = None        # torque-loss episode thresholds (EpisodeClock)
    lags: dict | None = None           # lagged signals and lags [s] (Lags)
    heave: dict | None = None          # stern heave from the MRU (Submergence)
    forecast: dict | None = None       # the h/R forecaster's design: signals, lags, horizons (Forecast)
    forecaster: dict | None = None     # its fitted weights: a model's, not a setting (FITTED: not compared)

    @classmethod
    def from_config(cls, cfg: dict | None = None, variant: str | None = None):
        """configs/pipeline.toml (and the drive model from configs/plant.toml), for `variant` (default:
        the file's `variant`)."""
        from core import config
        if cfg is None:
            cfg = config.load("pipeline.toml")
        k = cfg["kalman"]
        variant = variant or cfg.get("variant", "paper")
        groups = cfg.get("variants", {}).get(variant, {}).get("groups")
        if groups is None and variant != "paper":
            raise ValueError(f"pipeline variant {variant!r} is not in configs/pipeline.toml [variants] "
                             f"({', '.join(cfg.get('variants', {})) or 'none'})")
        groups = groups or ["paper"]
        # only the parameters of the groups this variant uses: a change elsewhere does not refuse its models
        lags = ({"signals": list(cfg["lags"]["signals"]), "seconds": [float(x) for x in cfg["lags"]["seconds"]]}
                if "lags" in groups else None)
        heave = dict(cfg["heave"]) if "heave" in groups else None
        fc = None
        if "forecast" in groups:
            f = cfg["forecast"]
            fc = {"signals": list(f["drive_signals"]) + (list(f["motion_signals"]) if "heave" in groups else []),
                  "history": float(f["history"]), "step": float(f["step"]), "horizons": [float(h) for h in f["horizons"]],
                  "ridge": float(f["ridge"])}
        names = feature_group_names(groups, lags, heave, fc)
        inputs = tuple(OPTIONAL_INPUTS) if "heave" in groups else ()
        tl = cfg.get("torque_loss", {}) if {"torque_loss", "episode", "lags", "heave", "forecast"} & set(groups) else {}
        return cls(float(cfg["sample_rate"]), float(cfg["rms_window"]), float(k["speed"]["q"]), float(k["speed"]["r"]),
                   float(k["current"]["q"]), float(k["current"]["r"]), names, variant, inputs,
                   drive.drive_model(config.load(tl["drive_model"]), tl) if tl else None,
                   {"on": float(tl["episode_on"]), "off": float(tl["episode_off"])} if tl else None, lags, heave, fc)

    @property
    def warmup_seconds(self) -> float:
        """How long after a stream's first sample (or a gap) the features are valid [s]: the longest
        history a feature looks back over (RMS window, lags, the heave estimate's settling) plus the
        Kalman filters' settling (`kalman_settle_seconds`). Decisions wait this long (monitor/strategy.py
        WarmingUp). Derived from the settings, so it is not a setting of its own."""
        longest = self.rms_window
        if self.lags:
            longest = max(longest, max(self.lags["seconds"]))
        if self.heave and "acc_z_stern" in self.inputs:
            longest = max(longest, float(self.heave["settle"]), max(self.heave["lags"]))
        if self.forecast:
            longest = max(longest, float(self.forecast["history"]))
        return longest + kalman_settle_seconds(self)

    def as_dict(self) -> dict:
        """JSON-ready (lists, not tuples), as a manifest holds it."""
        import json
        return json.loads(json.dumps(asdict(self)))

    def mismatch(self, other: dict) -> list[str]:
        """The settings that differ in substance from a manifest's pipeline section, each named with
        both values (empty if they agree). Compared by what they mean (SETTING_RULES), never for
        floating-point noise: a model trained on another machine loads here (issue 17)."""
        return differences(other, self.as_dict())


def kalman_settle_seconds(settings: "PipelineSettings", residual: float = 1e-3) -> float:
    """Time [s] for the slower Kalman filter's start-up error to fall to `residual` of itself. At the
    steady-state gain k the error obeys e+ = (I - k H) F e; it shrinks per sample by the spectral radius
    of that matrix (for these designs a complex pair of modulus sqrt(1 - k0), ~0.986: ~0.5 s to 1e-3 at
    1 kHz) [calc]. Not a manifest value: the last bits of eigvals do not matter here. Cached (0.3 s per
    call on this VM: the filter design), so each thruster's monitor does not pay it again."""
    return _settle_seconds(settings.sample_rate, settings.speed_q, settings.speed_r, settings.current_q,
                           settings.current_r, residual)


@functools.lru_cache(maxsize=16)
def _settle_seconds(rate, speed_q, speed_r, current_q, current_r, residual) -> float:
    dt = 1.0 / rate
    worst = 0.0
    for q, r in ((speed_q, speed_r), (current_q, current_r)):
        F, k = design_kalman(dt, q, r)
        A = (np.eye(2) - np.outer(k, [1.0, 0.0])) @ F
        radius = float(np.abs(np.linalg.eigvals(A)).max())
        worst = max(worst, math.log(residual) / math.log(radius))
    return worst * dt


# --- comparing settings by what they mean ------------------------------------------------------
# Every value a manifest records is either copied from a config file's text (a window, a Kalman q, a
# lag: the same decimal parses to the same double on every machine, so any difference is a real change)
# or derived by computation (the drive model's torque constant, K_Q fit, inflow: core/drive.py), whose
# last bits may differ between machines' maths libraries. Names, integers, choices, list lengths and
# copied numbers are compared exactly; derived floats with a relative tolerance far below any physical
# change. A rule per path; paths not listed are exact.
DERIVED_RTOL = 1e-9     # relative: a 1e-9 change in a torque constant or K_Q is ~1e-6 N m of torque [calc]
SETTING_RULES = {f"drive_model.{k}": "derived" for k in drive.DERIVED}
SETTING_RULES["forecaster"] = "fitted"    # the forecaster's weights are the model's (like its trees): not compared


def _same(a, b, rule: str) -> bool:
    """One leaf: exact, or (rule "derived", both non-integer numbers) within DERIVED_RTOL."""
    if isinstance(a, bool) or isinstance(b, bool) or isinstance(a, str) or isinstance(b, str) or a is None or b is None:
        return type(a) is type(b) and a == b
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        if isinstance(a, int) and isinstance(b, int):
            return a == b                                   # integers (counts, windows in samples): exact
        if rule == "derived":
            return math.isclose(a, b, rel_tol=DERIVED_RTOL, abs_tol=0.0)
        return float(a) == float(b)
    return a == b


def differences(model, mine, path: str = "") -> list[str]:
    """Every path at which two settings trees differ in substance, as 'path: model X vs monitor Y'
    (a missing key, another type, another list length, a value outside its rule)."""
    rule = SETTING_RULES.get(path.split("[")[0], "exact")
    if rule == "fitted":
        return []
    if isinstance(model, dict) and isinstance(mine, dict):
        out = []
        for k in sorted(set(model) | set(mine), key=str):
            sub = f"{path}.{k}" if path else str(k)
            if model.get(k, None) is None and mine.get(k, None) is None:
                continue                                    # absent from an older manifest: a setting not used
            if k not in model or k not in mine:
                out.append(f"{sub}: model {model.get(k)!r} vs monitor {mine.get(k)!r}")
            else:
                out += differences(model[k], mine[k], sub)
        return out
    if isinstance(model, list) and isinstance(mine, list):
        if len(model) != len(mine):
            return [f"{path}: model {model!r} vs monitor {mine!r} (length {len(model)} vs {len(mine)})"]
        return [d for i, (a, b) in enumerate(zip(model, mine)) for d in differences(a, b, f"{path}[{i}]")]
    if isinstance(model, (dict, list)) or isinstance(mine, (dict, list)) or not _same(model, mine, rule):
        return [f"{path}: model {model!r} vs monitor {mine!r}"]
    return []


# --- the recursions, once: each works on Python floats and on numpy arrays alike --------------

def mean_square(a, b, c):
    """Per-phase mean square of three phase currents [A^2]."""
    return (a * a + b * b + c * c) / 3.0


def ordered_sum(terms):
    """terms[0] + terms[1] + ... added strictly left to right (builtin sum() of floats is compensated
    from Python 3.12 on, numpy's sum is pairwise: neither would match the other driver)."""
    it = iter(terms)
    s = next(it)
    for t in it:
        s = s + t
    return s


def kalman_step(v, r, z, dt, k0, k1):
    """One predict + update of the steady-state constant-velocity filter: (value, rate) after z."""
    pv = v + dt * r                      # predict
    e = z - pv                           # innovation
    return pv + k0 * e, r + k1 * e


def mode_values(mode) -> np.ndarray:
    """'adverse' -> 1.0, any other string -> 0.0 (numbers pass through as floats), elementwise."""
    m = np.asarray(mode)
    if m.dtype.kind == "U":
        return (m == "adverse").astype(float)
    if m.dtype.kind in "OS":                 # strings, numbers or both: as `mode_value` says
        return np.array([mode_value(x) for x in m.ravel().tolist()], float).reshape(m.shape)
    return m.astype(float)


def mode_value(mode) -> float:
    """`mode_values` for one sample."""
    if isinstance(mode, str):
        return 1.0 if mode == "adverse" else 0.0
    return float(mode)


# --- stages ---------------------------------------------------------------------------------

class Stage:
    """One recursion of the pipeline for a bank of K thrusters (see the module docstring).
    inputs/outputs: signal names read and produced, set by the constructor."""
    inputs: tuple[str, ...] = ()
    outputs: tuple[str, ...] = ()

    def __init__(self, K: int, inputs: Sequence[str], outputs: Sequence[str]):
        """Subclasses call this first, then allocate the state of all K thrusters."""
        self.K = int(K)
        self.inputs, self.outputs = tuple(inputs), tuple(outputs)

    def reset(self, k: int) -> None:
        """Thruster k starts afresh. Stateless stages need not override this."""

    def step(self, k: int, *x: float) -> tuple:
        raise NotImplementedError

    def block(self, rows: np.ndarray, *X: np.ndarray) -> tuple:
        """Default block form: `step` per thruster and sample (exact by construction)."""
        m, n = X[0].shape if X else (len(rows), 0)
        out = [np.empty((m, n)) for _ in self.outputs]
        lists = [x.tolist() for x in X]
        for i, k in enumerate(rows.tolist()):
            for j in range(n):
                y = self.step(k, *[x[i][j] for x in lists])
                for o, v in zip(out, y):
                    o[i, j] = v
        return tuple(out)


class RollingRMS(Stage):
    """Per-phase RMS over the last `n` samples: sqrt(mean of (i_a^2 + i_b^2 + i_c^2) / 3) [A].
    Before the window fills, the mean runs over the samples seen so far. The window sum is formed
    afresh each sample, oldest term first (no running sum, so nothing drifts over a voyage); the
    history starts as zeros, which add exactly nothing."""

    def __init__(self, K: int, n: int, inputs=("i_a", "i_b", "i_c"), outputs=("i_rms_raw",)):
        super().__init__(K, inputs, outputs)
        self.n = max(1, int(n))
        self.hist: list[list[float]] = [[0.0] * (self.n - 1) for _ in range(self.K)]  # oldest first
        self.count: list[int] = [0] * self.K

    def reset(self, k: int) -> None:
        self.hist[k] = [0.0] * (self.n - 1)
        self.count[k] = 0

    def step(self, k, a, b, c):
        ms = mean_square(a, b, c)
        h = self.hist[k]
        h.append(ms)
        s = ordered_sum(h)
        del h[0]
        cnt = self.count[k] + 1 if self.count[k] < self.n else self.n
        self.count[k] = cnt
        return (math.sqrt(s / cnt),)          # s >= 0: a sum of squares, formed afresh

    def block(self, rows, A, B, C):
        m, n = A.shape
        w = self.n
        rl = rows.tolist()
        P = np.empty((m, w - 1 + n))                 # per row: the last w-1 terms, then the new ones
        if w > 1:
            P[:, :w - 1] = [self.hist[k] for k in rl]
        P[:, w - 1:] = mean_square(A, B, C)
        if m * n <= 4096:   # small blocks: one strictly sequential accumulate along each window
            win = np.ndarray((m, n, w), P.dtype, P, 0, (P.strides[0], P.strides[1], P.strides[1]))
            s = np.add.accumulate(win, axis=2)[:, :, -1]
        else:               # long blocks (replay): the same left-to-right order as w whole-array adds
            s = ordered_sum(P[:, j:j + n] for j in range(w))
        c0 = [self.count[k] for k in rl]
        if min(c0) >= w:     # every window full (the steady state): the same division by w
            cnt, last = w, [w] * m
        else:
            cnt = np.minimum(np.add.outer(np.array(c0, float), np.arange(1.0, n + 1)), float(w))
            last = [int(c) for c in cnt[:, -1].tolist()]
        for k, h, c in zip(rl, P[:, n:].tolist(), last):
            self.hist[k], self.count[k] = h, c
        return (np.sqrt(s / cnt),)


def design_kalman(dt: float, q: float, r: float):
    """Steady-state gain of the constant-velocity Kalman filter x = [value, rate],
    F = [[1, dt], [0, 1]], H = [1, 0], white-acceleration Q (filterpy Q_discrete_white_noise), R = r^2.
    The filter is run with filterpy until its covariance converges (from P = 1e6 I); returns (F, K).
    tests/test_pipeline.py checks the gain against the discrete algebraic Riccati equation."""
    from filterpy.common import Q_discrete_white_noise
    from filterpy.kalman import KalmanFilter

    kf = KalmanFilter(dim_x=2, dim_z=1)
    kf.F = np.array([[1.0, dt], [0.0, 1.0]])
    kf.H = np.array([[1.0, 0.0]])
    kf.Q = Q_discrete_white_noise(dim=2, dt=dt, var=q)  # q: spectral density of the white acceleration
    kf.R = np.array([[r * r]])
    kf.P = np.eye(2) * 1e6
    K_prev = None
    for _ in range(200000):
        kf.predict()
        kf.update(np.array([0.0]))
        if K_prev is not None and np.allclose(kf.K, K_prev, rtol=1e-12, atol=0):
            break
        K_prev = kf.K.copy()
    return kf.F.copy(), kf.K[:, 0].copy()


class SteadyKalman(Stage):
    """Constant-velocity Kalman filter at its steady-state gain on z = scale * input:
    -> (value, rate). Starts at [z0, 0], the filter's own fixed point for a constant input."""

    def __init__(self, K: int, dt: float, q: float, r: float, inputs=("z",), outputs=("value", "rate"),
                 scale: float = 1.0):
        super().__init__(K, inputs, outputs)
        self.dt, self.scale = float(dt), float(scale)
        _, gain = design_kalman(dt, q, r)
        self.k0, self.k1 = float(gain[0]), float(gain[1])
        self.x: list[tuple[float, float] | None] = [None] * self.K    # (value, rate); None: not started

    def reset(self, k: int) -> None:
        self.x[k] = None

    def step(self, k, x):
        z = x * self.scale
        v, r = self.x[k] or (z, 0.0)
        self.x[k] = v, r = kalman_step(v, r, z, self.dt, self.k0, self.k1)
        return v, r

    def block(self, rows, X):
        m, n = X.shape
        Z = X * self.scale
        rl = rows.tolist()
        start = [self.x[k] or (float(Z[i, 0]), 0.0) for i, k in enumerate(rl)]
        dt, k0, k1 = self.dt, self.k0, self.k1
        if m < VECTOR_ROWS:        # the float recursion, thruster by thruster
            vs, rs = [], []
            for zs, k, (v, r) in zip(Z.tolist(), rl, start):
                vk, rk = [], []
                for z in zs:
                    v, r = kalman_step(v, r, z, dt, k0, k1)
                    vk.append(v)
                    rk.append(r)
                vs.append(vk)
                rs.append(rk)
                self.x[k] = v, r
            return np.array(vs), np.array(rs)
        v = np.array([s[0] for s in start], float)   # numpy across thrusters, sample by sample
        r = np.array([s[1] for s in start], float)
        ZT = np.ascontiguousarray(Z.T)
        VT, RT = np.empty((n, m)), np.empty((n, m))
        for j in range(n):
            v, r = kalman_step(v, r, ZT[j], dt, k0, k1)
            VT[j], RT[j] = v, r
        for k, a, b in zip(rl, v.tolist(), r.tolist()):
            self.x[k] = (a, b)
        return VT.T, RT.T


class ControlMode(Stage):
    """The drive's control mode as a feature: "adverse" -> 1.0, "normal" -> 0.0 (numbers pass through)."""

    def __init__(self, K: int, inputs=("drive_mode",), outputs=("mode",)):
        super().__init__(K, inputs, outputs)

    def step(self, k, mode):
        return (mode_value(mode),)

    def block(self, rows, M):
        return (mode_values(M).reshape(M.shape),)


def feature_group_names(groups, lags: dict | None, heave: dict | None, forecast: dict | None = None) -> tuple:
    """Feature names of a variant's groups (configs/pipeline.toml [variants]), in order."""
    out = []
    for g in groups:
        if g == "paper":
            out += PAPER_FEATURES
        elif g == "torque_loss":
            out += ["beta_q_hat", "zeta_hat"]
        elif g == "episode":
            out += ["t_loss", "loss_depth"]
        elif g == "lags":
            out += [f"{s}_lag{lag:g}" for s in lags["signals"] for lag in lags["seconds"]]
        elif g == "heave":
            out += ["z_hat", "vz_hat", "h_hat"] + [f"h_hat_lag{lag:g}" for lag in heave["lags"]] + ["dh_hat"]
        elif g == "forecast":
            from monitor.features import forecast_names
            out += forecast_names(forecast["horizons"])
        else:
            raise ValueError(f"unknown feature group {g!r} in configs/pipeline.toml [variants] "
                             f"(paper, torque_loss, episode, lags, heave, forecast)")
    return tuple(out)


def build_stages(settings: PipelineSettings, K: int) -> list[Stage]:
    """The pipeline's stages for K thrusters, in order (each reads signals made before it); only the
    stages the variant's features need (directly or through a later stage) are kept."""
    from monitor import features as ft
    s = settings
    dt = 1.0 / s.sample_rate
    stages = [
        RollingRMS(K, round(s.rms_window * s.sample_rate)),
        SteadyKalman(K, dt, s.speed_q, s.speed_r, inputs=("speed_rpm",), outputs=("omega", "domega"), scale=RPM),
        SteadyKalman(K, dt, s.current_q, s.current_r, inputs=("i_rms_raw",), outputs=("i_rms", "di_rms")),
        ControlMode(K),
    ]
    if s.drive_model:
        stages += [ft.TorqueLoss(K, s.drive_model), ft.EpisodeClock(K, s.episode["on"], s.episode["off"], s.sample_rate)]
    if s.lags:
        stages.append(ft.Lags(K, s.lags["signals"], s.lags["seconds"], s.sample_rate))
    if s.heave and "acc_z_stern" in s.inputs:
        h = s.heave
        stages += [ft.Submergence(K, h["w0"], h["zeta"], s.sample_rate, s.drive_model["h0"], s.drive_model["R"]),
                   ft.Lags(K, ["h_hat"], sorted(set(h["lags"]) | {h["slope_lag"]}), s.sample_rate),
                   ft.Slope(K, "h_hat", h["slope_lag"])]
    if s.forecast:
        fc = s.forecast
        stages += [ft.Lags(K, fc["signals"], ft.forecast_lags(fc), s.sample_rate, prefix="fc_"),
                   ft.Forecast(K, ft.forecast_inputs(fc), fc["horizons"], s.forecaster)]
    need = set(s.feature_names)
    kept = []
    for st in reversed(stages):
        if need & set(st.outputs):
            kept.append(st)
            need |= set(st.inputs)
    return kept[::-1]


# --- drivers -----------------------------------------------------------------------------------

class PipelineBank:
    """The pipeline for K thrusters at once: samples (i_abc [A], speed [rpm], drive mode) -> features
    (PipelineSettings.feature_names, SI units). State is carried across calls, per thruster.

    - ``update(k, i_abc, speed_rpm, mode) -> tuple`` of floats: one sample of thruster k;
    - ``update_block(i_abc (m, n, 3), speed_rpm (m, n), mode (m, n), rows=None, lengths=None,
      restart=None) -> (m, n, F)`` float64: n samples each of the thrusters ``rows`` (default all K,
      m = K), equal bit for bit to n ``update`` calls per thruster;
    - ``reset(k)``: thruster k starts a new stream (its filters start afresh).
    ``update_block(..., extra=("i_rms_raw",))`` appends other named signals per sample (for logging).
    ``signals`` holds every named signal of the last pass (tests, debugging): floats after
    ``update``, (m, n) arrays after an ``update_block`` of more than SMALL_BLOCK samples.
    """

    def __init__(self, settings: PipelineSettings | None = None, K: int = 1, stages: list[Stage] | None = None):
        self.settings = settings or PipelineSettings.from_config()
        self.K = int(K)
        if self.K < 1:
            raise ValueError(f"a bank needs at least one thruster, got K={K}")
        self.stages = stages if stages is not None else build_stages(self.settings, self.K)
        self.names = list(INPUTS)
        self._wiring = []
        for st in self.stages:
            if st.K != self.K or not st.inputs:
                raise ValueError(f"{type(st).__name__}: built for K={st.K} with inputs {st.inputs}; the bank has "
                                 f"K={self.K} and every stage reads at least one signal")
            missing = [x for x in st.inputs if x not in self.names]
            if missing:
                raise ValueError(f"{type(st).__name__} reads {missing}, which no earlier stage produces")
            # a later stage's output shadows an earlier signal of the same name
            idx = tuple(len(self.names) - 1 - self.names[::-1].index(x) for x in st.inputs)
            self._wiring.append((st, idx))
            self.names += st.outputs
        last = {n: i for i, n in enumerate(self.names)}
        unknown = [f for f in self.settings.feature_names if f not in last]
        if unknown:
            raise ValueError(f"features {unknown} are not produced by any stage (signals: {self.names})")
        self.feature_index = tuple(last[f] for f in self.settings.feature_names)
        self._index = last
        self._all = np.arange(self.K)
        self._last: list = [()]          # [every signal of the last call]
        self.update = self._compile_update()

    def __getstate__(self):              # the generated `update` is bound to these very stages:
        d = dict(self.__dict__)          # copies and pickles build their own
        del d["update"]
        return d

    def __setstate__(self, d):
        self.__dict__.update(d)
        self.update = self._compile_update()

    def _compile_update(self):
        """`update` as straight-line code over the wiring (a loop over the stages with argument lists
        costs ~2 us more per sample than the stages themselves). Generated once per bank; the source is
        kept in ``_update_source``."""
        names = [f"s{i}" for i in range(len(self.names))]
        env = {"last": self._last}
        lines = ["def update(k, i_abc, speed_rpm, mode='normal', acc_z=0.0):",
                 f"    {', '.join(names[:len(INPUTS)])} = i_abc[0], i_abc[1], i_abc[2], speed_rpm, mode, acc_z"]
        n = len(INPUTS)
        for j, (st, idx) in enumerate(self._wiring):
            env[f"step{j}"] = st.step
            outs = names[n:n + len(st.outputs)]
            n += len(st.outputs)
            lines.append(f"    {', '.join(outs)}, = step{j}(k, {', '.join(names[i] for i in idx)})"
                         f"  # {type(st).__name__} {st.inputs} -> {st.outputs}")
        lines.append(f"    last[0] = ({', '.join(names)},)")
        lines.append(f"    return ({', '.join(names[i] for i in self.feature_index)},)")
        self._update_source = "\n".join(lines)
        exec(compile(self._update_source, f"<PipelineBank.update {self.names}>", "exec"), env)  # noqa: S102
        fn = env["update"]
        fn.__doc__ = "One sample of thruster k (i_abc: 3 floats [A], speed [rpm], mode) -> features, a tuple of floats."
        return fn

    @property
    def n_features(self) -> int:
        return len(self.feature_index)

    def last_value(self, name: str):
        """The named signal of the last pass: a float after `update`, an (m, n) array after a block."""
        return self._last[0][self._index[name]]

    @property
    def signals(self) -> dict:
        vals = self._last[0]
        return {n: vals[i] for i, n in enumerate(self.names)} if vals else {}   # later names shadow earlier

    def update(self, k: int, i_abc, speed_rpm: float, mode="normal") -> tuple:
        """One sample of thruster k (0 <= k < K): i_abc 3 floats [A], speed [rpm], mode -> features, a
        tuple of floats. (Each bank replaces this method by straight-line code, `_compile_update`.)"""
        return self.update(k, i_abc, speed_rpm, mode)

    def reset(self, k: int) -> None:
        if not 0 <= k < self.K:
            raise IndexError(f"thruster {k} not in a bank of {self.K}")
        for st in self.stages:
            st.reset(k)

    def update_block(self, i_abc, speed_rpm, mode=None, rows=None, lengths=None, restart=None,
                     extra: Sequence[str] = (), acc_z=None) -> np.ndarray:
        """n samples each of m thrusters -> (m, n, F) features, float64.

        i_abc (m, n, 3) [A], speed_rpm (m, n) [rpm], mode (m, n) of "normal"/"adverse" or 0/1
        (default all normal), acc_z (m, n) the MRU's stern acceleration [m/s^2] (default 0). rows: which thrusters of the bank the m rows are (default 0..K-1).
        lengths (m,): row i holds lengths[i] <= n valid samples at its start (the rest is ignored
        and its features are NaN); the state advances by exactly lengths[i] samples. restart (m, n)
        bool: the thruster's stream starts afresh at that sample (`reset` just before it).
        extra: names of other signals (e.g. "i_rms_raw") to append after the F features."""
        i_abc = np.asarray(i_abc, dtype=float)
        if i_abc.ndim != 3 or i_abc.shape[2] != 3:
            raise ValueError(f"i_abc must have shape (m, n, 3), got {i_abc.shape}")
        m, n, _ = i_abc.shape
        speed = np.asarray(speed_rpm, dtype=float)
        if speed.shape != (m, n):
            raise ValueError(f"speed_rpm must have shape {(m, n)}, got {speed.shape}")
        mode = np.zeros((m, n)) if mode is None else np.asarray(mode)
        if mode.shape != (m, n):
            raise ValueError(f"mode must have shape {(m, n)}, got {mode.shape}")
        acc = np.zeros((m, n)) if acc_z is None else np.asarray(acc_z, dtype=float)
        if acc.shape != (m, n):
            raise ValueError(f"acc_z must have shape {(m, n)}, got {acc.shape}")
        if rows is None:
            if m != self.K:
                raise ValueError(f"{m} rows of samples for a bank of {self.K} thrusters: pass rows=")
            rows = self._all
        else:
            rows = np.asarray(rows, dtype=np.int64).reshape(-1)
            rl = rows.tolist()
            if len(rl) != m or len(set(rl)) != m or (m and (min(rl) < 0 or max(rl) >= self.K)):
                raise ValueError(f"rows must be {m} distinct thrusters of 0..{self.K - 1}, got {rl}")
        idx = self.feature_index
        if extra:
            unknown = [e for e in extra if e not in self._index]
            if unknown:
                raise ValueError(f"no signals {unknown} in this pipeline (signals: {self.names})")
            idx = idx + tuple(self._index[e] for e in extra)
        out = np.empty((m, n, len(idx)))
        if restart is None and lengths is None and m * n <= SMALL_BLOCK:   # cheaper sample by sample
            for i, (k, ia, sp, md, az) in enumerate(zip(rows.tolist(), i_abc.tolist(), speed.tolist(), mode.tolist(),
                                                        acc.tolist())):
                for j in range(n):
                    f = self.update(k, ia[j], sp[j], md[j], az[j])
                    out[i, j] = [self._last[0][t] for t in idx] if extra else f
            return out
        raw = [i_abc[:, :, 0], i_abc[:, :, 1], i_abc[:, :, 2], speed, mode, acc]
        if restart is None and lengths is None:          # the common case: one pass over the whole block
            if m and n:
                self._take(self._run(rows, raw), idx, out)
            return out

        lengths = np.full(m, n) if lengths is None else np.asarray(lengths, dtype=np.int64).reshape(-1)
        if len(lengths) != m or (m and (lengths.min() < 0 or lengths.max() > n)):
            raise ValueError(f"lengths must be {m} numbers in 0..{n}")
        out.fill(np.nan)
        cuts = [0, n]
        if restart is not None:
            restart = np.asarray(restart, dtype=bool)
            if restart.shape != (m, n):
                raise ValueError(f"restart must have shape {(m, n)}, got {restart.shape}")
            cuts = sorted(set(np.flatnonzero(restart.any(axis=0)).tolist()) | {0, n})
        for a, b in zip(cuts[:-1], cuts[1:]):
            if restart is not None:
                for i in np.flatnonzero(restart[:, a] & (lengths > a)).tolist():
                    self.reset(int(rows[i]))
            ends = np.minimum(lengths, b)
            for e in np.unique(ends[ends > a]).tolist():        # rows with as many samples, together
                sel = np.flatnonzero(ends == e)
                part = np.empty((len(sel), e - a, len(idx)))
                self._take(self._run(rows[sel], [x[sel, a:e] for x in raw]), idx, part)
                out[sel, a:e] = part
        return out

    def _take(self, vals, idx, out):
        self._last[0] = vals
        for f, i in enumerate(idx):
            out[:, :, f] = vals[i]

    def _run(self, rows, raw):
        vals = list(raw)
        for st, idx in self._wiring:
            vals += st.block(rows, *[vals[i] for i in idx])
        return vals


class FeaturePipeline:
    """One thruster's pipeline: samples (i_abc [A], speed [rpm], mode) -> features
    (omega, domega, i_rms, di_rms, mode), SI units. A `PipelineBank` of one."""

    def __init__(self, settings: PipelineSettings | None = None):
        self.bank = PipelineBank(settings, 1)
        self.settings = self.bank.settings
        self.update = functools.partial(self.bank.update, 0)   # the method below, without a Python frame

    @property
    def last_rms(self) -> float:
        """The raw rolling RMS [A] of the last sample (before the Kalman filter)."""
        if not self.bank._last[0]:
            return 0.0
        v = self.bank.last_value("i_rms_raw")
        return v if type(v) is float else float(np.asarray(v).reshape(-1)[-1])   # after update_block: its last

    def update(self, i_abc, speed_rpm: float, mode="normal", acc_z: float = 0.0) -> tuple:
        """One sample -> the features (PipelineSettings.feature_names)."""
        return self.bank.update(0, i_abc, speed_rpm, mode, acc_z)

    def update_block(self, i_abc, speed_rpm, mode=None, extra: Sequence[str] = (), acc_z=None) -> np.ndarray:
        """n samples (i_abc (n, 3), speed (n,), mode (n,), acc_z (n,)) -> (n, F), state carried on."""
        i_abc = np.asarray(i_abc, dtype=float)
        m = None if mode is None else np.asarray(mode)[None]
        a = None if acc_z is None else np.asarray(acc_z, dtype=float)[None]
        return self.bank.update_block(i_abc[None], np.asarray(speed_rpm, dtype=float)[None], m, extra=extra,
                                      acc_z=a)[0]

    def reset(self) -> None:
        self.bank.reset(0)

    def __getstate__(self):
        d = dict(self.__dict__)
        del d["update"]
        return d

    def __setstate__(self, d):
        self.__dict__.update(d)
        self.update = functools.partial(self.bank.update, 0)

    def replay(self, i_abc: np.ndarray, speed_rpm: np.ndarray, mode=None, acc_z=None) -> np.ndarray:
        """A whole stream on a fresh pipeline -> (N, F) features, identical to calling update sample by
        sample; this pipeline's own state is untouched. mode: "normal"/"adverse" (or 0/1), default normal."""
        return FeaturePipeline(self.settings).update_block(i_abc, speed_rpm, mode, acc_z=acc_z)
