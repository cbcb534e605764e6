"""The paper's ship dynamics/control model (section 2), one physical effect per function.

Equation numbers refer to the paper (../shared/seed/000_da8a427b7bd08f8f.txt). SI units throughout:
torque N m, force N, angular speed rad/s, shaft speed n in rev/s, lengths m, time s.
Every function works elementwise on floats or numpy arrays, so the batch generator can step many
sea conditions at once and the real-time publisher one.
"""
from __future__ import annotations

import numpy as np

# the drive's data-sheet constants, derived once for the plant and the monitor alike (issue 17: the same
# bits on every machine)
from ..chain.drive import fit_open_water, open_water_coefficient, pmsm_flux_linkage  # noqa: F401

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


def strip_excitation_factor(k, B, d, alpha):
    """Complex sectional wave excitation per unit wave amplitude, relative to the wave elevation at
    the section, of the heave equation (5) normalised by the restoring force rho g B (Jensen et al.
    2004, their f with its phase kept) [-, complex]:

        (1 - k d) + i A^2 / (k B alpha^3)

    Derivation (strip theory, relative-motion form of Jensen et al. 2004; box section of breadth B and
    draught d, deep water): the sectional force is c33 zeta* + a33 (d^2/dt^2) zeta* + b33 (d/dt) zeta*,
    with zeta* = kappa zeta the Smith-reduced elevation, c33 = rho g B, a33 = rho B d, and b33 =
    rho g^2 A^2 / omega_e^3 (the damping that gives eq. (5)'s A^2 / (k B alpha^3 omega) once divided by
    rho g B). The water's vertical acceleration and velocity are those of the incident wave at its own
    frequency omega: -omega^2 zeta and i omega zeta. Divided by rho g B this gives (1 - omega^2 d / g)
    + i omega b33 / (rho g B) = (1 - k d) + i A^2 / (k B alpha^3). Jensen et al. print only its modulus
    f = sqrt((1 - k d)^2 + (A^2/(k B alpha^3))^2); the phase is a lead of atan(D / (1 - k d)) over the
    elevation (19-28 degrees for this ship at T = 9-15 s), because the damping part follows the water's
    vertical velocity, which leads the elevation by 90 degrees.
    Convention: complex amplitudes c mean Re(c e^{+i omega_e t}), the elevation being Re(a e^{i psi})."""
    A = sectional_damping(k, B, d, alpha)
    return (1.0 - k * d) + 1j * A**2 / (k * B * alpha**3)


def heave_excitation(h_a, k, k_e, B, d, L, alpha):
    """Eq. (7) Z_W^1 with its phase: the heave forcing per unit response of eq. (5) for a wave of
    amplitude h_a whose elevation at midship is Re(h_a e^{i psi}) [m, complex]:
    h_a kappa [(1 - k d) + i A^2/(k B alpha^3)] sin(k_e L/2) / (k_e L/2). Its modulus is Jensen et
    al.'s (2004) closed-form F times h_a (tests/test_physics.py)."""
    x = 0.5 * k_e * L
    return h_a * smith_correction(k_e, d) * strip_excitation_factor(k, B, d, alpha) * np.sin(x) / x


def pitch_excitation(h_a, k, k_e, B, d, L, alpha):
    """Eq. (7) M_W^1 with its phase: the pitch forcing per unit response of eq. (5) [rad, complex],
    i h_a kappa [(1 - k d) + i A^2/(k B alpha^3)] (24 / (k_e^2 L^3)) [sin(k_e L/2) - (k_e L/2) cos(k_e L/2)].
    The factor i is the longitudinal moment arm: integral of x e^{i k_e x} over the length. Its modulus
    is Jensen et al.'s G times h_a. In long waves it tends to i k_e h_a kappa f, the wave slope at midship
    (pitch bow-up positive, x forward, waves travelling aft: the ship contours the wave)."""
    x = 0.5 * k_e * L
    return (1j * h_a * smith_correction(k_e, d) * strip_excitation_factor(k, B, d, alpha) * 24.0 / (k_e**2 * L**3)
            * (np.sin(x) - x * np.cos(x)))


def heave_forcing_amplitude(h_a, k, k_e, B, d, L, alpha):
    """|Z_W^1| of eq. (7), Jensen et al.'s (2004) closed form h_a F: the modulus of heave_excitation [m]."""
    return np.abs(heave_excitation(h_a, k, k_e, B, d, L, alpha))


def pitch_forcing_amplitude(h_a, k, k_e, B, d, L, alpha):
    """|M_W^1| of eq. (7), Jensen et al.'s (2004) closed form h_a G: the modulus of pitch_excitation [rad]."""
    return np.abs(pitch_excitation(h_a, k, k_e, B, d, L, alpha))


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


def actuator_disk_suction_head(T, Va, rho, g, A_disk):
    """Pressure drop just ahead of the propeller disc as a head of water [m], from actuator-disc
    momentum theory (e.g. Carlton, Marine Propellers and Propulsion, ch. 8): the thrust
    T = 2 rho A (V_a + u_a) u_a gives the induced axial velocity at the disc
    u_a = (s - V_a) / 2 with s = sqrt(V_a^2 + 2 T / (rho A)), and Bernoulli from far upstream to the
    disc gives Delta p / (rho g) = ((V_a + u_a)^2 - V_a^2) / (2 g) = (T / (rho A) + V_a (s - V_a)) / (4 g);
    at bollard pull (V_a = 0) a quarter of the disc loading T / A, at high V_a a half.
    Heavier loading (more thrust per disc area, lower J) means more suction. T < 0 counts as 0."""
    q = np.maximum(T, 0.0) / (rho * A_disk)
    return (q + Va * (np.sqrt(Va * Va + 2.0 * q) - Va)) / (4.0 * g)


def inception_submergence(suction_head, R, c_suction):
    """Ventilation inception submergence ratio h_on/R [-] (extension beyond eq. 9): air is drawn down
    once the free surface, lowered above the disc by c_suction times the propeller's suction head
    (actuator_disk_suction_head), reaches the blade tips, h - R < c_suction Delta p / (rho g), so
    h_on / R = 1 + c_suction (Delta p / (rho g)) / R. Inception deeper under heavier loading is the
    trend Califano & Steen (2011) and Kozlowska, Steen & Koushan (2009) report. The head over R scales
    as f(J) n^2 D / g, so a model at Froude-scaled rpm gives the same h_on/R; this slow propeller
    (n^2 D/g ~ 0.5) ventilates closer to the surface than model tests run at n^2 D/g ~ 2-10. The
    relation is ours [calc]; c_suction is the share of the disc's pressure drop felt at the surface (plant.toml)."""
    return 1.0 + c_suction * suction_head / R


def ventilated_thrust_ratio(KT, h_s, Va, n, D, EAR, kt_per_cl, g=9.81):
    """Thrust ratio beta_V [-] of a fully ventilated blade against the wetted one, Minsaas, Thon &
    Kauczynski (1983): a ventilated section's lift is C_LV = (pi/2) alpha + 2 g h_s / V^2 against the
    wetted C_L = 2 pi alpha, so beta_V = min(1, 1/4 + (2 g h_s / V^2) / C_L). Evaluated at the 0.7R
    section: wetted C_L = K_T(J) / (kt_per_cl EAR), section speed V^2 = V_a^2 + (0.7 pi n D)^2, and
    h_s its depth (section_depth: the mean depth over the upper half of its circle, where the
    ventilated blades are; below its cap beta_V is linear in h_s, so the mean depth gives the mean ratio). 2 g h_s / V^2 is the cavitation number of a cavity at atmospheric
    pressure: a deeper ventilated section keeps more of its lift. n in rev/s, lengths m."""
    V2 = Va * Va + (0.7 * np.pi * D) ** 2 * (n * n)
    return np.minimum(0.25 + (2.0 * g * kt_per_cl * EAR) * h_s / (V2 * np.maximum(KT, 1e-3)), 1.0)


def section_depth(h, R):
    """Mean depth of the 0.7R blade section over the upper half of its circle, max(h - (2/pi) 0.7 R, 0)
    [m] (shaft-axis submergence h; the mean of cos over the upper half-turn is 2/pi)."""
    return np.maximum(h - (2.0 / np.pi) * 0.7 * R, 0.0)


def revolution_rate(n, revolutions, dt):
    """dt / tau for a time constant of `revolutions` shaft revolutions, tau = revolutions / |n| with
    n in rev/s [-]: ventilation develops and washes out over a number of revolutions (Froude- and
    scale-invariant) rather than over a fixed time. dt / tau ~ 3e-4 at 1 kHz, so the explicit step of
    ventilated_fraction_step differs from the exact exponential by < 1e-7 per step."""
    return np.abs(n) * (dt / revolutions)


def ventilated_fraction_step(v, h_over_R, h_on, h_off, rate_on, rate_off):
    """Ventilated branch (an extension beyond eq. 9, after Califano & Steen 2011 and Kozlowska et al.
    2020): while the propeller is shallower than the inception submergence h_on [h/R], air is drawn
    down and the ventilated fraction v [-] grows toward 1, dv = (1 - v) dt / tau_on; it washes out,
    dv = -v dt / tau_off, only once the propeller is back below h_off > h_on (hysteresis); in between
    it holds. rate = dt / tau (revolution_rate); explicit Euler, plain elementwise arithmetic."""
    return v + (h_over_R < h_on) * ((1.0 - v) * rate_on) - (h_over_R > h_off) * (v * rate_off)


def ventilated_thrust_factor(beta_emergence, v, beta_V):
    """beta_T = beta_E (1 - v (1 - beta_V)): the emergence loss of eq. (9) times the loss of the
    ventilated blade fraction v, whose thrust ratio is beta_V (ventilated_thrust_ratio) [-].
    Never above eq. (9)'s value at the same h/R, since 0 <= v <= 1 and beta_V <= 1."""
    return beta_emergence * (1.0 - v * (1.0 - beta_V))


def torque_loss_factor(beta_T, m=0.85):
    """Eq. (10): beta_Q = beta_T^m, m = 0.85 in the paper [-]."""
    return np.power(beta_T, m)


def wave_inflow_amplitude(orbital_factor, omega, h_a, k, z_p, chi):
    """Amplitude of the wave part of eq. (11) [m/s], the coefficient of cos(phase of the wave
    elevation at the propeller): -orbital_factor omega h_a e^{-k z_p} cos(chi), positive in head seas.

    Sign, from linear (Airy) deep-water wave theory: for zeta = a cos(k s - omega t), s along the
    direction of propagation, the horizontal orbital velocity at depth z is omega a e^{-k z}
    cos(k s - omega t) along the direction of propagation, in phase with the elevation: under a crest
    the water moves with the wave, under a trough against it. Ship frame x forward; a wave at relative
    direction chi (pi in head seas) propagates along cos(chi) in x, so the water's x velocity is
    omega a e^{-k z} cos(chi) cos(phase). The inflow V_a is the water's speed toward the propeller
    from ahead, the ship's advance minus the water's x velocity:
        V_a = u (1 - w_p) - orbital_factor omega a e^{-k z_p} cos(chi) cos(phase).
    In head seas (cos chi = -1) the water under a crest moves aft, toward the propeller: the inflow is
    highest under a crest and lowest under a trough, where the propeller comes up, so it is most
    heavily loaded (lowest J) nearest the surface. The paper prints eq. (11) with + before cos(chi),
    which with its chi = pi gives the opposite phase."""
    return -orbital_factor * omega * h_a * np.exp(-k * z_p) * np.cos(chi)


def propeller_inflow(u, w_p, va_wave):
    """Eq. (11): V_a = u (1 - w_p) + the wave part [m/s]; the wave part is the sum over components of
    wave_inflow_amplitude times the cosine of the elevation's phase at the propeller (propvent.plant_sim.sea)."""
    return u * (1.0 - w_p) + va_wave


def propeller_submergence(h0, zeta_p, heave, pitch, x_p):
    """Submergence of the shaft axis h(t) = h0 + zeta(x_p, t) - (heave + x_p pitch) [m]:
    static depth, plus the wave elevation at the propeller, minus the propeller's vertical motion
    (heave up positive, pitch bow-up positive, x_p aft negative so bow-up lowers the stern)."""
    return h0 + zeta_p - (heave + x_p * pitch)


# --- Motor current (PMSM under field-oriented control) ----------------------------------------

def phase_current_amplitude(Q_m, pole_pairs, psi_f):
    """PMSM with i_d = 0: Q_m = 1.5 p psi_f i_q, so the phase-current amplitude is i_q [A]."""
    return Q_m / (1.5 * pole_pairs * psi_f)


def phase_currents(i_q, theta_e):
    """Balanced three-phase currents i_abc = i_q * (-sin(theta_e - k 2pi/3)), k = 0, 1, 2 [A]:
    the q-axis leads the rotor flux by 90 degrees electrical. Returns shape (..., 3)."""
    shifts = np.array([0.0, -2.0 * np.pi / 3.0, 2.0 * np.pi / 3.0])
    return -np.asarray(i_q)[..., None] * np.sin(np.asarray(theta_e)[..., None] + shifts)
