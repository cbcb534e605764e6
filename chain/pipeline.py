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

Stages: the pipeline is a chain of `Stage`s over named signals (the interface, how to add a
feature, the default stages: chain/stages.py); the features are the signals named in
`PipelineSettings.feature_names`.
Features (SI): omega [rad/s], domega [rad/s^2], i_rms [A], di_rms [A/s] (the paper's four), and
mode (0 normal, 1 adverse): the drive's own control mode, carried by every sample, because adverse
mode (power control) changes how a ventilation looks in current and speed.

Files: the settings and their comparison are chain/pipeline_settings.py, the recursions and the
default stages chain/stages.py, the further stages chain/features.py; this file builds the
chain (`build_stages`) and drives it.
"""
from __future__ import annotations

import functools
from typing import Sequence

import numpy as np

from ..core.constants import RPM
from . import features as ft
from .pipeline_settings import INPUTS, PipelineSettings
from .stages import ControlMode, RollingRMS, Stage, SteadyKalman

# update_block runs blocks of at most this many samples (m x n) through the per-sample path, which is
# cheaper than the ~25 us fixed cost of the array path at that size (measured on this VM)
SMALL_BLOCK = 12
NO_MRU = (0.0, 0.0)       # a sample without the MRU's channels (acc_z_stern, pitch_rate): only MRU variants read them


def build_stages(settings: PipelineSettings, K: int) -> list[Stage]:
    """The pipeline's stages for K thrusters, in order (each reads signals made before it); only the
    stages the variant's features need (directly or through a later stage) are kept."""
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
    if s.heave and s.needs_mru:
        h = s.heave
        stages += [ft.Submergence(K, h["w0"], h["zeta"], s.sample_rate, s.drive_model["h0"], s.drive_model["R"]),
                   ft.Lags(K, ["h_hat"], sorted(set(h["lags"]) | {h["slope_lag"]}), s.sample_rate),
                   ft.Slope(K, "h_hat", h["slope_lag"])]
    if s.forecast:
        fc = s.forecast
        stages.append(ft.Forecast(K, ft.forecast_lag_sets(fc), fc["horizons"], s.forecaster, s.sample_rate))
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
        env = {"last": self._last, "NO_MRU": NO_MRU}
        lines = ["def update(k, i_abc, speed_rpm, mode='normal', mru=NO_MRU):",
                 f"    {', '.join(names[:len(INPUTS)])} = i_abc[0], i_abc[1], i_abc[2], speed_rpm, mode, mru[0], mru[1]"]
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
        fn.__doc__ = ("One sample of thruster k (i_abc: 3 floats [A], speed [rpm], mode, mru: (acc_z_stern [m/s^2], "
                      "pitch_rate [rad/s])) -> features, a tuple of floats.")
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

    def update(self, k: int, i_abc, speed_rpm: float, mode="normal", mru=NO_MRU) -> tuple:
        """One sample of thruster k (0 <= k < K): i_abc 3 floats [A], speed [rpm], mode, the MRU's two
        channels -> features, a tuple of floats. (Each bank replaces this method by straight-line code,
        `_compile_update`.)"""
        return self.update(k, i_abc, speed_rpm, mode, mru)

    def reset(self, k: int) -> None:
        if not 0 <= k < self.K:
            raise IndexError(f"thruster {k} not in a bank of {self.K}")
        for st in self.stages:
            st.reset(k)

    def update_block(self, i_abc, speed_rpm, mode=None, rows=None, lengths=None, restart=None,
                     extra: Sequence[str] = (), mru=None) -> np.ndarray:
        """n samples each of m thrusters -> (m, n, F) features, float64.

        i_abc (m, n, 3) [A], speed_rpm (m, n) [rpm], mode (m, n) of "normal"/"adverse" or 0/1
        (default all normal), mru (m, n, 2) the MRU's stern acceleration [m/s^2] and pitch rate [rad/s]
        (default 0). rows: which thrusters of the bank the m rows are (default 0..K-1).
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
        mru = np.zeros((m, n, 2)) if mru is None else np.asarray(mru, dtype=float)
        if mru.shape != (m, n, 2):
            raise ValueError(f"mru must have shape {(m, n, 2)}, got {mru.shape}")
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
            for i, (k, ia, sp, md, mu) in enumerate(zip(rows.tolist(), i_abc.tolist(), speed.tolist(), mode.tolist(),
                                                        mru.tolist())):
                for j in range(n):
                    f = self.update(k, ia[j], sp[j], md[j], mu[j])
                    out[i, j] = [self._last[0][t] for t in idx] if extra else f
            return out
        raw = [i_abc[:, :, 0], i_abc[:, :, 1], i_abc[:, :, 2], speed, mode, mru[:, :, 0], mru[:, :, 1]]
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

    def update(self, i_abc, speed_rpm: float, mode="normal", mru=NO_MRU) -> tuple:
        """One sample -> the features (PipelineSettings.feature_names)."""
        return self.bank.update(0, i_abc, speed_rpm, mode, mru)

    def update_block(self, i_abc, speed_rpm, mode=None, extra: Sequence[str] = (), mru=None) -> np.ndarray:
        """n samples (i_abc (n, 3), speed (n,), mode (n,), mru (n, 2)) -> (n, F), state carried on."""
        i_abc = np.asarray(i_abc, dtype=float)
        m = None if mode is None else np.asarray(mode)[None]
        a = None if mru is None else np.asarray(mru, dtype=float)[None]
        return self.bank.update_block(i_abc[None], np.asarray(speed_rpm, dtype=float)[None], m, extra=extra,
                                      mru=a)[0]

    def reset(self) -> None:
        self.bank.reset(0)

    def __getstate__(self):
        d = dict(self.__dict__)
        del d["update"]
        return d

    def __setstate__(self, d):
        self.__dict__.update(d)
        self.update = functools.partial(self.bank.update, 0)

    def replay(self, i_abc: np.ndarray, speed_rpm: np.ndarray, mode=None, mru=None) -> np.ndarray:
        """A whole stream on a fresh pipeline -> (N, F) features, identical to calling update sample by
        sample; this pipeline's own state is untouched. mode: "normal"/"adverse" (or 0/1), default normal."""
        return FeaturePipeline(self.settings).update_block(i_abc, speed_rpm, mode, mru=mru)
