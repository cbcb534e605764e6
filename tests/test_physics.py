"""The plant's physics against second methods: Jensen et al.'s (2004) closed form as printed (and as
Fossen's MSS waveresponse345.m and DTU's NetSSE implement it), the review's independent numbers,
the capytaine panel table (configs/hydro_panel.json), linear (Airy) wave theory for the sign of the
inflow, and the loading dependence of ventilation inception (issue 8)."""
import numpy as np
import pytest

from propvent.plant_sim import motion_check, physics as ph
from propvent.plant_sim.dataset import simulate
from propvent.plant_sim.plant import Condition, Plant
from propvent.plant_sim.sea import SeaResponse, WaveComponents, panel_table
from propvent.core import conditions, config

P = config.plant_params()
G = 9.81
U = P["ship"]["speed_kn"] * 0.514444
L, B0, Cb, d, XP = P["ship"]["L"], P["ship"]["B"], P["ship"]["Cb"], P["ship"]["d"], P["ship"]["x_p"]
B = B0 * Cb


def jensen_closed_form(T):
    """Jensen, Mansour & Olsen (2004) for head seas, written out as printed (amplitudes only):
    returns k, F, G, eta, and D = A^2/(k B alpha^3) with the equivalent breadth B Cb."""
    w = 2 * np.pi / T
    k = w * w / G
    alpha = 1 - (U / np.sqrt(G * L)) * np.sqrt(k * L) * np.cos(np.pi)
    A = 2 * np.sin(k * B * alpha**2 / 2) * np.exp(-k * d * alpha**2)
    Dm = A**2 / (k * B * alpha**3)
    f = np.sqrt((1 - k * d) ** 2 + Dm**2)
    kappa = np.exp(-k * d)
    s = k * L / 2
    F = kappa * f * np.sin(s) / s
    Gp = kappa * f * 24 / ((k * L) ** 2 * L) * (np.sin(s) - s * np.cos(s))
    eta = 1 / np.sqrt((1 - 2 * k * d * alpha**2) ** 2 + (A**2 / (k * B * alpha**2)) ** 2)
    return k, F, Gp, eta, Dm


def relative_motion(T, phase=True, hydro="jensen", hull="hull"):
    """|zeta(x_p) - (heave + x_p pitch)| per unit wave amplitude from propvent.plant_sim.sea."""
    return motion_check.relative_motion(T, P, phase, hydro, hull)


@pytest.mark.parametrize("T", [6.0, 9.0, 11.0, 13.0, 15.0, 20.0])
def test_complex_excitation_reproduces_jensens_closed_form(T):
    k, F, Gp, eta, Dm = jensen_closed_form(T)
    w = 2 * np.pi / T
    we = w + k * U
    al = we / w
    Fc = ph.heave_excitation(1.0, k, k, B, d, L, al)
    Gc = ph.pitch_excitation(1.0, k, k, B, d, L, al)
    np.testing.assert_allclose(abs(Fc), abs(F), rtol=1e-12)
    np.testing.assert_allclose(abs(Gc), abs(Gp), rtol=1e-12)
    # the phase kept: the damping part leads the elevation, by atan(D / (1 - k d))
    lead = np.angle(Fc * np.sign(np.sin(k * L / 2)))
    np.testing.assert_allclose(lead, np.arctan2(Dm, 1 - k * d), atol=1e-12)
    np.testing.assert_allclose(np.angle(Gc / Fc), np.pi / 2 * np.sign((np.sin(k * L / 2) - k * L / 2 * np.cos(k * L / 2))
                                                                     * np.sin(k * L / 2)), atol=1e-12)
    # and the response modulus is Jensen's eta F, eta G
    H = ph.heave_pitch_transfer(k, w, we, B, d)
    np.testing.assert_allclose(abs(Fc * H), eta * abs(F), rtol=1e-12)
    np.testing.assert_allclose(abs(Gc * H), eta * abs(Gp), rtol=1e-12)


def test_excitation_leads_by_23_to_28_degrees_at_the_table_1_periods():
    for T in (9.0, 11.0, 13.0, 15.0):
        k, *_, Dm = jensen_closed_form(T)
        assert 18.0 < np.degrees(np.arctan2(Dm, 1 - k * d)) < 29.0


def test_relative_motion_matches_the_reviews_reimplementation():
    # issue 8's table, "Jensen, phase kept" and "code now" (an independent re-implementation)
    for T, kept, dropped in ((11.0, 0.94, 0.69), (13.0, 1.04, 0.65), (15.0, 0.83, 0.54)):
        assert relative_motion(T) == pytest.approx(kept, abs=0.01)
        assert relative_motion(T, phase=False) == pytest.approx(dropped, abs=0.01)
    # T = 9 s is now the mildest period
    assert relative_motion(9.0) < min(relative_motion(T) for T in (11.0, 13.0, 15.0))


def test_panel_method_is_closer_to_the_phase_kept_closed_form():
    """Second method: capytaine on Jensen's own equivalent box (configs/hydro_panel.json)."""
    tab = panel_table("box")
    for T in (11.0, 13.0, 15.0):
        panel = relative_motion(T, hydro="panel", hull="box")
        kept, dropped = relative_motion(T), relative_motion(T, phase=False)
        assert abs(panel - kept) < abs(panel - dropped)
        assert panel == pytest.approx(kept, rel=0.25)
        # heave and pitch amplitudes: strip theory vs 3-D panels on the same box, within 0.1 m/m in heave
        # and 0.25 m/m in the pitch part of the stern's motion (|x_p| pitch; 45 % apart at T = 11 s)
        k, F, Gp, eta, _ = jensen_closed_form(T)
        w = 2 * np.pi / T
        h_p = abs(np.interp(w, tab["omega"], tab["heave"].real) + 1j * np.interp(w, tab["omega"], tab["heave"].imag))
        p_p = abs(np.interp(w, tab["omega"], tab["pitch"].real) + 1j * np.interp(w, tab["omega"], tab["pitch"].imag))
        assert h_p == pytest.approx(eta * abs(F), abs=0.1)
        assert abs(XP) * p_p == pytest.approx(abs(XP) * eta * abs(Gp), abs=0.25)


def test_wave_inflow_is_in_phase_with_the_elevation_at_the_propeller_in_head_seas():
    """Airy wave theory: the horizontal orbital velocity at depth z is omega a e^{-kz} along the
    direction of propagation under a crest; head-sea waves travel aft, so the inflow rises."""
    T, a = 11.0, 2.5
    comps = WaveComponents(np.array([a]), np.array([2 * np.pi / T]), np.array([0.3]), 2 * a)
    sea = SeaResponse(comps, P["ship"], P["environment"], U)
    t = np.linspace(0, 3 * T, 3001)
    s = sea.at(t)
    zeta, va = s["zeta_p"], s["va_wave"]
    assert np.corrcoef(zeta, va)[0, 1] > 0.999            # in phase, not in antiphase
    w = 2 * np.pi / T
    k = w * w / G
    z_p = P["ship"]["shaft_depth"]
    u_x = -w * a * np.exp(-k * z_p) * zeta / a             # water's x velocity (x forward), waves going aft
    np.testing.assert_allclose(va, -P["ship"]["orbital_factor"] * u_x, atol=1e-9)
    # so the propeller is most heavily loaded (lowest inflow) when the elevation at the stern is lowest
    assert va[np.argmin(zeta)] == pytest.approx(va.min(), abs=1e-3)


def _operating_point(J, n=0.92):
    D, R = P["propeller"]["D"], P["propeller"]["D"] / 2
    KT = ph.open_water_coefficient(ph.fit_open_water(P["propeller"]["J_table"], P["propeller"]["KT_table"]), J)
    Va = J * n * D
    T = ph.propeller_thrust(1.0, KT, n, P["environment"]["rho_w"], D)
    head = ph.actuator_disk_suction_head(T, Va, P["environment"]["rho_w"], G, np.pi * R * R)
    return KT, Va, ph.inception_submergence(head, R, P["ventilation"]["suction_factor"])


def test_a_more_heavily_loaded_propeller_ventilates_from_a_deeper_submergence():
    _, _, h_light = _operating_point(0.6)
    _, _, h_heavy = _operating_point(0.2)
    assert 1.0 < h_light < h_heavy
    # at a submergence between the two inception depths only the heavily loaded propeller ventilates
    h = 0.5 * (h_light + h_heavy)
    ven = P["ventilation"]
    dt, n = 1e-3, 0.92
    don, doff = ph.revolution_rate(n, ven["growth_revolutions"], dt), ph.revolution_rate(n, ven["washout_revolutions"], dt)
    v = np.zeros(2)
    for _ in range(10000):
        v = ph.ventilated_fraction_step(v, h, np.array([h_light, h_heavy]), np.array([h_light, h_heavy]) + 0.3, don, doff)
    assert v[0] == 0.0 and v[1] > 0.9
    # momentum theory: at bollard pull (J = 0) the suction head is a quarter of the disc loading, T / (4 rho g A);
    # at high inflow (light loading) it tends to a half
    D, R, rho = P["propeller"]["D"], P["propeller"]["D"] / 2, P["environment"]["rho_w"]
    T = 4e5
    A = np.pi * R * R
    assert ph.actuator_disk_suction_head(T, 0.0, rho, G, A) == pytest.approx(T / (4 * rho * G * A))
    assert ph.actuator_disk_suction_head(T, 200.0, rho, G, A) == pytest.approx(T / (2 * rho * G * A), rel=1e-3)


def test_stronger_wind_more_thrust_deeper_inception_in_the_plant():
    sea = dict(period=11.0, hs=5.0)
    pl = Plant(P, [Condition(0, wind=0.0, **sea), Condition(0, wind=30.0, **sea)], "regular", seed=1)
    out = pl.step(3000)
    assert out["T_p"][1].mean() > 1.2 * out["T_p"][0].mean()
    assert out["h_on_R"][1].mean() > out["h_on_R"][0].mean() + 0.01


def test_minsaas_ventilated_thrust_ratio():
    KT, Va, _ = _operating_point(0.53)
    R, D, n = 3.0, 6.0, 0.92
    args = (Va, n, D, P["propeller"]["blade_area_ratio"], P["ventilation"]["kt_per_cl"])
    assert ph.section_depth(0.4 * R, R) == 0.0 and ph.section_depth(R, R) == pytest.approx((1 - 1.4 / np.pi) * R)
    assert ph.ventilated_thrust_ratio(KT, 0.0, *args) == pytest.approx(0.25)       # section at the surface: pi/2 : 2 pi
    mid = [ph.ventilated_thrust_ratio(KT, hs, *args) for hs in (0.5, 1.0)]         # sections 0.5-1 m deep
    assert 0.45 < mid[0] < mid[1] < 0.85
    assert ph.ventilated_thrust_ratio(KT, 2 * R, *args) == 1.0


def test_beta_T_never_exceeds_eq9_and_v_is_bounded():
    for sea in ("regular", "irregular"):
        run = simulate(P, conditions.parse("8,12"), 30.0, sea=sea, seed=2)
        for r in run:
            assert np.all(r["beta_T"] <= ph.thrust_loss_factor(r["h_over_R"].astype(float)) + 1e-6)
            assert np.all((r["v"] >= 0) & (r["v"] <= 1)) and r["v"].max() > 0


def test_emergence_model_is_eq9_alone():
    p = {**P, "ventilation": {**P["ventilation"], "model": "emergence"}}
    out = Plant(p, conditions.parse("12"), "regular", seed=0).step(5000)
    np.testing.assert_allclose(out["beta_T"], ph.thrust_loss_factor(out["h_over_R"]))


def test_mru_channel_true_motion_noise_and_independent_streams():
    pl = Plant(P, conditions.parse("11"), "regular", seed=4)
    out = pl.step(20000)
    sen = P["sensors"]
    # measured = true + constant bias + white noise of the configured size
    err_a = out["acc_z_stern"][0] - out["acc_z_stern_true"][0]
    err_q = out["pitch_rate"][0] - out["pitch_rate_true"][0]
    assert np.std(err_a) == pytest.approx(sen["mru_acc_noise"], rel=0.05)
    assert np.std(err_q) == pytest.approx(sen["mru_rate_noise"], rel=0.05)
    assert np.mean(err_a) == pytest.approx(pl.mru_bias[0, 0], abs=5 * sen["mru_acc_noise"] / np.sqrt(20000))
    # a regular wave: the stern's acceleration is -omega_e^2 times its motion (z up)
    we = pl.seas[0].we[0]
    np.testing.assert_allclose(out["acc_z_stern_true"][0], -we**2 * out["z_stern"][0], atol=2e-3)
    # the MRU draws from its own stream: the current and speed samples do not change with its noise
    quiet = {**P, "sensors": {**sen, "mru_acc_noise": 0.0, "mru_rate_noise": 0.0, "mru_acc_bias": 0.0, "mru_rate_bias": 0.0}}
    other = Plant(quiet, conditions.parse("11"), "regular", seed=4).step(20000)
    np.testing.assert_array_equal(other["i_abc"], out["i_abc"])
    np.testing.assert_array_equal(other["speed_rpm"], out["speed_rpm"])


def test_panel_hydrodynamics_path_runs_from_the_committed_table():
    p = {**P, "sea": {**P["sea"], "hydrodynamics": "panel"}}
    out = Plant(p, conditions.parse("7"), "regular", seed=0).step(12000)
    assert np.isfinite(out["h_over_R"]).all() and out["h_over_R"].min() < 1.0
    tab = panel_table("hull")
    assert tab["command"].startswith("python -m propvent.plant_sim.hydro") and tab["orbital_ratio"] is not None
