"""The paper's ship dynamics/control model (section 2), one physical effect per function.

Equation numbers refer to the paper (../shared/seed/000_da8a427b7bd08f8f.txt). SI units throughout:
torque N m, force N, angular speed rad/s, shaft speed n in rev/s, lengths m, time s.
Every function works elementwise on floats or numpy arrays, so the batch generator can step many
sea conditions at once and the real-time publisher one.
"""
from __future__ import annotations

import numpy as np

# --- Electric propulsion system (section 2.1) -------------------------------------------------

def motor_torque_step(Q_m, Q_c, Tm, dt):
    """Eq. (1): dQ_m/dt = (Q_c - Q_m) / T_m, integrated exactly over dt for constant Q_c [N m]."""
    return Q_c + (Q_m - Q_c) * np.exp(-dt / Tm)


def shaft_acceleration(Q_m, Q_p, omega, Is, k_omega):
    """Eq. (2): I_s domega/dt = Q_m - Q_p - k_omega omega; returns domega/dt [rad/s^2]."""
    return (Q_m - Q_p - k_omega * omega) / Is


def advance_ratio(Va, n, D):
    """J = V_a / (n D) [-], with n in rev/s; guarded near n = 0 (the propeller never stops here)."""
    return Va / (np.maximum(np.abs(n), 1e-3) * D)


def fit_open_water(J_table, K_table, degree=3):
    """Cubic fit of an open-water curve K(J) sampled from the B-series polynomials (REFERENCE.md)."""
    return np.polyfit(np.asarray(J_table), np.asarray(K_table), degree)


def open_water_coefficient(coeffs, J):
    """K_T(J) or K_Q(J) from a fitted polynomial (Horner); eq. (3)'s coefficients [-]."""
    out = coeffs[0] * J + coeffs[1]
    for c in coeffs[2:]:
        out = out * J + c
    return out


def propeller_torque(beta_Q, KQ, n, rho_w, D):
    """Eq. (3): Q_p = sgn(n) beta_Q K_Q rho_w n^2 D^5 [N m]."""
    return np.sign(n) * beta_Q * KQ * rho_w * n * n * D**5


def propeller_thrust(beta_T, KT, n, rho_w, D):
    """Eq. (3): T_p = sgn(n) beta_T K_T rho_w n^2 D^4 [N]."""
    return np.sign(n) * beta_T * KT * rho_w * n * n * D**4


# --- 3 DOF ship motion (section 2.2) ----------------------------------------------------------

def surge_acceleration(X_H, X_P, X_A, X_W, q, w, m, m11):
    """Eq. (4): (m + m11)(du/dt + q w) = X_H + X_P + X_A + X_W; returns du/dt [m/s^2]."""
    return (X_H + X_P + X_A + X_W) / (m + m11) - q * w


def hull_resistance(u, R_ref, u_ref):
    """X_H: calm-water resistance scaled quadratically from a reference point, -R_ref (u/u_ref)|u/u_ref| [N]."""
    return -R_ref * (u / u_ref) * np.abs(u / u_ref)


def encounter_frequency(omega, k, U, chi):
    """omega_e = omega - k U cos(chi) [rad/s]; chi = pi in head seas, so omega_e > omega."""
    return omega - k * U * np.cos(chi)


def wave_number(omega, g):
    """Deep-water dispersion k = omega^2 / g [rad/m]."""
    return omega**2 / g


def forward_speed_alpha(omega, omega_e):
    """Jensen et al. 2004 forward-speed parameter alpha = omega_e / omega (= 1 - Fn sqrt(kL) cos chi) [-]."""
    return omega_e / omega


def smith_correction(k_e, d):
    """Smith correction kappa = exp(-k_e d) of eq. (7) (Jensen et al. 2004) [-]."""
    return np.exp(-k_e * d)


def sectional_damping(k, B, d, alpha):
    """A of eqs. (5) and (7): ratio of diffracted to incoming wave amplitude,
    A = 2 sin(k B alpha^2 / 2) exp(-k d alpha^2) (Jensen et al. 2004) [-]."""
    return 2.0 * np.sin(0.5 * k * B * alpha**2) * np.exp(-k * d * alpha**2)


def heave_pitch_transfer(k, omega, omega_e, B, d):
    """Eq. (5) in the frequency domain: the steady response of
    2 k d / omega^2 x'' + A^2 / (k B alpha^3 omega) x' + x = forcing at omega_e,
    i.e. 1 / (1 - 2 k d alpha^2 + i A^2 / (k B alpha^2)) [-, complex]."""
    alpha = forward_speed_alpha(omega, omega_e)
    A = sectional_damping(k, B, d, alpha)
    return 1.0 / (1.0 - 2.0 * k * d * alpha**2 + 1j * A**2 / (k * B * alpha**2))


def heave_forcing_amplitude(h_a, k, k_e, B, d, L, alpha):
    """Eq. (7) Z_W^1 amplitude (Jensen et al. 2004 F): heave per unit response,
    h_a kappa f sin(k_e L/2) / (k_e L/2) with f = sqrt((1 - k d)^2 + (A^2/(k B alpha^3))^2) [m]."""
    A = sectional_damping(k, B, d, alpha)
    f = np.sqrt((1.0 - k * d) ** 2 + (A**2 / (k * B * alpha**3)) ** 2)
    x = 0.5 * k_e * L
    return h_a * smith_correction(k_e, d) * f * np.sin(x) / x


def pitch_forcing_amplitude(h_a, k, k_e, B, d, L, alpha):
    """Eq. (7) M_W^1 amplitude (Jensen et al. 2004 G): pitch per unit response,
    h_a kappa f (24 / (k_e^2 L^3)) [sin(k_e L/2) - (k_e L/2) cos(k_e L/2)] [rad].
    In long waves it tends to h_a k_e, the wave slope: the ship contours the wave."""
    A = sectional_damping(k, B, d, alpha)
    f = np.sqrt((1.0 - k * d) ** 2 + (A**2 / (k * B * alpha**3)) ** 2)
    x = 0.5 * k_e * L
    return h_a * smith_correction(k_e, d) * f * 24.0 / (k_e**2 * L**3) * (np.sin(x) - x * np.cos(x))


# --- Sea state interference (section 2.3) ----------------------------------------------------

def wind_force(U_A, rho_a, C_XA, A_X):
    """Eq. (6): X_A = 1/2 rho_a U_A^2 C_XA A_X, head wind so it opposes the motion [N]."""
    return -0.5 * rho_a * U_A * np.abs(U_A) * C_XA * A_X


def first_order_surge_force_amplitude(h_a, k, rho_w, g, d, L, B):
    """Eq. (7) X_W^1 amplitude in head seas (chi = pi), Froude-Krylov force on a box [N].
    The paper prints rho_A and sin^2(chi); we take rho_w and the chi -> pi limit of
    sin(k B sin(chi)/2) / sin(chi) = k B / 2, which gives 2 rho_w g h_a B (1 - e^{-k d}) sin(k L / 2) / k."""
    return 2.0 * rho_w * g * h_a * B * (1.0 - np.exp(-k * d)) * np.sin(0.5 * k * L) / k


def second_order_drift_force(H_s, rho_w, g, B, L, C_XW):
    """Eq. (8): X_W^2 = rho_w g H_1/3^2 (B^2 / L) C_XW, a mean added resistance (negative surge) [N]."""
    return -rho_w * g * H_s**2 * (B**2 / L) * C_XW


def thrust_loss_factor(h_over_R):
    """Eq. (9): beta_T(h/R) = 0 for h/R <= -0.48, 1 - 0.675 (1 - 0.769 h/R)^1.258 between, 1 above 1.3 [-]."""
    x = np.asarray(h_over_R, dtype=float)
    mid = 1.0 - 0.675 * np.maximum(1.0 - 0.769 * np.clip(x, -0.48, 1.3), 0.0) ** 1.258
    return np.where(x <= -0.48, 0.0, np.where(x >= 1.3, 1.0, np.clip(mid, 0.0, 1.0)))


def ventilated_fraction_step(v, h_over_R, h_on, h_off, tau_on, tau_off, dt):
    """Ventilated branch (an extension beyond eq. 9, after Califano & Steen 2011 and Kozlowska et al.
    2020): once the blade tips come within h_on of the surface, air is drawn down and the ventilated
    fraction v [-] grows toward 1 with time constant tau_on; it washes out with tau_off only after
    the propeller is back below h_off (hysteresis); in between it holds. Exact for constant h over dt."""
    grow = h_over_R < h_on
    wash = h_over_R > h_off
    return np.where(grow, 1.0 - (1.0 - v) * np.exp(-dt / tau_on), np.where(wash, v * np.exp(-dt / tau_off), v))


def ventilated_thrust_factor(beta_emergence, v, beta_V):
    """beta_T = beta_E (1 - v (1 - beta_V)): the emergence loss of eq. (9) times the loss of the
    ventilated blade fraction v, whose thrust ratio is beta_V (fully ventilated lift pi/2 alpha vs
    wetted 2 pi alpha near the surface, Minsaas et al. 1983: ~0.25) [-]."""
    return beta_emergence * (1.0 - v * (1.0 - beta_V))


def torque_loss_factor(beta_T, m=0.85):
    """Eq. (10): beta_Q = beta_T^m, m = 0.85 in the paper [-]."""
    return np.power(beta_T, m)


def propeller_inflow(u, w_p, orbital, omega, h_a, k, z_p, chi, omega_e_t_minus_kx):
    """Eq. (11): V_a = u (1 - w_p) + alpha omega h_a e^{-k z_p} cos(chi) cos(omega_e t - k x_p cos chi) [m/s].
    The last argument is the phase omega_e t - k x_p cos(chi), supplied by the sea model."""
    return u * (1.0 - w_p) + orbital * omega * h_a * np.exp(-k * z_p) * np.cos(chi) * np.cos(omega_e_t_minus_kx)


def propeller_submergence(h0, zeta_p, heave, pitch, x_p):
    """Submergence of the shaft axis h(t) = h0 + zeta(x_p, t) - (heave + x_p pitch) [m]:
    static depth, plus the wave elevation at the propeller, minus the propeller's vertical motion
    (heave up positive, pitch bow-up positive, x_p aft negative so bow-up lowers the stern)."""
    return h0 + zeta_p - (heave + x_p * pitch)


# --- Motor current (PMSM under field-oriented control) ----------------------------------------

def pmsm_flux_linkage(P_rated, n_rated_rpm, pole_pairs, I_rated_rms):
    """PM flux linkage psi_f [Wb] that gives rated torque P_rated / omega_rated at the rated phase
    current (amplitude sqrt(2) I_rated_rms) with i_d = 0: Q = 1.5 p psi_f i_q."""
    Q_rated = P_rated / (n_rated_rpm * 2.0 * np.pi / 60.0)
    return Q_rated / (1.5 * pole_pairs * np.sqrt(2.0) * I_rated_rms)


def phase_current_amplitude(Q_m, pole_pairs, psi_f):
    """PMSM with i_d = 0: Q_m = 1.5 p psi_f i_q, so the phase-current amplitude is i_q [A]."""
    return Q_m / (1.5 * pole_pairs * psi_f)


def phase_currents(i_q, theta_e):
    """Balanced three-phase currents i_abc = i_q * (-sin(theta_e - k 2pi/3)), k = 0, 1, 2 [A]:
    the q-axis leads the rotor flux by 90 degrees electrical. Returns shape (..., 3)."""
    shifts = np.array([0.0, -2.0 * np.pi / 3.0, 2.0 * np.pi / 3.0])
    return -np.asarray(i_q)[..., None] * np.sin(np.asarray(theta_e)[..., None] + shifts)
