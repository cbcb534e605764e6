"""The pipeline's recursions and stages: each recursion written once, as a function of plain numbers
that works unchanged on Python floats and on numpy arrays (`kalman_step`, `ordered_sum`,
`mean_square`), and the stages that call them (chain/pipeline.py explains why that makes its drivers
bit-for-bit equal; chain/features.py holds the further stages).

Stages. The pipeline is a chain of `Stage`s over named signals. The raw inputs are ``i_a``, ``i_b``,
``i_c`` [A], ``speed_rpm``, ``drive_mode`` ("normal"/"adverse" or 0/1) and the MRU's ``acc_z_stern``,
``pitch_rate`` (0 without it; chain/pipeline_settings.py INPUTS); each stage reads named
signals and adds its own outputs; the features are the signals named in
`PipelineSettings.feature_names`. A stage holds the state of all K thrusters of a bank and has:
- ``step(k, *x) -> tuple``: one sample of thruster k, floats in, floats out;
- ``block(rows, *X) -> tuple``: X are (m, n) arrays for the thrusters ``rows`` (m,), out the same
  shape. The default runs ``step`` per thruster and sample (correct, slow); override it with a
  vectorised form that calls the same recursion function;
- ``reset(k)``: thruster k starts a new stream.
tests/test_pipeline.py::test_every_stage_block_equals_step runs every stage of the configured
pipeline both ways with random blocks and restarts, so a stage whose block form is wrong fails there.
To add a feature: write a Stage, append it in `build_stages` (chain/pipeline.py), name its output in
configs/pipeline.toml feature_names (models trained before then are refused: the manifest records
the settings).

Default stages:
- `RollingRMS`: per-phase RMS of the three phase currents over a fixed window (``i_rms_raw``);
- `SteadyKalman`: constant-velocity Kalman filter (value, rate) at its steady-state gain (filterpy's
  design, `design_kalman`); smooths speed and RMS current and gives their rates;
- `ControlMode`: the drive's own control mode as a number.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

# block() runs numpy across thrusters when a block has at least this many of them, else the float
# recursion thruster by thruster (both exact; measured crossover on this VM, propvent.bench_classifier)
VECTOR_ROWS = 8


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
