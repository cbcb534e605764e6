"""Plant physics, determinism, categories and the batch generator (issue 2).

Kinds of equality (issue 17): determinism (same seed twice) is the same code on the same machine: bit
for bit; the numba loop against numpy is two compilations of the equations on one machine: floats to
rtol 1e-12, the discrete levels and modes exactly."""
import json

import numpy as np
import pytest

from conftest import run_propvent
from propvent.plant_sim import physics as ph
from propvent.plant_sim.dataset import SIGNAL_COLUMNS, TRUTH_COLUMNS, read_condition, simulate
from propvent.plant_sim.plant import Condition, Plant
from propvent.plant_sim.truth import category
from propvent.core import conditions, config

P = config.plant_params()


def test_loss_factors_match_reference_values():
    # docs/sources.md section 1: 0.325 at h/R = 0, 0.633 at 0.5, 0.893 at 1.0; 0 below -0.48, 1 above 1.3
    np.testing.assert_allclose(ph.thrust_loss_factor(np.array([0.0, 0.5, 1.0])), [0.325, 0.633, 0.893], atol=1e-3)
    assert ph.thrust_loss_factor(-0.6) == 0.0 and ph.thrust_loss_factor(1.5) == 1.0
    assert ph.torque_loss_factor(0.5) == pytest.approx(0.5**0.85)


def test_open_water_fit_reproduces_the_b_series_table():
    KT = ph.fit_open_water(P["propeller"]["J_table"], P["propeller"]["KT_table"])
    np.testing.assert_allclose(ph.open_water_coefficient(KT, np.array(P["propeller"]["J_table"])),
                               P["propeller"]["KT_table"], atol=2e-3)


def calm_plant():
    return Plant(P, [Condition(0, wind=0.0, period=10.0, hs=1e-4)], "regular", seed=3)


def test_calm_water_steady_state_sits_on_the_propeller_curve():
    pl = calm_plant()
    out = pl.step(3000)
    n = out["omega"][0] / (2 * np.pi)
    assert np.ptp(n) < 1e-3 * n.mean()                       # speed holds
    assert abs(out["u"][0, -1] - 6 * 0.514444) < 1e-3           # 6 kn holds
    Va = out["u"][0] * (1 - P["ship"]["wake_fraction"])
    J = Va / (n * P["propeller"]["D"])
    KQ = ph.open_water_coefficient(pl.KQ, J)
    Qcurve = KQ * P["environment"]["rho_w"] * n**2 * P["propeller"]["D"] ** 5
    np.testing.assert_allclose(out["Q_p"][0], Qcurve, rtol=P["propeller"]["blade_ripple"] * 1.01)
    assert np.all(out["level"] == 0)


def test_shaft_torque_balance_closes():
    pl = Plant(P, conditions.parse("4"), "regular", seed=1)
    out = pl.step(5000)
    w, Qm, Qp = out["omega"][0], out["Q_m"][0], out["Q_p"][0]
    # explicit Euler of eq. (2): Is (w[k] - w[k-1]) / dt = Qm[k] - Qp[k] - kw w[k-1]
    lhs = P["shaft"]["Is"] * np.diff(w) / pl.dt
    rhs = Qm[1:] - Qp[1:] - P["shaft"]["k_omega"] * w[:-1]
    np.testing.assert_allclose(lhs, rhs, atol=1e-6 * np.abs(Qm).max())


def test_same_seed_same_samples_in_batch_and_realtime_blocks():
    conds = conditions.parse("3,4,13")
    batch = simulate(P, conds, 2.0, seed=7, block=1000, switching=False)[1]
    rt = Plant(P, [conds[1]], "regular", seed=7)
    blocks = [rt.step(1) for _ in range(300)] + [rt.step(17) for _ in range(100)]
    for k, rtol in (("speed_rpm", 1e-9), ("beta_T", 1e-6), ("Q_m", 1e-6)):  # truth columns are stored float32
        got = np.concatenate([b[k][0] for b in blocks])
        np.testing.assert_allclose(got, batch[k][:len(got)], rtol=rtol, atol=1e-9)
    got = np.concatenate([b["i_abc"][0] for b in blocks])
    np.testing.assert_allclose(got[:, 0], batch["i_a"][:len(got)], rtol=1e-9, atol=1e-6)
    other = simulate(P, [conds[1]], 2.0, seed=8, switching=False)[0]
    assert not np.allclose(other["speed_rpm"], batch["speed_rpm"])


@pytest.mark.parametrize("sea", ["regular", "irregular"])
def test_deterministic_by_seed(sea):
    a = simulate(P, conditions.parse("20"), 1.0, sea=sea, seed=5)[0]
    b = simulate(P, conditions.parse("20"), 1.0, sea=sea, seed=5)[0]
    for k in ("i_a", "speed_rpm", "h_over_R"):
        np.testing.assert_array_equal(a[k], b[k])


def test_all_three_categories_occur_in_regular_seas():
    runs = simulate(P, conditions.table(), 40.0, rate=100.0, sea="regular", seed=0)
    cats = {c.no: category(r["level"]) for c, r in zip(conditions.table(), runs)}
    assert set(cats.values()) == {1, 2, 3}, cats


def with_adverse(mode: str) -> dict:
    """The plant parameters with configs/plant.toml [control] adverse set to `mode`."""
    return {**P, "control": {**P["control"], "adverse": mode}}


def test_switch_to_adverse_limits_the_power_swing():
    # a property of the "power" adverse mode (power control with the limiter far above the reference)
    conds = conditions.parse("4")
    PP = with_adverse("power")
    normal = simulate(PP, conds, 40.0, seed=0, switching=False)[0]
    pl = Plant(PP, conds, "regular", seed=0)
    pl.set_mode("adverse")
    adverse = np.concatenate([pl.step(1000)["P_m"][0] for _ in range(40)])
    assert adverse[5000:].std() < 0.7 * normal["P_m"][5000:].std()


def test_dataset_command_writes_parquet_and_manifest(tmp_path):
    r = run_propvent("dataset", "--conditions", "4,13", "--duration", "3", "--out", str(tmp_path))
    assert "category" in r.stdout
    cols = read_condition(tmp_path / "cond_04_regular.parquet")
    for k in SIGNAL_COLUMNS + TRUTH_COLUMNS:
        assert k in cols, k
    assert len(cols["seq"]) == 3000 and set(np.unique(cols["state"])) <= {1, 2, 3, 4}
    man = json.loads((tmp_path / "manifest.json").read_text())["runs"]["regular"]
    assert [e["no"] for e in man["conditions"]] == [4, 13] and man["config_hash"]
    assert "numpy" in man["versions"]


def test_missing_dataset_file_names_the_fix(tmp_path):
    with pytest.raises(FileNotFoundError, match="propvent dataset"):
        read_condition(tmp_path / "nope.parquet")


def test_parallel_generation_gives_the_same_samples():
    from propvent.plant_sim.dataset import simulate_parallel
    conds = conditions.parse("3,13,20")
    one = simulate(P, conds, 6.0, seed=9)
    two = simulate_parallel(P, conds, 6.0, seed=9, jobs=2)
    for a, b in zip(one, two):
        np.testing.assert_array_equal(a["i_a"], b["i_a"])
        np.testing.assert_array_equal(a["mode"], b["mode"])


def test_switch_ramps_over_the_transition_time_and_back():
    pl = Plant(P, conditions.parse("3"), "regular", seed=0)
    pl.step(2000)
    pl.set_mode("adverse")
    on = pl.step(2000)
    n_ramp = int(P["control"]["transition_time"] * pl.rate)
    np.testing.assert_allclose(on["lam"][0, n_ramp // 2 - 1], 0.5, atol=2e-3)
    assert on["lam"][0, n_ramp - 2] < 1.0 and on["lam"][0, n_ramp + 1] == 1.0
    pl.set_mode("normal")
    off = pl.step(2000)
    np.testing.assert_allclose(off["lam"][0, n_ramp // 2 - 1], 0.5, atol=2e-3)
    # bumpless: the commanded torque has no step at either switch
    jump = np.abs(np.diff(np.concatenate([on["Q_c"][0], off["Q_c"][0]])))
    assert jump.max() < 0.02 * pl.Q_rated


@pytest.mark.parametrize("adverse", ["power", "antispin"])
def test_compiled_plant_gives_the_numpy_samples(adverse):
    """Issue 11: the numba loop (plant_sim/compiled.py) calls the same equation functions as the numpy
    path; the samples agree to rounding (a few ulp) and the ventilation levels exactly, in both seas,
    through mode switches, with either adverse-mode controller (issue 19 item 6)."""
    pytest.importorskip("numba", reason="the [fast] extra")
    P = with_adverse(adverse)
    conds = conditions.parse("12,28,7,1")
    for sea in ("regular", "irregular"):
        a, b = Plant(P, conds, sea, seed=3, backend="numpy"), Plant(P, conds, sea, seed=3, backend="numba")
        ra, rb = [], []
        for k in range(40):
            if k == 10:
                a.set_mode("adverse", 0), b.set_mode("adverse", 0)
            if k == 25:
                a.set_mode("normal", 0), b.set_mode("normal", 0)
            ra.append(a.step(250))
            rb.append(b.step(250))
        for key in ("Q_m", "omega", "u", "beta_T", "v", "lam", "i_abc", "speed_rpm", "acc_z_stern"):
            A, B = (np.concatenate([r[key] for r in rs], axis=1) for rs in (ra, rb))
            np.testing.assert_allclose(B, A, rtol=1e-12, atol=1e-9, err_msg=f"{sea} {key}")
        for key in ("level", "mode"):
            np.testing.assert_array_equal(*(np.concatenate([r[key] for r in rs], axis=1) for rs in (ra, rb)))


def test_numpy_plant_runs_without_numba(monkeypatch):
    from propvent.plant_sim import compiled
    monkeypatch.setattr(compiled, "numba", None)
    P = config.plant_params()
    assert Plant(P, conditions.parse("12"), "regular", seed=0).backend == "numpy"     # auto falls back
    with pytest.raises(ValueError, match=r"\[fast\]"):
        Plant(P, conditions.parse("12"), "regular", seed=0, backend="numba")


# --- issue 19 item 6: the adverse mode that does not race ---------------------------------------

def lifted_out(pl: Plant, t_on: float, t_off: float, h_over_R: float = -1.0) -> Plant:
    """Replace the sea's submergence by h/R = `h_over_R` for t_on <= t < t_off: the propeller out of
    the water (eq. 9: beta_T = 0 below h/R = -0.48), the limiting ventilation event (total load loss)."""
    sea = pl._exogenous
    R = P["propeller"]["D"] / 2

    def exo(t):
        e = dict(sea(t))
        e["h"] = np.where(((t >= t_on) & (t < t_off))[None, :], h_over_R * R, e["h"])
        return e
    pl._exogenous = exo
    return pl


def limited_speed(P_ref, omega_zero, band, k_omega):
    """Closed form: the shaft speed where speed-limited power control, Q = P_ref (omega_zero - omega) /
    (band omega), balances friction alone (no propeller load): k_omega band omega^2 + P_ref omega -
    P_ref omega_zero = 0, the positive root (in the cancellation-free form) [rad/s]."""
    a = k_omega * band
    return 2.0 * P_ref * omega_zero / (P_ref + np.sqrt(P_ref**2 + 4.0 * a * P_ref * omega_zero))


@pytest.mark.parametrize("adverse", ["antispin", "power"])
def test_adverse_mode_racing_in_a_total_load_loss(adverse):
    """Calm water, adverse mode fully active, then the propeller lifted out for 15 s and put back.
    The shaft settles where the limiter's torque meets friction (closed form `limited_speed`, from
    config levels, not from the plant's code); "antispin" stays below its reference throughout and the
    motor power never exceeds the held set-point; today's "power" mode races to ~+25 %."""
    PP = with_adverse(adverse)
    ctl = PP["control"]
    start, zero = ((ctl["antispin"]["speed_start"], ctl["antispin"]["speed_zero"]) if adverse == "antispin" else
                   (ctl["overspeed_start"], ctl["overspeed_zero"]))
    pl = lifted_out(Plant(PP, [Condition(0, wind=0.0, period=10.0, hs=1e-4)], "regular", seed=3), 4.0, 19.0)
    pl.step(2000)
    pl.set_mode("adverse")
    before = pl.step(2000)                       # the switch ramp (1 s) and 1 s fully adverse
    P_ref, w_ref = float(pl.P_ref[0]), float(pl.omega_ref[0])
    lifted = pl.step(15000)   # limiter time constant Is / (P_ref / (omega band)) ~ 1.2 s in "power" mode at this load
    back = pl.step(6000)
    assert np.all(lifted["beta_T"] == 0.0) and np.all(lifted["Q_p"] == 0.0)   # the event is a total load loss
    w_star = limited_speed(P_ref, (1 + zero) * w_ref, (zero - start) * w_ref, PP["shaft"]["k_omega"])
    assert lifted["omega"][0, -1] == pytest.approx(w_star, rel=1e-4)          # settled on the closed form
    w_all = np.concatenate([before["omega"][0, 1000:], lifted["omega"][0], back["omega"][0]])
    if adverse == "antispin":
        assert w_star < w_ref and w_all.max() <= w_star * (1 + 1e-6)          # overdamped: no overshoot past it
        P_all = np.concatenate([lifted["P_m"][0], back["P_m"][0]])
        assert P_all.max() <= P_ref * (1 + 1e-3)                              # the grid never sees more than P_ref
        assert back["omega"][0, -1] < w_ref                                    # recovered, still below the reference
    else:
        assert w_star > 1.2 * w_ref and w_all.max() > 1.2 * w_ref             # today's mode races
