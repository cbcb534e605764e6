"""Features beyond the paper's four (issue 9): what the drive already knows about its propeller's
load, how long a torque loss has lasted, the recent past, and, with a motion reference unit, the
propeller's submergence.

Each recursion is written once as plain arithmetic that works on Python floats and numpy arrays
alike (principle 1; chain/pipeline.py explains why that makes the drivers bit-for-bit equal), and
each stage follows chain/stages.py's `Stage` interface (step per sample, block per array).

Physics (SI; sign conventions: z up, torque and speed positive ahead):
- `shaft_load_torque`: eq. (2) solved for the propeller's load, Q_p = Q_m - I_s domega/dt - k_omega
  omega, with the motor torque from the current, Q_m = k_t I_rms (PMSM, i_d = 0; plant_sim/physics.py);
- `torque_coefficient`: eq. (3) solved for K_Q = Q_p / (rho n^2 D^5) (beta_Q K_Q when ventilated);
- `advance_ratio_from_torque`: the open-water curve K_Q(J) inverted (Newton), the J a wetted
  propeller would need to give that torque;
- `wave_elevation_estimate`: the wave part of the inflow of eq. (11), V_a - u0 (1 - w), divided by
  the orbital velocity per metre of elevation at the shaft depth: the local wave elevation. In head
  seas the inflow is in phase with the elevation (plant_sim/physics.py wave_inflow_amplitude);
- `washout_biquads`: stern heave from the MRU's vertical acceleration through
  z'' + 2 zeta w0 z' + w0^2 z = a (bilinear biquad), so a constant bias and the drift of a double
  integral wash out (w0 well below the 0.3-0.9 rad/s encounter frequencies);
- `submergence_estimate`: h = h0 + zeta_p - z_stern (plant_sim/physics.py propeller_submergence, with the
  stern's vertical motion measured at the propeller's station), as h/R.
"""
from __future__ import annotations

import math
import numpy as np

from .drive import open_water_coefficient as horner   # the K_Q polynomial, one definition (Horner)
from .stages import Stage

TWO_PI = 2.0 * math.pi


def clip(x, lo, hi):
    """min(max(x, lo), hi) for a float or elementwise for an array (comparisons are exact either way)."""
    if isinstance(x, float):
        return lo if x < lo else (hi if x > hi else x)
    return np.minimum(np.maximum(x, lo), hi)


def shaft_load_torque(i_rms, omega, domega, k_t, Is, k_omega):
    """Eq. (2) solved for the propeller torque [N m]: Q_p = k_t I_rms - I_s domega/dt - k_omega omega."""
    return k_t * i_rms - Is * domega - k_omega * omega


def torque_coefficient(Q_p, omega, rho, D):
    """Eq. (3) solved for the (ventilated) torque coefficient beta_Q K_Q = Q_p / (rho n^2 D^5) [-],
    n = omega / 2 pi in rev/s (the shaft never stops here; 1e-9 keeps the division finite)."""
    n = omega / TWO_PI
    return Q_p / (rho * (n * n + 1e-9) * D ** 5)


def advance_ratio_from_torque(KQ, kq_coeffs, dkq_coeffs, J0, J_lo, J_hi, iterations=4):
    """The advance ratio J at which the open-water curve K_Q(J) gives KQ [-]: Newton's method from the
    nominal J0, clipped to the fitted range [J_lo, J_hi] (K_Q falls monotonically there)."""
    J = J0 + 0.0 * KQ
    for _ in range(iterations):
        J = clip(J - (horner(kq_coeffs, J) - KQ) / horner(dkq_coeffs, J), J_lo, J_hi)
    return J


def wave_elevation_estimate(J, omega, D, va_nominal, orbital_per_m):
    """Local wave elevation at the propeller [m] from the inflow the torque implies:
    (J n D - V_a0) / (omega_w e^{-k h0}), with V_a0 = u0 (1 - w) the calm-water inflow and
    orbital_per_m the orbital velocity per metre of elevation at the shaft depth [1/s]."""
    return (J * (omega / TWO_PI) * D - va_nominal) / orbital_per_m


def submergence_estimate(zeta_p, z_stern, h0, R):
    """h/R = (h0 + zeta_p - z_stern) / R [-]: static depth plus the wave at the propeller minus the
    stern's vertical motion (z up)."""
    return (h0 + zeta_p - z_stern) / R


def biquad_step(x, s1, s2, b, a):
    """One step of a biquad in transposed direct form II: (y, s1', s2') for input x, coefficients
    b = (b0, b1, b2), a = (1, a1, a2)."""
    y = b[0] * x + s1
    return y, b[1] * x - a[1] * y + s2, b[2] * x - a[2] * y


def washout_biquads(w0: float, zeta: float, rate: float):
    """Bilinear (Tustin) discretisation at `rate` Hz of the band-limited double integrator
    H(s) = 1/(s^2 + 2 zeta w0 s + w0^2) (acceleration -> heave [m]), of s H(s) (-> heave velocity
    [m/s]) and of the matching high-pass G(s) = s^2 H(s) (elevation -> the same band of elevation
    [m]): G has the phase and gain H has relative to a true double integral, so a heave from H and an
    elevation through G can be subtracted without a phase error between them."""
    from scipy.signal import bilinear
    den = [1.0, 2.0 * zeta * w0, w0 * w0]
    out = []
    for num in ([1.0], [1.0, 0.0], [1.0, 0.0, 0.0]):
        b, a = bilinear(num, den, fs=rate)
        out.append((tuple(float(v) for v in b), tuple(float(v) for v in a)))
    return out


# --- stages ---------------------------------------------------------------------------------------

class TorqueLoss(Stage):
    """(i_rms, omega, domega) -> (beta_q_hat, zeta_hat): the drive's estimate of the torque-loss factor,
    K_Q(measured) / K_Q(J_nom) with J_nom = V_a0 / (n D) the calm-water advance ratio at the measured
    speed (Smogeli's quantity from current and speed; 1 in calm water, below 1 when ventilated or in a
    wave crest's inflow), and of the local wave elevation from the inflow the torque implies."""

    def __init__(self, K: int, m: dict, inputs=("i_rms", "omega", "domega"), outputs=("beta_q_hat", "zeta_hat")):
        super().__init__(K, inputs, outputs)
        self.k_t, self.Is, self.kw, self.rho, self.D = m["k_t"], m["Is"], m["k_omega"], m["rho"], m["D"]
        self.kq = tuple(m["kq_coeffs"])
        deg = len(self.kq) - 1
        self.dkq = tuple(c * (deg - i) for i, c in enumerate(self.kq[:-1]))
        self.J_lo, self.J_hi = m["J_lo"], m["J_hi"]
        self.va0, self.orb = m["va_nominal"], m["orbital_per_m"]

    def _f(self, i_rms, omega, domega):
        KQ = torque_coefficient(shaft_load_torque(i_rms, omega, domega, self.k_t, self.Is, self.kw), omega,
                                self.rho, self.D)
        J_nom = clip(self.va0 * TWO_PI / (omega * self.D + 1e-9), self.J_lo, self.J_hi)
        J = advance_ratio_from_torque(KQ, self.kq, self.dkq, J_nom, self.J_lo, self.J_hi)
        return KQ / horner(self.kq, J_nom), wave_elevation_estimate(J, omega, self.D, self.va0, self.orb)

    def step(self, k, i_rms, omega, domega):
        return self._f(i_rms, omega, domega)

    def block(self, rows, I, W, DW):
        return self._f(I, W, DW)


class EpisodeClock(Stage):
    """(beta_q_hat) -> (t_loss [s], loss_depth [-]): a torque-loss episode starts when beta_q_hat falls
    below `on` and ends when it recovers above `off` (hysteresis); while it lasts, the time since it
    began and 1 - the lowest beta_q_hat so far; 0 and 0 outside."""

    def __init__(self, K: int, on: float, off: float, rate: float, inputs=("beta_q_hat",),
                 outputs=("t_loss", "loss_depth")):
        super().__init__(K, inputs, outputs)
        self.on, self.off, self.dt = float(on), float(off), 1.0 / rate
        self.state = [None] * self.K     # None, or [samples since the start, lowest beta]

    def reset(self, k):
        self.state[k] = None

    def step(self, k, beta):
        s = self.state[k]
        if s is None:
            if beta < self.on:
                self.state[k] = [0, beta]
                return 0.0, 1.0 - beta
            return 0.0, 0.0
        if beta > self.off:
            self.state[k] = None
            return 0.0, 0.0
        s[0] += 1
        if beta < s[1]:
            s[1] = beta
        return s[0] * self.dt, 1.0 - s[1]

    def block(self, rows, B):
        """Rows that neither start nor end an episode in the block (the common case) in numpy: outside
        one, zeros; inside one, the count goes on and the lowest value is a running minimum (the same
        comparisons and the same products as `step`). Rows with a start or an end: `step` per sample."""
        m, n = B.shape
        T, D = np.zeros((m, n)), np.zeros((m, n))
        starts = (B < self.on).any(axis=1).tolist()
        ends = (B > self.off).any(axis=1).tolist()
        for i, k in enumerate(rows.tolist()):
            s = self.state[k]
            if s is None and not starts[i]:
                continue
            if s is not None and not ends[i]:
                low = np.minimum.accumulate(np.concatenate(([s[1]], B[i])))[1:]
                T[i] = np.arange(s[0] + 1, s[0] + n + 1) * self.dt
                D[i] = 1.0 - low
                s[0] += n
                s[1] = float(low[-1])
                continue
            for j, beta in enumerate(B[i].tolist()):
                T[i, j], D[i, j] = self.step(k, beta)
        return T, D


class Lags(Stage):
    """(x1, x2, ...) -> each signal `lag` seconds ago, for every lag (signal-major order). Before a
    stream has lasted that long, its first value (the history starts full of it).

    The history is one ring per thruster and signal in a numpy array (K, signals, size); `step` reads
    it through a memoryview (Python floats, no numpy scalars), `gather_into` in one numpy gather,
    `block` by fancy indexing, so a block costs O(n x lags) whatever the length of the history."""

    def __init__(self, K: int, signals, lags, rate: float, prefix: str = ""):
        outs = [f"{prefix}{s}_lag{lag:g}" for s in signals for lag in lags]
        super().__init__(K, tuple(signals), outs)
        self.steps = [max(1, int(round(lag * rate))) for lag in lags]
        self._steps = np.array(self.steps, np.int64)
        self.size = max(self.steps)
        self.S = len(self.inputs)
        self.ring = np.zeros((self.K, self.S, self.size))
        self._flat = self.ring.reshape(-1)                       # views of it: the same memory
        self._mv = memoryview(self._flat)                        # (a memoryview reads Python floats)
        # a gather's positions, signal-major like the outputs: -lag, and each signal's ring in a thruster's
        self._back = np.tile(-self._steps, self.S)
        self._offsets = np.repeat(np.arange(self.S) * self.size, len(self.steps))
        self.pos = [0] * self.K            # per thruster: where the next value goes (the oldest one is there)
        self.started = [False] * self.K

    def __getstate__(self):                # the flat view would pickle or copy as a second array
        d = dict(self.__dict__)            # (a memoryview not at all): rebuilt from the ring
        del d["_flat"], d["_mv"]
        return d

    def __setstate__(self, d):
        self.__dict__.update(d)
        self._flat = self.ring.reshape(-1)
        self._mv = memoryview(self._flat)

    def reset(self, k):
        self.started[k] = False

    def _start(self, k, x):
        self.ring[k] = np.asarray(x, float)[:, None]
        self.pos[k] = 0
        self.started[k] = True

    def step(self, k, *x):
        if not self.started[k]:
            self._start(k, x)
        mv, size, p = self._mv, self.size, self.pos[k]
        out = []
        base = k * self.S * size
        for v in x:
            out += [mv[base + (p - s) % size] for s in self.steps]   # p - 1 is the previous sample: lag of 1 sample
            mv[base + p] = v
            base += size
        self.pos[k] = (p + 1) % size
        return tuple(out)

    def gather_into(self, k, x, out: np.ndarray) -> None:
        """`step` with the lags written into `out` (a float64 array of len(outputs)) by one numpy gather
        instead of returned as floats: for many lags (the forecaster's 80: 3.5 us against 7.6 us)."""
        if not self.started[k]:
            self._start(k, x)
        size, p = self.size, self.pos[k]
        base = k * self.S * size
        flat = self._flat
        flat.take((self._back + p) % size + (self._offsets + base), out=out)
        flat[base + p:base + self.S * size:size] = x       # this sample into each signal's oldest slot
        self.pos[k] = (p + 1) % size

    def block(self, rows, *X):
        """Every lag of a signal in one gather from the flat ring (positions P + j - s of each row,
        shape (lags, m, n)); lags shorter than the block take their later samples from the block."""
        m, n = X[0].shape
        rl = rows.tolist()
        for i, k in enumerate(rl):
            if not self.started[k]:
                self._start(k, [x[i, 0] for x in X])
        size = self.size
        P = np.array([self.pos[k] for k in rl], np.int64)
        at = (P[None, :, None] + (np.arange(n)[None, None, :] - self._steps[:, None, None])) % size
        flat = at + (rows * (self.S * size))[None, :, None]
        ring = self.ring.reshape(-1)
        outs = []
        for j, x in enumerate(X):                 # every read before any write
            o = ring.take(flat + j * size)        # (lags, m, n)
            for lag, s in enumerate(self.steps):
                if s < n:                         # its later samples are in the block
                    o[lag, :, s:] = x[:, :n - s]
            outs.extend(o)
        w = min(n, size)
        at = (P[:, None] + np.arange(n - w, n)) % size
        R = rows[:, None]
        for j, x in enumerate(X):
            self.ring[R, j, at] = x[:, n - w:]
        for k, p in zip(rl, ((P + n) % size).tolist()):
            self.pos[k] = p
        return tuple(outs)


class Slope(Stage):
    """(x, x lagged by `lag` s) -> (x - x_lag) / lag [unit/s]."""

    def __init__(self, K: int, signal: str, lag: float):
        super().__init__(K, (signal, f"{signal}_lag{lag:g}"), (f"d{signal}",))
        self.lag = float(lag)

    def step(self, k, x, xl):
        return ((x - xl) / self.lag,)

    def block(self, rows, X, XL):
        return ((X - XL) / self.lag,)


class Submergence(Stage):
    """(zeta_hat, acc_z_stern) -> (z_hat, vz_hat, h_hat): the stern's heave and heave velocity from the
    MRU's vertical acceleration through the band-limited double integrator, and the propeller's
    submergence ratio h/R = (h0 + G zeta_hat - z_hat) / R, the drive's wave estimate through the
    matching high-pass G (washout_biquads; its mean offset goes, h0 carries the mean). The washout
    settles within `settle` seconds of a stream's start (configs/pipeline.toml [heave])."""

    def __init__(self, K: int, w0: float, zeta: float, rate: float, h0: float, R: float,
                 inputs=("zeta_hat", "acc_z_stern"), outputs=("z_hat", "vz_hat", "h_hat")):
        super().__init__(K, inputs, outputs)
        (self.bz, self.az), (self.bv, self.av), (self.bg, self.ag) = washout_biquads(w0, zeta, rate)
        self.h0, self.R = float(h0), float(R)
        self.s = [(0.0,) * 6] * self.K
        self.start = [True] * self.K

    def reset(self, k):
        self.s[k] = (0.0,) * 6
        self.start[k] = True

    def _first(self, k, zeta):
        """The elevation filter starts as if zeta_hat had always been its first value (no step)."""
        b, a = self.bg, self.ag
        self.start[k] = False
        # steady state of the transposed direct form II for a constant input x: y = H(1) x = 0 (a high-pass)
        s1 = -b[0] * zeta
        s2 = b[2] * zeta
        z1, z2, v1, v2 = self.s[k][:4]
        self.s[k] = (z1, z2, v1, v2, s1, s2)

    def step(self, k, zeta, acc):
        if self.start[k]:
            self._first(k, zeta)
        z1, z2, v1, v2, g1, g2 = self.s[k]
        z, z1, z2 = biquad_step(acc, z1, z2, self.bz, self.az)
        v, v1, v2 = biquad_step(acc, v1, v2, self.bv, self.av)
        g, g1, g2 = biquad_step(zeta, g1, g2, self.bg, self.ag)
        self.s[k] = (z1, z2, v1, v2, g1, g2)
        return z, v, submergence_estimate(g, z, self.h0, self.R)

    def block(self, rows, ZETA, A):
        m, n = A.shape
        rl = rows.tolist()
        for i, k in enumerate(rl):
            if self.start[k] and n:
                self._first(k, float(ZETA[i, 0]))
        st = np.array([self.s[k] for k in rl], float).reshape(m, 6)
        z1, z2, v1, v2, g1, g2 = (st[:, j].copy() for j in range(6))
        Z, V, H = np.empty((m, n)), np.empty((m, n)), np.empty((m, n))
        AT, ZT = np.ascontiguousarray(A.T), np.ascontiguousarray(ZETA.T)
        for j in range(n):
            Z[:, j], z1, z2 = biquad_step(AT[j], z1, z2, self.bz, self.az)
            V[:, j], v1, v2 = biquad_step(AT[j], v1, v2, self.bv, self.av)
            g, g1, g2 = biquad_step(ZT[j], g1, g2, self.bg, self.ag)
            H[:, j] = submergence_estimate(g, Z[:, j], self.h0, self.R)
        for i, k in enumerate(rl):
            self.s[k] = tuple(float(x[i]) for x in (z1, z2, v1, v2, g1, g2))
        return Z, V, H


class Forecast(Stage):
    """(the drive's and the MRU's signals now) -> the propeller's submergence ratio h/R now and at each
    horizon ahead, a multi-input autoregressive model: h/R(t + H) ~ b_H + sum_i w_Hi x_i(t), where the
    x_i are those signals now and their causal lags over the last few seconds (`forecast_inputs`; Fusco &
    Ringwood 2010: AR models of the wave-band content forecast a wave record over a period ahead;
    docs/sources.md). The lags come from the stage's own history, a `Lags` per lag set, so the ~150
    inputs never pass through the bank one by one. The weights are fitted offline by ridge regression
    (training/broad.py fit_forecaster, on `inputs_block`) and travel in the model's manifest
    (PipelineSettings.forecaster); without them (while fitting) the outputs are 0. The sum runs in input
    order, left to right, in both paths, so step and block give the same bits."""

    def __init__(self, K: int, lag_sets, horizons, fitted: dict | None, rate: float):
        lag_sets = [(list(sig), list(lags)) for sig, lags in lag_sets]
        super().__init__(K, tuple(s for sig, _ in lag_sets for s in sig), tuple(forecast_names(horizons)))
        self.history = [Lags(K, sig, lags, rate, prefix="fc_") for sig, lags in lag_sets]
        self.input_names = [n for h in self.history for n in list(h.inputs) + list(h.outputs)]
        n_in = len(self.input_names)
        self._x = np.empty(n_in)   # the step form's input vector: per lag set its signals now, then their lags
        W = [list(map(float, w)) for w in fitted["weights"]] if fitted else None
        if fitted and (len(W) != len(self.outputs) or any(len(w) != n_in for w in W)):
            raise ValueError(f"forecaster weights are {len(W)} x {len(W[0]) if W else 0}, the pipeline "
                             f"needs {len(self.outputs)} horizons x {n_in} inputs: retrain the model")
        self.W = np.array(W) if fitted else None        # (horizons, inputs)
        if fitted:                   # per input (H, 1, 1), and the bias, for the block form
            b = np.array(fitted["bias"], float)
            self._Wcols = list(self.W.T[:, :, None, None])
            self._b = b[:, None, None]
            # the step form: row H is [b_H, w_H1 x_1, w_H2 x_2, ...] and its running sum (np.add.accumulate
            # adds strictly left to right: each partial sum is an output), so the last column is the sum of
            # `block` bit for bit; buffers of this stage, which, like the bank, one thread runs
            self._terms = np.empty((len(b), n_in + 1))
            self._terms[:, 0] = b
            self._sums = np.empty_like(self._terms)
        self._bind()

    def _bind(self):
        """The views into the step form's buffers: where each lag set's lags go in the input vector, and
        the products' columns of the terms. A copy or a pickle would turn a view into an array of its
        own, so they are not kept in either (__getstate__) but made again."""
        self._views, at = [], 0
        for h in self.history:
            self._views.append((at, at + h.S, self._x[at + h.S:at + h.S + len(h.outputs)]))
            at += h.S + len(h.outputs)
        self._products = self._terms[:, 1:] if self.W is not None else None

    def __getstate__(self):
        d = dict(self.__dict__)
        del d["_views"], d["_products"]
        return d

    def __setstate__(self, d):
        self.__dict__.update(d)
        self._bind()

    def reset(self, k):
        for h in self.history:
            h.reset(k)

    def step(self, k, *now):
        i = 0
        for h, (a, b, lags) in zip(self.history, self._views):
            x = now[i:i + h.S]
            i += h.S
            self._x[a:b] = x
            h.gather_into(k, x, lags)
        if self.W is None:
            return (0.0,) * len(self.outputs)
        np.multiply(self.W, self._x, out=self._products)
        np.add.accumulate(self._terms, axis=1, out=self._sums)
        return self._sums[:, -1].tolist()

    def inputs_block(self, rows, *X) -> list:
        """The forecaster's inputs of a block, in `forecast_inputs` order: (m, n) arrays of each signal
        now and of its lags (the history moves on by the block)."""
        out, i = [], 0
        for h in self.history:
            x = X[i:i + h.S]
            i += h.S
            out += list(x) + list(h.block(rows, *x))
        return out

    def block(self, rows, *X):
        """All horizons at once, input by input: acc_H = acc_H + w_Hi x_i in the order of `step`."""
        design = self.inputs_block(rows, *X)
        if self.W is None:
            return tuple(np.zeros_like(X[0]) for _ in self.outputs)
        acc = np.empty((len(self._b),) + X[0].shape)
        acc[:] = self._b
        for wi, xi in zip(self._Wcols, design):
            acc += wi * xi
        return tuple(acc)


def forecast_names(horizons) -> list[str]:
    """The forecaster's outputs: h/R forecast H seconds ahead (hR_fc0 is the estimate of now)."""
    return [f"hR_fc{h:g}" for h in horizons]


def forecast_inputs(fc: dict) -> list[str]:
    """The forecaster's inputs: each drive signal now, then its lags (signal-major), as the Lags stage
    names them; then the same for the MRU's signals over their own lags (the MRU variants)."""
    out = []
    for signals, lags in forecast_lag_sets(fc):
        out += list(signals) + [f"fc_{s}_lag{lag:g}" for s in signals for lag in lags]
    return out


def forecast_lag_sets(fc: dict) -> list[tuple[list, list]]:
    """(signals, their lags [s]) of the forecaster's lag stacks: the drive's signals at step, 2 step, ...,
    history; with the MRU, its channels at mru_step, ..., mru_history."""
    out = [(list(fc["signals"]), _lags(fc["history"], fc["step"]))]
    if fc.get("mru_signals"):
        out.append((list(fc["mru_signals"]), _lags(fc["mru_history"], fc["mru_step"])))
    return out


def _lags(history, step) -> list[float]:
    """step, 2 step, ..., history [s]."""
    n = int(round(float(history) / float(step)))
    return [round((i + 1) * float(step), 6) for i in range(n)]
