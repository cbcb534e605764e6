"""The plant's per-sample loop compiled with numba (the optional extra `pip install -e '.[fast]'`).

One definition of each equation (principle 2): the kernel below calls the very functions of
plant_sim/physics.py and the controllers of plant_sim/plant.py, each compiled by `numba.njit` from
its Python source, on one condition's scalars at a time; Plant.step's numpy path calls the same
functions on arrays of conditions. tests/test_plant.py proves both give the same samples.
Without numba installed, `available()` is False and Plant uses the numpy path.
"""
from __future__ import annotations

import numpy as np

try:
    import numba
except ImportError:      # the extra is optional
    numba = None

KERNEL_OUTPUTS = ("Q_m", "Q_p", "T_p", "omega", "u", "lam", "theta", "Q_c", "beta_T", "beta_Q", "v", "h_on")


def available() -> bool:
    return numba is not None


_kernel = None


def kernel():
    """The compiled loop, built on first use (numba compiles it once per process; cached on disk)."""
    global _kernel
    if _kernel is not None:
        return _kernel
    if numba is None:
        raise RuntimeError("the compiled plant needs numba: pip install -e '.[fast]'")
    from . import physics as ph
    from . import control
    jit = numba.njit(cache=True)
    f = {name: jit(getattr(ph, name)) for name in (
        "propeller_inflow", "advance_ratio", "open_water_coefficient", "propeller_thrust", "inception_submergence",
        "actuator_disk_suction_head", "ventilated_fraction_step", "revolution_rate", "ventilated_thrust_ratio",
        "ventilated_thrust_factor", "torque_loss_factor", "propeller_torque", "motor_torque_step",
        "shaft_acceleration", "hull_resistance", "wind_force", "surge_acceleration")}
    f.update({name: jit(getattr(control, name)) for name in (
        "speed_pi_command", "anti_spin_command", "blended_command", "pi_integrator_step", "power_reference_step",
        "mode_blend_step")})
    propeller_inflow, advance_ratio, open_water_coefficient = f["propeller_inflow"], f["advance_ratio"], \
        f["open_water_coefficient"]
    propeller_thrust, inception_submergence, suction = f["propeller_thrust"], f["inception_submergence"], \
        f["actuator_disk_suction_head"]
    vent_step, rev_rate, vent_ratio = f["ventilated_fraction_step"], f["revolution_rate"], f["ventilated_thrust_ratio"]
    vent_factor, torque_loss, prop_torque = f["ventilated_thrust_factor"], f["torque_loss_factor"], f["propeller_torque"]
    motor_step, shaft_acc, hull_res, wind_force, surge_acc = f["motor_torque_step"], f["shaft_acceleration"], \
        f["hull_resistance"], f["wind_force"], f["surge_acceleration"]
    speed_pi, anti_spin, blended = f["speed_pi_command"], f["anti_spin_command"], f["blended_command"]
    pi_step, pref_step, blend_step = f["pi_integrator_step"], f["power_reference_step"], f["mode_blend_step"]

    @jit
    def loop(state, va_wave, X_W, h_over_R, beta_E, h_sec, w_ref, wind, target, hold, inv_band, KTc, KQc, consts,
             ventilated, out):
        """state (9, n): u, omega, Qm, integ, lam, P_ref, theta, v, h_on (updated in place);
        exogenous (n, m) arrays; out (12, n, m) in KERNEL_OUTPUTS order."""
        (dt, wp, D, rho, g, R, A_disk, c_suct, dh_hyst, rev_on, rev_off, EAR, kt_cl, ripple, Z, Kp, Ki, os_zero,
         Qlim, Tm, Is, kw, Rref, u0, rho_a, C_XA, A_X, npr, td, a_pref, a_ramp, m_ship, m11) = consts
        n, m = va_wave.shape
        two_pi = 2.0 * np.pi
        for c in range(n):
            u, omega, Qm, integ, lam, P_ref, theta, v_frac, h_on = state[:, c]
            for j in range(m):
                nn = omega / two_pi
                Va = propeller_inflow(u, wp, va_wave[c, j])
                J = advance_ratio(Va, nn, D)
                KT = open_water_coefficient(KTc, J)
                KQ = open_water_coefficient(KQc, J)
                T_wet = propeller_thrust(1.0, KT, nn, rho, D)
                if ventilated:
                    h_on = inception_submergence(suction(T_wet, Va, rho, g, A_disk), R, c_suct)
                    v_frac = vent_step(v_frac, h_over_R[c, j], h_on, h_on + dh_hyst, rev_rate(nn, rev_on, dt),
                                       rev_rate(nn, rev_off, dt))
                    beta_V = vent_ratio(KT, h_sec[c, j], Va, nn, D, EAR, kt_cl, g)
                    bT = vent_factor(beta_E[c, j], v_frac, beta_V)
                else:
                    bT = beta_E[c, j]
                bQ = torque_loss(bT, 0.85)
                rip = 1.0 + ripple * np.sin(Z * theta)
                Qp = prop_torque(bQ, KQ, nn, rho, D) * rip
                Tp = bT * T_wet * rip
                Qc_n = speed_pi(w_ref[c], omega, integ, Kp)
                Qc_a = anti_spin(P_ref, omega, w_ref[c], os_zero, inv_band[c])
                Qc = blended(Qc_n, Qc_a, lam, Qlim)
                Qm = motor_step(Qm, Qc, Tm, dt)
                e = w_ref[c] - omega
                omega = omega + dt * shaft_acc(Qm, Qp, omega, Is, kw)
                X_H = hull_res(u, Rref, u0)
                X_A = wind_force(wind[c] + u, rho_a, C_XA, A_X)
                u = u + dt * surge_acc(X_H, npr * (1 - td) * Tp, X_A, X_W[c, j], 0.0, 0.0, m_ship, m11)
                theta = theta + dt * omega
                integ = pi_step(integ, e, Qc, Kp, Ki, dt, Qlim, hold[c] * (1.0 if lam >= 1.0 else 0.0))
                P_ref = pref_step(P_ref, Qm * omega, a_pref, hold[c])
                lam = blend_step(lam, target[c], a_ramp)
                out[0, c, j], out[1, c, j], out[2, c, j], out[3, c, j], out[4, c, j] = Qm, Qp, Tp, omega, u
                out[5, c, j], out[6, c, j], out[7, c, j], out[8, c, j], out[9, c, j] = lam, theta, Qc, bT, bQ
                out[10, c, j], out[11, c, j] = v_frac, h_on
            state[0, c], state[1, c], state[2, c], state[3, c], state[4, c] = u, omega, Qm, integ, lam
            state[5, c], state[6, c], state[7, c], state[8, c] = P_ref, theta, v_frac, h_on

    _kernel = loop
    return loop
