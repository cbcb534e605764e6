"""Sea models: a regular wave (paper-faithful) or a JONSWAP irregular sea, in head seas.

Both are a sum of wave components; each component drives heave and pitch through the linear
closed-form response of eqs. (5) and (7), so every wave-driven signal is a pure function of time
(no state) and can be evaluated for any block of samples: the real-time publisher and the batch
generator get identical values. Frame: ship-fixed, origin midship, x forward; waves travel aft.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from plant_sim import physics as ph

HEAD_SEAS = np.pi  # chi, relative wave direction


def jonswap_gamma_dnv(Tp, Hs):
    """DNV-RP-C205 peak enhancement: 5 below Tp/sqrt(Hs) = 3.6, 1 above 5, exp(5.75 - 1.15 Tp/sqrt(Hs)) between."""
    r = Tp / np.sqrt(Hs)
    if r <= 3.6:
        return 5.0
    if r >= 5.0:
        return 1.0
    return float(np.exp(5.75 - 1.15 * r))


def jonswap_spectrum(omega, Hs, Tp, gamma):
    """JONSWAP wave spectrum S(omega) [m^2 s/rad], DNV normalisation A_gamma = 1 - 0.287 ln(gamma),
    sigma = 0.07 below the peak and 0.09 above (Fossen MSS waveSpectrum.m case 7; DNV-RP-C205)."""
    wp = 2.0 * np.pi / Tp
    pm = 5.0 / 16.0 * Hs**2 * wp**4 * omega**-5.0 * np.exp(-1.25 * (omega / wp) ** -4.0)
    sigma = np.where(omega <= wp, 0.07, 0.09)
    peak = gamma ** np.exp(-((omega - wp) ** 2) / (2.0 * sigma**2 * wp**2))
    return (1.0 - 0.287 * np.log(gamma)) * pm * peak


@dataclass
class WaveComponents:
    """Amplitudes a [m], frequencies omega [rad/s] and phases phi [rad] of one sea condition."""
    a: np.ndarray
    omega: np.ndarray
    phi: np.ndarray
    Hs: float


def regular_components(hs, period, height_factor=1.0):
    """One regular wave of the condition's period and height H = height_factor * Hs (configs/plant.toml)."""
    return WaveComponents(np.array([height_factor * hs / 2.0]), np.array([2.0 * np.pi / period]), np.array([0.0]), hs)


def irregular_components(hs, tp, n_components, rng, gamma="dnv"):
    """JONSWAP sea from Hs and the peak period Tp: n components over [0.5, 3] omega_p, one random
    frequency inside each equal bin (so the record does not repeat) and random phases from rng."""
    g_ = jonswap_gamma_dnv(tp, hs) if gamma == "dnv" else float(gamma)
    wp = 2.0 * np.pi / tp
    edges = np.linspace(0.5 * wp, 3.0 * wp, n_components + 1)
    dw = np.diff(edges)
    omega = edges[:-1] + rng.uniform(0.0, 1.0, n_components) * dw
    a = np.sqrt(2.0 * jonswap_spectrum(omega, hs, tp, g_) * dw)
    phi = rng.uniform(0.0, 2.0 * np.pi, n_components)
    return WaveComponents(a, omega, phi, hs)


class SeaResponse:
    """Precomputed per-component responses of one ship to one sea; `at(t)` evaluates the wave-driven
    signals at times t [s] (any shape) by summing components."""

    def __init__(self, comps: WaveComponents, ship: dict, env: dict, U: float):
        g = env["g"]
        L, B, d = ship["L"], ship["B"] * ship["Cb"], ship["d"]  # Jensen's equivalent box: B Cb [est]
        chi = HEAD_SEAS
        w = comps.omega
        k = ph.wave_number(w, g)
        we = ph.encounter_frequency(w, k, U, chi)
        alpha = ph.forward_speed_alpha(w, we)
        ke = np.abs(k * np.cos(chi))
        H = ph.heave_pitch_transfer(k, w, we, B, d)
        F = ph.heave_forcing_amplitude(comps.a, k, ke, B, d, L, alpha)
        G = ph.pitch_forcing_amplitude(comps.a, k, ke, B, d, L, alpha)
        self.heave_c = F * H            # heave = Re sum heave_c e^{i psi}
        self.pitch_c = 1j * G * H       # quasi-static pitch forcing -G sin(psi): the wave slope at midship
        self.x1_amp = ph.first_order_surge_force_amplitude(comps.a, k, env["rho_w"], g, ship["d"], L, ship["B"])
        self.zeta_amp, self.kx_p = comps.a, k * ship["x_p"]
        self.we, self.phi = we, comps.phi
        self.orbital_amp = ship["orbital_factor"] * w * comps.a * np.exp(-k * ship["shaft_depth"]) * np.cos(chi)
        self.drift = ph.second_order_drift_force(comps.Hs, env["rho_w"], g, ship["B"], L, ship["C_XW"])
        self.x_p, self.h0 = ship["x_p"], ship["shaft_depth"]

    def at(self, t):
        """Wave-driven signals at times t: wave elevation at the propeller zeta_p [m], heave [m],
        pitch [rad], heave velocity w [m/s], pitch rate q [rad/s], surge wave force X_W (eqs. 7-8) [N],
        wave part of the propeller inflow (eq. 11) [m/s] and submergence h [m]."""
        psi = self.we * np.asarray(t, dtype=float)[..., None] + self.phi
        c, s_ = np.cos(psi), np.sin(psi)
        cx = np.cos(psi + self.kx_p)

        def re(coef):  # Re sum_j coef_j e^{i psi_j}, summed explicitly (no multi-threaded BLAS for small products)
            return (c * coef.real - s_ * coef.imag).sum(axis=-1)
        heave, pitch = re(self.heave_c), re(self.pitch_c)
        w, q = re(1j * self.we * self.heave_c), re(1j * self.we * self.pitch_c)
        zeta_p = (cx * self.zeta_amp).sum(axis=-1)
        X_W = (s_ * self.x1_amp).sum(axis=-1) + self.drift
        va_wave = (cx * self.orbital_amp).sum(axis=-1)
        h = ph.propeller_submergence(self.h0, zeta_p, heave, pitch, self.x_p)
        return dict(zeta_p=zeta_p, heave=heave, pitch=pitch, w=w, q=q, X_W=X_W, va_wave=va_wave, h=h)
