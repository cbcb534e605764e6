"""The ship propulsion plant: one class, a plain `step(m)` that advances m samples.

`Plant` simulates one or many sea conditions at once (numpy arrays over conditions). The real-time
publisher uses it with one condition and small blocks, the batch generator with all conditions and
large blocks; both run this code, and the samples agree for the same seed (tests/test_plant.py).

Control (issue 2, results in docs/results.md "The plant"):
- normal mode: PI motor-speed control (the paper's choice);
- adverse mode: power control Q_c = P_ref / omega with a speed limiter (`anti_spin_command`), in one
  of two settings (configs/plant.toml [control] adverse, issue 19 item 6): "power", the limiter far
  above the reference (+10..+25 %), so the grid sees a steady power and the shaft may speed up in
  ventilation and wave troughs; "antispin", Smogeli's speed-limited power control, the limiter just
  below the reference (torque zero at the reference), so the shaft never races past it and the
  power dips instead (`adverse_speed_band` picks the levels);
- a switch ramps the torque command linearly from one controller to the other over
  `transition_time`; the PI integrator tracks the applied torque once adverse mode is fully active
  (blend lam = 1), so the return to normal starts from the applied torque and is bumpless.

`Plant.step` is a loop over samples that calls the equation functions of propvent.plant_sim.physics and the
controller functions of propvent.plant_sim.control, all elementwise on arrays over conditions (plain arithmetic, no Python
objects), so the loop can later be compiled unchanged.
"""
from __future__ import annotations

import numpy as np

from ..core.conditions import Condition
from ..core.constants import KN, MODES
from . import physics as ph
from .control import (adverse_speed_band, anti_spin_command, blended_command, mode_blend_step,
                               pi_integrator_step, power_reference_step, speed_pi_command)
from .sea import SeaResponse, irregular_components, regular_components
from .truth import ventilation_level


def condition_seed(seed: int, cond: Condition, sea: str) -> np.random.SeedSequence:
    """Per-condition seed sequence, so a condition's samples do not depend on which others run beside it."""
    key = [int(seed), int(cond.no), int(round(cond.wind * 100)), int(round(cond.period * 100)),
           int(round(cond.hs * 100)), 0 if sea == "regular" else 1]
    return np.random.SeedSequence(key)


class Plant:
    """Motor, shaft, propeller, surge and controller for n sea conditions, stepped at `rate` Hz."""

    def __init__(self, params: dict, conditions: list[Condition], sea: str = "regular", seed: int = 0,
                 rate: float = 1000.0, backend: str = "auto"):
        """backend: "numpy" (the reference: each equation on arrays of conditions), "numba" (the same
        equations compiled, plant_sim/compiled.py, optional extra [fast]), or "auto" (numba if installed)."""
        if sea not in ("regular", "irregular"):
            raise ValueError(f"sea must be 'regular' or 'irregular', not {sea!r}")
        from . import compiled
        if backend == "auto":
            backend = "numba" if compiled.available() else "numpy"
        if backend not in ("numpy", "numba"):
            raise ValueError(f"plant backend must be 'numpy', 'numba' or 'auto', not {backend!r}")
        if backend == "numba" and not compiled.available():
            raise ValueError("the numba plant backend needs numba: pip install -e '.[fast]'")
        self.backend = backend
        adverse_speed_band(params["control"])   # refuse an unknown adverse mode here, not at the first step
        self.p, self.conditions, self.sea, self.seed, self.rate = params, list(conditions), sea, seed, rate
        self.dt = 1.0 / rate
        env, ship, prop, shaft, motor, ctl = (params[k] for k in ("environment", "ship", "propeller", "shaft", "motor", "control"))
        self.n = len(self.conditions)
        self.u0 = ship["speed_kn"] * KN
        self.KT = np.asarray(ph.fit_open_water(prop["J_table"], prop["KT_table"]))
        self.KQ = np.asarray(ph.fit_open_water(prop["J_table"], prop["KQ_table"]))
        self.omega_rated = motor["n_rated_rpm"] * 2 * np.pi / 60
        self.Q_rated = motor["P_rated"] / self.omega_rated
        self.psi_f = ph.pmsm_flux_linkage(motor["P_rated"], motor["n_rated_rpm"], motor["pole_pairs"], motor["I_rated_rms"])
        self.Kp = shaft["Is"] * ctl["speed_bandwidth"]
        self.Ki = self.Kp * ctl["speed_bandwidth"] / 4.0
        self.m = env["rho_w"] * ship["Cb"] * ship["L"] * ship["B"] * ship["d"]
        self.m11 = ship["added_mass_ratio"] * self.m

        self.seas, self.rng_i, self.rng_n, self.gain, self.offset, self.rng_mru, self.mru_bias = [], [], [], [], [], [], []
        sen = params["sensors"]
        for c in self.conditions:
            ss = condition_seed(seed, c, sea)
            s_sea, s_cur, s_spd, s_cal = ss.spawn(4)
            comps = (regular_components(c.hs, c.period, params["sea"]["regular_height_factor"]) if sea == "regular" else
                     irregular_components(c.hs, c.period, params["sea"]["irregular_components"],
                                          np.random.default_rng(s_sea), params["sea"]["jonswap_gamma"]))
            self.seas.append(SeaResponse(comps, ship, env, self.u0, params["sea"].get("hydrodynamics", "jensen"),
                                         params["sea"].get("panel_hull", "hull")))
            self.rng_i.append(np.random.default_rng(s_cur))
            self.rng_n.append(np.random.default_rng(s_spd))
            cal = np.random.default_rng(s_cal)
            self.gain.append(1.0 + sen["current_gain_error"] * cal.standard_normal(3))
            self.offset.append(sen["current_offset"] * motor["I_rated_rms"] * cal.standard_normal(3))
            # motion reference unit: its own child seed (index 5; 4 is propvent.plant_sim.dataset's switching
            # schedule), so the other signals' random streams are unchanged; biases drawn once per run
            mru = np.random.default_rng(condition_seed(seed, c, sea).spawn(6)[5])
            self.mru_bias.append(np.array([sen["mru_acc_bias"], sen["mru_rate_bias"]]) * mru.standard_normal(2))
            self.rng_mru.append(mru)
        self.gain, self.offset, self.mru_bias = np.array(self.gain), np.array(self.offset), np.array(self.mru_bias)
        self.wind = np.array([c.wind for c in self.conditions])
        self.drift = np.array([s.drift for s in self.seas])
        self._init_steady_state()
        self.i = 0  # index of the next sample
        self._exo_cache = (None, None, None)

    # --- initial condition ----------------------------------------------------------------
    def _open_water(self, n, Va):
        D = self.p["propeller"]["D"]
        J = ph.advance_ratio(Va, n, D)
        return ph.open_water_coefficient(self.KT, J), ph.open_water_coefficient(self.KQ, J)

    def _init_steady_state(self):
        """Shaft speed reference: the rpm at which the mean thrust holds 6 kn against calm-water
        resistance, head wind (eq. 6) and wave drift (eq. 8), solved by bisection per condition."""
        env, ship, prop = self.p["environment"], self.p["ship"], self.p["propeller"]
        u = np.full(self.n, self.u0)
        R = (-ph.hull_resistance(u, ship["calm_resistance_6kn"], self.u0)
             - ph.wind_force(self.wind + u, env["rho_a"], ship["C_XA"], ship["frontal_area"]) - self.drift)
        T_req = R / (ship["n_propulsors"] * (1 - ship["thrust_deduction"]))
        Va = u * (1 - ship["wake_fraction"])
        lo, hi = np.full(self.n, 0.05), np.full(self.n, 5.0)
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            KT, _ = self._open_water(mid, Va)
            T = ph.propeller_thrust(1.0, KT, mid, env["rho_w"], prop["D"])
            lo, hi = np.where(T < T_req, mid, lo), np.where(T < T_req, hi, mid)
        n0 = 0.5 * (lo + hi)
        _, KQ = self._open_water(n0, Va)
        Qp0 = ph.propeller_torque(1.0, KQ, n0, env["rho_w"], prop["D"])
        self.omega_ref = 2 * np.pi * n0
        # start on the periodic surge response to the first-order force X sin(we t + phi) of eq. (7),
        # u = u0 - X / ((m + m11) we) cos(we t + phi), so the run has no spurious mean-speed offset
        m_tot = self.m + self.m11
        self.u = u - np.array([np.sum(s.x1_amp / (m_tot * s.we) * np.cos(s.phi)) for s in self.seas])
        self.omega = self.omega_ref.copy()
        self.Q_m = Qp0 + self.p["shaft"]["k_omega"] * self.omega
        self.integ = self.Q_m.copy()      # PI integral state [N m]; output = Kp e + integ
        self.lam = np.zeros(self.n)       # controller blend: 0 normal, 1 adverse
        self.target = np.zeros(self.n)    # commanded mode: 0 normal, 1 adverse
        self.P_ref = self.Q_m * self.omega
        self.theta = np.zeros(self.n)     # shaft angle [rad]
        self.v = np.zeros(self.n)         # ventilated blade fraction [-] (physics.ventilated_fraction_step)
        self.h_on = np.ones(self.n)       # ventilation inception submergence h/R [-] (physics.inception_submergence)

    # --- commands -------------------------------------------------------------------------
    def set_mode(self, mode: str, which: int | slice = slice(None)):
        """Apply a switch command: the controller blend ramps toward `mode` over transition_time."""
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, not {mode!r}")
        self.target[which] = MODES.index(mode)

    # --- wave-driven inputs ---------------------------------------------------------------
    def _exogenous(self, t):
        """Wave signals at sample times t (shape m), evaluated on the exo_rate grid and linearly
        interpolated: a pure function of time, identical for any block size."""
        r = self.p["sea"]["exo_rate"]
        k0 = int(np.floor(t[0] * r + 1e-9))
        k1 = int(np.floor(t[-1] * r + 1e-9)) + 2
        end, g0, grid = self._exo_cache
        if end is None or not (g0 <= k0 and end >= k1):
            g0, end = k0, max(k1, k0 + int(r))  # evaluate at least one second ahead
            tg = np.arange(g0, end) / r
            per = [s.at(tg) for s in self.seas]
            grid = {name: np.stack([p_[name] for p_ in per]) for name in per[0]}  # (n, grid points)
            self._exo_cache = (end, g0, grid)
        # linear interpolation between grid points, the same arithmetic for every block size
        x = t * r
        j_abs = np.floor(x + 1e-9)
        f = x - j_abs
        j = j_abs.astype(int) - g0
        return {name: v[:, j] * (1.0 - f) + v[:, j + 1] * f for name, v in grid.items()}

    # --- the dynamics ---------------------------------------------------------------------
    def step(self, m: int = 1) -> dict:
        """Advance m samples; returns published signals and truth, arrays shaped (n, m) (i_abc (n, m, 3)).
        Per sample: inflow (eq. 11) -> open water (eq. 3) -> ventilated branch -> loss factors (9, 10)
        -> propeller torque and thrust (3) -> the two controllers and their blend -> motor (1) ->
        shaft (2) -> surge (4) -> controller states."""
        env, ship, prop, shaft, motor, ctl, sen, ven = (self.p[k] for k in (
            "environment", "ship", "propeller", "shaft", "motor", "control", "sensors", "ventilation"))
        dt, n_c = self.dt, self.n
        idx = self.i + np.arange(m)
        t = idx * dt
        exo = self._exogenous(t)
        R = prop["D"] / 2
        h_sub = exo["h"]
        h_over_R = h_sub / R
        beta_E = ph.thrust_loss_factor(h_over_R)                     # eq. (9), emergence
        h_sec = ph.section_depth(h_sub, R)                           # mean depth of the upper 0.7R sections
        ventilated = ven["model"] == "ventilated"
        if ventilated:
            c_suct, dh_hyst = ven["suction_factor"], ven["hysteresis_h_over_R"]
            rev_on, rev_off = ven["growth_revolutions"], ven["washout_revolutions"]
            EAR, kt_cl = prop["blade_area_ratio"], ven["kt_per_cl"]
        rho, g, D, Is, kw, Tm = env["rho_w"], env["g"], prop["D"], shaft["Is"], shaft["k_omega"], motor["Tm"]
        A_disk = np.pi * R * R
        Qlim = motor["torque_limit"] * self.Q_rated
        npr, td, wp = ship["n_propulsors"], ship["thrust_deduction"], ship["wake_fraction"]
        Rref, u0 = ship["calm_resistance_6kn"], self.u0
        rho_a, C_XA, A_X = env["rho_a"], ship["C_XA"], ship["frontal_area"]
        os_start, os_zero = adverse_speed_band(ctl)                  # the configured adverse mode's limiter
        a_ramp = dt / ctl["transition_time"]
        a_pref = dt / ctl["power_ref_tau"]
        ripple, Z = prop["blade_ripple"], prop["Z"]
        Kp, Ki = self.Kp, self.Ki
        inv_band = 1.0 / ((os_zero - os_start) * self.omega_ref)
        KTc, KQc, wind = self.KT, self.KQ, self.wind
        two_pi = 2.0 * np.pi

        names = ("Q_m", "Q_p", "T_p", "omega", "u", "lam", "theta", "Q_c", "beta_T", "beta_Q", "v", "h_on")
        if self.backend == "numba":
            return self._finish(m, idx, t, exo, h_over_R, self._step_compiled(
                m, exo, h_over_R, beta_E, h_sec, ventilated, locals()), sen, motor, ven)
        out = {k: np.empty((n_c, m)) for k in names}
        o_Qm, o_Qp, o_Tp, o_w, o_u, o_lam, o_th, o_Qc, o_bT, o_bQ, o_v, o_hon = (out[k] for k in names)
        u, omega, Qm, integ, lam, P_ref, theta = self.u, self.omega, self.Q_m, self.integ, self.lam, self.P_ref, self.theta
        v_frac, h_on = self.v, self.h_on
        target, w_ref = self.target, self.omega_ref
        hold = (target > 0) * 1.0               # adverse commanded: the power set-point is frozen
        # eq. (4)'s q w coupling is dropped: with linear heave/pitch its mean is a spurious surge force
        va_wave, X_W = exo["va_wave"], exo["X_W"]
        for j in range(m):
            n = omega / two_pi
            Va = ph.propeller_inflow(u, wp, va_wave[:, j])               # eq. (11)
            J = ph.advance_ratio(Va, n, D)
            KT = ph.open_water_coefficient(KTc, J)
            KQ = ph.open_water_coefficient(KQc, J)
            T_wet = ph.propeller_thrust(1.0, KT, n, rho, D)              # eq. (3), no loss
            if ventilated:
                # inception from the wetted propeller's loading; growth and wash-out in revolutions
                h_on = ph.inception_submergence(ph.actuator_disk_suction_head(T_wet, Va, rho, g, A_disk), R, c_suct)
                v_frac = ph.ventilated_fraction_step(v_frac, h_over_R[:, j], h_on, h_on + dh_hyst,
                                                     ph.revolution_rate(n, rev_on, dt), ph.revolution_rate(n, rev_off, dt))
                beta_V = ph.ventilated_thrust_ratio(KT, h_sec[:, j], Va, n, D, EAR, kt_cl, g)
                bT = ph.ventilated_thrust_factor(beta_E[:, j], v_frac, beta_V)
            else:
                bT = beta_E[:, j]
            bQ = ph.torque_loss_factor(bT)                                # eq. (10)
            rip = 1.0 + ripple * np.sin(Z * theta)
            Qp = ph.propeller_torque(bQ, KQ, n, rho, D) * rip            # eq. (3)
            Tp = bT * T_wet * rip                                        # eq. (3): beta_T K_T rho n^2 D^4
            # the two controllers, blended
            Qc_n = speed_pi_command(w_ref, omega, integ, Kp)
            Qc_a = anti_spin_command(P_ref, omega, w_ref, os_zero, inv_band)
            Qc = blended_command(Qc_n, Qc_a, lam, Qlim)
            # plant
            Qm = ph.motor_torque_step(Qm, Qc, Tm, dt)                      # eq. (1)
            e = w_ref - omega
            omega = omega + dt * ph.shaft_acceleration(Qm, Qp, omega, Is, kw)   # eq. (2)
            X_H = ph.hull_resistance(u, Rref, u0)
            X_A = ph.wind_force(wind + u, rho_a, C_XA, A_X)                # eq. (6)
            u = u + dt * ph.surge_acceleration(X_H, npr * (1 - td) * Tp, X_A, X_W[:, j], 0.0, 0.0, self.m, self.m11)  # eq. (4)
            theta = theta + dt * omega
            # controller states (tracking only once adverse mode is fully active, so the switch-on ramp
            # is a true linear blend over transition_time; the return to normal starts from the applied torque)
            integ = pi_integrator_step(integ, e, Qc, Kp, Ki, dt, Qlim, hold * (lam >= 1.0))
            P_ref = power_reference_step(P_ref, Qm * omega, a_pref, hold)
            lam = mode_blend_step(lam, target, a_ramp)                      # target is 0 or 1
            o_Qm[:, j], o_Qp[:, j], o_Tp[:, j], o_w[:, j], o_u[:, j] = Qm, Qp, Tp, omega, u
            o_lam[:, j], o_th[:, j], o_Qc[:, j], o_bT[:, j], o_bQ[:, j] = lam, theta, Qc, bT, bQ
            o_v[:, j], o_hon[:, j] = v_frac, h_on
        self.u, self.omega, self.Q_m, self.integ, self.lam, self.P_ref, self.theta = u, omega, Qm, integ, lam, P_ref, theta
        self.v, self.h_on = v_frac, h_on
        return self._finish(m, idx, t, exo, h_over_R, out, sen, motor, ven)

    def _step_compiled(self, m, exo, h_over_R, beta_E, h_sec, ventilated, k) -> dict:
        """The same per-sample loop as `step`'s, compiled (plant_sim/compiled.py); k: step's locals."""
        from . import compiled
        n_c = self.n
        state = np.array([self.u, self.omega, self.Q_m, self.integ, self.lam, self.P_ref, self.theta, self.v,
                          self.h_on], dtype=np.float64)
        vent = self.p["ventilation"]
        consts = (k["dt"], k["wp"], k["D"], k["rho"], k["g"], k["R"], k["A_disk"],
                  *((k["c_suct"], k["dh_hyst"], k["rev_on"], k["rev_off"], k["EAR"], k["kt_cl"]) if ventilated else
                    (0.0, 0.0, 1.0, 1.0, 1.0, vent["kt_per_cl"])),
                  k["ripple"], float(k["Z"]), k["Kp"], k["Ki"], k["os_zero"], k["Qlim"], k["Tm"], k["Is"], k["kw"], k["Rref"],
                  k["u0"], k["rho_a"], k["C_XA"], k["A_X"], float(k["npr"]), k["td"], k["a_pref"], k["a_ramp"], self.m,
                  self.m11)
        consts = tuple(float(x) for x in consts)
        out = np.empty((len(compiled.KERNEL_OUTPUTS), n_c, m))
        compiled.kernel()(state, np.ascontiguousarray(exo["va_wave"]), np.ascontiguousarray(exo["X_W"]),
                          np.ascontiguousarray(h_over_R), np.ascontiguousarray(beta_E), np.ascontiguousarray(h_sec),
                          np.asarray(self.omega_ref, float), np.asarray(self.wind, float),
                          np.asarray(self.target, float), (self.target > 0) * 1.0, np.asarray(k["inv_band"], float),
                          np.asarray(self.KT, float), np.asarray(self.KQ, float), consts, bool(ventilated), out)
        (self.u, self.omega, self.Q_m, self.integ, self.lam, self.P_ref, self.theta, self.v, self.h_on) = \
            (state[i].copy() for i in range(9))
        return dict(zip(compiled.KERNEL_OUTPUTS, out))

    def _finish(self, m, idx, t, exo, h_over_R, out, sen, motor, ven) -> dict:
        """After the loop: sensors, truth and the returned columns (both backends)."""
        n_c = self.n
        self.i += m

        # measurements: three phase currents (PMSM, eq. in physics.phase_currents) and speed, with sensor errors
        i_q = ph.phase_current_amplitude(out["Q_m"], motor["pole_pairs"], self.psi_f)
        i_abc = ph.phase_currents(i_q, motor["pole_pairs"] * out["theta"])
        noise_i = np.stack([r.standard_normal((m, 3)) for r in self.rng_i])
        noise_n = np.stack([r.standard_normal(m) for r in self.rng_n])
        i_abc = i_abc * self.gain[:, None, :] + self.offset[:, None, :] + sen["current_noise"] * motor["I_rated_rms"] * noise_i
        speed_rpm = out["omega"] * 60 / (2 * np.pi) + sen["speed_noise_rpm"] * noise_n
        # motion reference unit at the stern: vertical acceleration (z up) and pitch rate (bow-up positive)
        noise_mru = np.stack([r.standard_normal((m, 2)) for r in self.rng_mru])   # (n, m, 2)
        acc_z_stern = exo["acc_z_stern"] + self.mru_bias[:, 0:1] + sen["mru_acc_noise"] * noise_mru[..., 0]
        pitch_rate = exo["q"] + self.mru_bias[:, 1:2] + sen["mru_rate_noise"] * noise_mru[..., 1]
        level = ventilation_level(out["beta_T"], ven["partial_below"], ven["full_at_or_below"])
        return dict(
            seq=np.broadcast_to(idx, (n_c, m)), t_sim=np.broadcast_to(t, (n_c, m)), i_abc=i_abc, speed_rpm=speed_rpm,
            acc_z_stern=acc_z_stern, pitch_rate=pitch_rate,
            mode=(self.target[:, None] * np.ones((1, m))).astype(np.int8), lam=out["lam"],
            h_over_R=h_over_R, beta_T=out["beta_T"], beta_Q=out["beta_Q"], v=out["v"], h_on_R=out["h_on"],
            Q_m=out["Q_m"], Q_p=out["Q_p"], T_p=out["T_p"],
            Q_c=out["Q_c"], omega=out["omega"], shaft_rpm=out["omega"] * 60 / (2 * np.pi), u=out["u"],
            zeta_p=exo["zeta_p"], heave=exo["heave"], pitch=exo["pitch"], z_stern=exo["z_stern"],
            acc_z_stern_true=exo["acc_z_stern"], pitch_rate_true=exo["q"],
            P_m=out["Q_m"] * out["omega"], level=level,
        )
