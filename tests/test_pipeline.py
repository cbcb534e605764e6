"""The streaming pipeline (issues 3 and 11): per-sample updates, blocks of K thrusters and replay give
bit-for-bit the same features on real plant streams, with restarts and mode changes; the Kalman
design is filterpy's.

Kinds of equality (issue 17): every comparison here is between drivers of the same code in one
process on one machine, so bit for bit is right; nothing here is compared with a file written elsewhere."""
import copy
import dataclasses
import pickle

import numpy as np
import pytest

from propvent.chain import pipeline as pl, stages
from propvent.chain.pipeline import (FeaturePipeline, PipelineBank, PipelineSettings, RollingRMS, Stage, SteadyKalman,
                              build_stages)
from propvent.plant_sim.dataset import simulate
from propvent.core import conditions, config

K_STREAMS = 10          # >= pipeline.VECTOR_ROWS, so blocks take both the float and the numpy route


VARIANTS = ("paper", "drive", "motion", "forecast", "motion_forecast")    # configs/pipeline.toml [variants]


def variant_settings(variant):
    """A variant's settings; a forecaster gets random weights of the right shape (a fitted one is a
    model's: training/broad.py), so its stage computes something to compare."""
    st = PipelineSettings.from_config(variant=variant)
    if st.forecast:
        from propvent.chain.features import forecast_inputs
        rng = np.random.default_rng(9)
        n_in, n_h = len(forecast_inputs(st.forecast)), len(st.forecast["horizons"])
        st = dataclasses.replace(st, forecaster={"weights": (rng.normal(size=(n_h, n_in)) * 1e-3).tolist(),
                                                 "bias": rng.normal(size=n_h).tolist()})
    return st


@pytest.fixture(scope="module")
def stream():
    r = simulate(config.plant_params(), conditions.parse("12"), 12.0, seed=2)[0]
    return np.column_stack([r["i_a"], r["i_b"], r["i_c"]]), r["speed_rpm"], r


@pytest.fixture(scope="module")
def streams():
    """K_STREAMS thrusters from four real conditions (two ventilate and switch modes, one does not),
    each thruster at its own offset: i_abc (K, N, 3), speed (K, N), mode (K, N) strings, mru (K, N, 2)."""
    rs = simulate(config.plant_params(), conditions.parse("12,7,28,1"), 10.0, seed=5)
    N = 7000
    i_abc, speed, mode, acc = [], [], [], []
    for k in range(K_STREAMS):
        r, off = rs[k % len(rs)], 701 * (k // len(rs))
        i_abc.append(np.column_stack([r["i_a"], r["i_b"], r["i_c"]])[off:off + N])
        speed.append(r["speed_rpm"][off:off + N])
        mode.append(np.asarray(r["mode"])[off:off + N])
        acc.append(np.column_stack([r["acc_z_stern"], r["pitch_rate"]])[off:off + N])
    mode = np.array(mode)
    assert {"normal", "adverse"} <= set(mode.ravel()) and any(len(set(m)) == 2 for m in mode)
    return np.array(i_abc), np.array(speed), mode, np.array(acc)


def _restarts(K, N, seed):
    """Where each thruster's stream starts afresh (a new stream id, a plant restart)."""
    rng = np.random.default_rng(seed)
    restart = rng.random((K, N)) < 2e-4
    restart[1, 1500] = restart[2, 0] = True
    return restart


def _per_sample(i_abc, speed, mode, acc, restart, st):
    """The reference: one FeaturePipeline per thruster, one update per sample, reset at restarts."""
    K, N, _ = i_abc.shape
    out = np.empty((K, N, len(st.feature_names)))
    for k in range(K):
        fp = FeaturePipeline(st)
        ia, sp, md, az = i_abc[k].tolist(), speed[k].tolist(), mode[k].tolist(), acc[k].tolist()
        for j in range(N):
            if restart[k, j]:
                fp.reset()
            out[k, j] = fp.update(ia[j], sp[j], md[j], az[j])
    return out


@pytest.mark.parametrize("variant", VARIANTS)
def test_replay_equals_sample_by_sample(stream, variant):
    i_abc, rpm, r = stream
    st = variant_settings(variant)
    assert set(r["mode"]) == {"normal", "adverse"}  # the dataset switches, so both modes are replayed
    acc = np.column_stack([r["acc_z_stern"], r["pitch_rate"]])
    fast = FeaturePipeline(st).replay(i_abc, rpm, r["mode"], acc)
    fp = FeaturePipeline(st)
    slow = np.array([fp.update(i_abc[k], rpm[k], r["mode"][k], acc[k].tolist()) for k in range(len(rpm))])
    np.testing.assert_array_equal(fast, slow)        # bit for bit
    assert fast.shape == (len(rpm), len(st.feature_names)) and np.isfinite(fast).all()


@pytest.mark.parametrize("variant", VARIANTS)
def test_blocks_of_a_bank_equal_per_sample_updates(streams, variant):
    """Random block sizes (1 to 400), random subsets of thrusters per call, rows of different lengths,
    restarts inside blocks, and single-sample updates in between: every feature bit for bit equal to
    per-sample updates of one pipeline per thruster, for every feature set."""
    i_abc, speed, mode, acc = streams
    st = variant_settings(variant)
    F = len(st.feature_names)
    K, N, _ = i_abc.shape
    restart = _restarts(K, N, 0)
    ref = _per_sample(i_abc, speed, mode, acc, restart, st)

    rng = np.random.default_rng(1)
    bank = PipelineBank(st, K=K)
    got = np.full((K, N, F), np.nan)
    pos = np.zeros(K, int)
    calls = {"block": 0, "subset": 0, "lengths": 0, "single": 0}
    while (pos < N).any():
        kind = rng.choice(["block", "subset", "lengths", "single"], p=[0.4, 0.2, 0.3, 0.1])
        if kind == "single":                       # the batch-1 path on the same bank
            k = int(rng.choice(np.flatnonzero(pos < N)))
            j = pos[k]
            if restart[k, j]:
                bank.reset(k)
            got[k, j] = bank.update(k, i_abc[k, j].tolist(), float(speed[k, j]), str(mode[k, j]), acc[k, j].tolist())
            pos[k] += 1
            calls[kind] += 1
            continue
        n = int(rng.choice([1, 2, 10, 37, 100, 400]))
        rows = np.flatnonzero(pos < N)
        if kind == "subset":
            rows = np.sort(rng.choice(rows, size=rng.integers(1, len(rows) + 1), replace=False))
        lengths = np.minimum(N - pos[rows], n)
        if kind == "lengths":
            lengths = np.minimum(lengths, rng.integers(0, n + 1, len(rows)))
        I = np.zeros((len(rows), n, 3))
        S, M, R = np.zeros((len(rows), n)), np.full((len(rows), n), "normal", dtype=object), np.zeros((len(rows), n), bool)
        A = np.zeros((len(rows), n, 2))
        for i, (k, L) in enumerate(zip(rows, lengths)):
            sl = slice(pos[k], pos[k] + L)
            I[i, :L], S[i, :L], M[i, :L], R[i, :L] = i_abc[k, sl], speed[k, sl], mode[k, sl], restart[k, sl]
            A[i, :L] = acc[k, sl]
        full = (lengths == n).all()
        out = bank.update_block(I, S, M, rows=None if len(rows) == K else rows,
                                lengths=None if full else lengths, restart=R if R.any() else None, mru=A)
        assert out.shape == (len(rows), n, F)
        for i, (k, L) in enumerate(zip(rows, lengths)):
            got[k, pos[k]:pos[k] + L] = out[i, :L]
            assert np.isnan(out[i, L:]).all()
            pos[k] += L
        calls[kind] += 1
    assert min(calls.values()) > 0
    np.testing.assert_array_equal(got, ref)


def test_block_path_with_mode_numbers_and_default_mode(streams):
    i_abc, speed, mode, _ = streams
    a = PipelineBank(K=3).update_block(i_abc[:3, :500], speed[:3, :500], (mode[:3, :500] == "adverse").astype(float))
    b = PipelineBank(K=3).update_block(i_abc[:3, :500], speed[:3, :500], mode[:3, :500])
    np.testing.assert_array_equal(a, b)
    c = PipelineBank(K=3).update_block(i_abc[:3, :500], speed[:3, :500])
    k_mode = PipelineSettings.from_config().feature_names.index("mode")
    np.testing.assert_array_equal(np.delete(c, k_mode, axis=2), np.delete(b, k_mode, axis=2))
    assert (c[..., k_mode] == 0).all()


def _signals(streams, st=None):
    """Every named signal of the pipeline on the streams (inputs for the stage-by-stage check)."""
    i_abc, speed, mode, acc = streams
    bank = PipelineBank(st, K=len(speed))
    bank.update_block(i_abc, speed, mode, mru=acc)
    return bank.signals


@pytest.mark.parametrize("variant", VARIANTS)
def test_every_stage_block_equals_step(streams, variant):
    """Generic over the configured pipeline: each stage's block form, in random blocks with resets,
    gives bit for bit what its per-sample step gives (a new stage is checked by being in the pipeline)."""
    settings = variant_settings(variant)
    sig = _signals(streams, settings)
    K, N = sig["speed_rpm"].shape
    restart = _restarts(K, N, 2)
    rng = np.random.default_rng(3)
    stages_a, stages_b = build_stages(settings, K), build_stages(settings, K)
    assert len(stages_a) >= 4
    for a, b in zip(stages_a, stages_b):
        X = [sig[name] for name in a.inputs]
        ref = [np.empty((K, N)) for _ in a.outputs]
        for k in range(K):
            cols = [x[k].tolist() for x in X]
            for j in range(N):
                if restart[k, j]:
                    a.reset(k)
                for o, v in zip(ref, a.step(k, *[c[j] for c in cols])):
                    o[k, j] = v
        got = [np.empty((K, N)) for _ in b.outputs]
        cuts = sorted(set(np.flatnonzero(restart.any(axis=0)).tolist())
                      | set(np.cumsum(rng.integers(1, 300, N)).tolist()) | {0})
        cuts = [c for c in cuts if c < N] + [N]
        for lo, hi in zip(cuts[:-1], cuts[1:]):
            for k in np.flatnonzero(restart[:, lo]).tolist():
                b.reset(k)
            rows = np.arange(K) if rng.random() < 0.5 else np.arange(K)[: int(rng.integers(1, K + 1))]
            outs = b.block(rows, *[x[rows, lo:hi] for x in X])
            assert len(outs) == len(b.outputs)
            for o, v in zip(got, outs):
                assert v.shape == (len(rows), hi - lo)
                o[rows, lo:hi] = v
            rest = np.arange(len(rows), K)          # the others catch up sample by sample
            for k in rest.tolist():
                for j in range(lo, hi):
                    for o, v in zip(got, b.step(k, *[x[k, j] for x in X])):
                        o[k, j] = v
        for name, r_, g in zip(a.outputs, ref, got):
            np.testing.assert_array_equal(g, r_, err_msg=f"{type(a).__name__} output {name}")


class _Lag(Stage):
    """A stage as another engineer might add it: only `step`, the default `block`."""

    def __init__(self, K, lag, inputs=("i_rms",), outputs=("i_rms_lag",)):
        super().__init__(K, inputs, outputs)
        self.lag = lag
        self.buf = [[] for _ in range(K)]

    def reset(self, k):
        self.buf[k] = []

    def step(self, k, x):
        b = self.buf[k]
        b.append(x)
        return (b.pop(0) if len(b) > self.lag else b[0],)


def test_a_new_stage_needs_only_its_step(streams):
    i_abc, speed, mode, _ = streams
    s = dataclasses.replace(PipelineSettings.from_config(variant="paper"),
                            feature_names=("omega", "domega", "i_rms", "di_rms", "mode", "i_rms_lag"))
    K = 3
    make = lambda: PipelineBank(s, K, build_stages(s, K) + [_Lag(K, 5)])   # noqa: E731
    bank, ref = make(), make()
    out = np.concatenate([bank.update_block(i_abc[:K, a:a + 37], speed[:K, a:a + 37], mode[:K, a:a + 37])
                          for a in range(0, 370, 37)], axis=1)
    exp = np.array([[ref.update(k, i_abc[k, j], speed[k, j], mode[k, j]) for j in range(370)] for k in range(K)])
    np.testing.assert_array_equal(out, exp)
    np.testing.assert_array_equal(out[:, 5:, 5], out[:, :-5, 2])
    with pytest.raises(ValueError, match="not produced"):
        PipelineBank(s, K)


def test_reset_one_thruster_leaves_the_others(streams):
    i_abc, speed, mode, _ = streams
    bank, fresh = PipelineBank(K=2), PipelineBank(K=2)
    bank.update_block(i_abc[:2, :300], speed[:2, :300], mode[:2, :300])
    bank.reset(1)
    out = bank.update_block(i_abc[:2, 300:400], speed[:2, 300:400], mode[:2, 300:400])
    once = PipelineBank(K=2).update_block(i_abc[:2, :400], speed[:2, :400], mode[:2, :400])
    np.testing.assert_array_equal(out[0], once[0, 300:])
    np.testing.assert_array_equal(out[1], fresh.update_block(i_abc[:2, 300:400], speed[:2, 300:400],
                                                             mode[:2, 300:400])[1])


def test_bad_blocks_are_refused():
    bank = PipelineBank(K=2)
    z3, z = np.zeros((2, 4, 3)), np.zeros((2, 4))
    with pytest.raises(ValueError, match="i_abc"):
        bank.update_block(np.zeros((2, 4)), z)
    with pytest.raises(ValueError, match="speed_rpm"):
        bank.update_block(z3, np.zeros((2, 5)))
    with pytest.raises(ValueError, match="mode"):
        bank.update_block(z3, z, np.zeros((2, 3)))
    with pytest.raises(ValueError, match="rows"):
        bank.update_block(z3, z, rows=[1, 1])
    with pytest.raises(ValueError, match="rows"):
        bank.update_block(z3, z, rows=[0, 2])
    with pytest.raises(ValueError, match="bank of 2"):
        bank.update_block(z3[:1], z[:1])
    with pytest.raises(ValueError, match="lengths"):
        bank.update_block(z3, z, lengths=[5, 1])
    with pytest.raises(IndexError):
        bank.reset(2)
    with pytest.raises(ValueError):
        PipelineBank(K=0)
    assert bank.update_block(np.zeros((2, 0, 3)), np.zeros((2, 0))).shape == (2, 0, bank.n_features)


def test_rolling_rms_of_a_balanced_sine_is_amplitude_over_sqrt2():
    t = np.arange(2000) / 1000.0
    th = 2 * np.pi * 17.0 * t
    i_abc = 100.0 * np.column_stack([np.sin(th), np.sin(th - 2 * np.pi / 3), np.sin(th + 2 * np.pi / 3)])
    (out,) = RollingRMS(1, 20).block(np.arange(1), *i_abc.T[:, None, :])
    np.testing.assert_allclose(out[0], 100 / np.sqrt(2), rtol=1e-12)


DESIGNS = [(1e-3, 4.0, 0.01)] + [(1e-3, q, r) for q, r in ((PipelineSettings.from_config().speed_q,
                                                             PipelineSettings.from_config().speed_r),
                                                            (PipelineSettings.from_config().current_q,
                                                             PipelineSettings.from_config().current_r))]


@pytest.mark.parametrize("dt,q,r", DESIGNS)
def test_kalman_gain_solves_the_riccati_equation(dt, q, r):
    """Steady state of the predict/update recursion: the prior covariance solves the DARE."""
    from scipy.linalg import solve_discrete_are
    F, K = stages.design_kalman(dt, q, r)
    H = np.array([[1.0, 0.0]])
    Q = np.array([[.25 * dt ** 4, .5 * dt ** 3], [.5 * dt ** 3, dt ** 2]]) * q
    P = solve_discrete_are(F.T, H.T, Q, np.array([[r * r]]))
    np.testing.assert_allclose(K, (P @ H.T / (H @ P @ H.T + r * r))[:, 0], rtol=1e-8)


def test_steady_kalman_matches_filterpy_after_convergence():
    from filterpy.common import Q_discrete_white_noise
    from filterpy.kalman import KalmanFilter
    dt, q, r = 1e-3, 4.0, 0.01
    rng = np.random.default_rng(0)
    z = np.cumsum(rng.normal(0, 0.01, 6000)) + 5.0
    kf = KalmanFilter(dim_x=2, dim_z=1)
    kf.F, kf.H = np.array([[1, dt], [0, 1]]), np.array([[1.0, 0.0]])
    kf.Q, kf.R = Q_discrete_white_noise(2, dt, q), np.array([[r * r]])
    kf.x, kf.P = np.array([z[0], 0.0]), np.eye(2) * 1e-9
    sk = SteadyKalman(1, dt, q, r)
    ref, ours = [], []
    for v in z:
        kf.predict()
        kf.update(v)
        ref.append(kf.x.copy())
        ours.append(sk.step(0, v))
    ref, ours = np.array(ref)[3000:], np.array(ours)[3000:]
    np.testing.assert_allclose(ours, ref, rtol=1e-6, atol=1e-6)


def test_features_track_the_truth(stream):
    i_abc, rpm, r = stream
    f = FeaturePipeline().replay(i_abc, rpm)
    omega = r["shaft_rpm"] * 2 * np.pi / 60
    assert np.abs(f[1000:, 0] - omega[1000:]).max() < 0.02   # rad/s
    assert f[:, 2].min() > 0


def test_settings_mismatch_lists_the_differences():
    s = PipelineSettings.from_config()
    other = dict(s.as_dict(), rms_window=0.05)
    assert s.mismatch(s.as_dict()) == []
    assert any("rms_window" in m for m in s.mismatch(other))


@pytest.mark.parametrize("knob", ["VECTOR_ROWS", "SMALL_BLOCK"])
def test_speed_thresholds_do_not_change_numbers(streams, monkeypatch, knob):
    """The routes a block can take (numpy across thrusters or floats per thruster; the array path or
    sample by sample) are chosen for speed only: forcing either gives the same bits."""
    i_abc, speed, mode, _ = streams
    outs = []
    for value in (0, 10 ** 6):
        monkeypatch.setattr(stages if knob == "VECTOR_ROWS" else pl, knob, value)   # where each lives
        bank = PipelineBank(K=K_STREAMS)
        outs.append(np.concatenate([bank.update_block(i_abc[:, a:a + 1], speed[:, a:a + 1], mode[:, a:a + 1])
                                    for a in range(40)]
                                   + [bank.update_block(i_abc[:, 40:600], speed[:, 40:600], mode[:, 40:600])], axis=1))
    np.testing.assert_array_equal(outs[0], outs[1])


def test_extra_signals_ride_along(streams):
    """update_block(..., extra=("i_rms_raw",)) gives the raw RMS per sample, on every route."""
    i_abc, speed, mode, _ = streams
    fp = FeaturePipeline()
    ref = []
    for j in range(300):
        f = fp.update(i_abc[0, j].tolist(), float(speed[0, j]), str(mode[0, j]))
        ref.append(f + (fp.last_rms,))
    bank = PipelineBank(K=2)
    got = np.concatenate([bank.update_block(i_abc[:2, a:b], speed[:2, a:b], mode[:2, a:b], extra=("i_rms_raw",))
                          for a, b in ((0, 1), (1, 7), (7, 200), (200, 300))], axis=1)
    np.testing.assert_array_equal(got[0], np.array(ref))
    lengths = PipelineBank(K=1).update_block(i_abc[:1, :300], speed[:1, :300], mode[:1, :300], lengths=[300],
                                             extra=("i_rms_raw",))
    np.testing.assert_array_equal(lengths[0], np.array(ref))
    with pytest.raises(ValueError, match="no signals"):
        bank.update_block(i_abc[:2, :3], speed[:2, :3], extra=("beta",))


def test_copies_and_pickles_have_their_own_state(streams):
    import copy
    import pickle
    i_abc, speed, mode, _ = streams
    fp = FeaturePipeline()
    for j in range(50):
        fp.update(i_abc[0, j].tolist(), float(speed[0, j]), str(mode[0, j]))
    twins = [copy.deepcopy(fp), pickle.loads(pickle.dumps(fp))]
    ref = [fp.update(i_abc[0, j].tolist(), float(speed[0, j]), str(mode[0, j])) for j in range(50, 80)]
    ref_block = fp.update_block(i_abc[0, 80:200], speed[0, 80:200], mode[0, 80:200])
    for t in twins:
        np.testing.assert_array_equal([t.update(i_abc[0, j].tolist(), float(speed[0, j]), str(mode[0, j]))
                                       for j in range(50, 80)], ref)
        np.testing.assert_array_equal(t.update_block(i_abc[0, 80:200], speed[0, 80:200], mode[0, 80:200]),
                                      ref_block)
        assert t.last_rms == fp.last_rms and type(t.last_rms) is float


def test_stages_must_fit_the_bank():
    s = PipelineSettings.from_config()
    with pytest.raises(ValueError, match="K=3"):
        PipelineBank(s, 2, build_stages(s, 3))


@pytest.mark.parametrize("variant", VARIANTS)
def test_a_copied_or_pickled_bank_goes_on_as_the_original(streams, variant):
    """A bank copied (copy.deepcopy) or pickled mid-stream continues bit for bit as the original, per sample
    and in blocks: no stage keeps a view of its own buffers that a copy would cut loose."""
    i_abc, speed, mode, acc = streams
    st = variant_settings(variant)
    K, N, _ = i_abc.shape
    half = N // 2
    bank = PipelineBank(st, K=K)
    bank.update_block(i_abc[:, :half], speed[:, :half], mode[:, :half], mru=acc[:, :half])
    copies = [bank, copy.deepcopy(bank), pickle.loads(pickle.dumps(bank))]
    outs = []
    for b in copies:
        steps = [b.update(k, i_abc[k, half + j].tolist(), float(speed[k, half + j]), str(mode[k, half + j]),
                          acc[k, half + j].tolist()) for j in range(50) for k in range(K)]
        rest = b.update_block(i_abc[:, half + 50:], speed[:, half + 50:], mode[:, half + 50:], mru=acc[:, half + 50:])
        outs.append((np.array(steps), rest))
    for steps, rest in outs[1:]:
        assert np.array_equal(steps, outs[0][0]) and np.array_equal(rest, outs[0][1])
