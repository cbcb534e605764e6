"""Sea models: a regular wave (paper-faithful) or a JONSWAP irregular sea, in head seas.

Both are a sum of wave components; each component drives heave and pitch through the linear
closed-form response of eqs. (5) and (7), so every wave-driven signal is a pure function of time
(no state) and can be evaluated for any block of samples: the real-time publisher and the batch
generator get identical values. Frame: ship-fixed, origin midship, x forward; waves travel aft.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import physics as ph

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


def panel_table(hull: str = "hull", name: str = "hydro_panel.json") -> dict:
    """The committed panel-method table (plant_sim/hydro.py wrote it) for one hull, as arrays:
    omega [rad/s], heave [m/m] and pitch [rad/m] complex RAOs relative to the elevation at midship
    (convention Re(c e^{+i omega_e t}), pitch bow-up), orbital_ratio complex (None for the box)."""
    import json
    from ..core import config
    doc = json.loads(config.config_path(name).read_text())
    if hull not in doc["hulls"]:
        raise KeyError(f"hull {hull!r} not in configs/{name} (has {', '.join(doc['hulls'])})")
    rows = doc["hulls"][hull]["rows"]
    col = lambda k: np.array([r[k] for r in rows], dtype=float)  # noqa: E731
    orb = None
    if rows[0].get("orbital_ratio_re") is not None:
        orb = col("orbital_ratio_re") + 1j * col("orbital_ratio_im")
    return dict(omega=col("omega"), heave=col("heave_re") + 1j * col("heave_im"),
                pitch=col("pitch_re") + 1j * col("pitch_im"), orbital_ratio=orb, command=doc["command"])


def _interp_complex(x, xp, fp):
    return np.interp(x, xp, fp.real) + 1j * np.interp(x, xp, fp.imag)


class SeaResponse:
    """Precomputed per-component responses of one ship to one sea; `at(t)` evaluates the wave-driven
    signals at times t [s] (any shape) by summing components.

    hydrodynamics: "jensen" (default), the closed form of eqs. (5) and (7) with the excitation's phase
    (Jensen et al. 2004; the faithful reproduction of the paper), or "panel", the capytaine table of
    configs/hydro_panel.json for the hull `panel_hull` (plant_sim/hydro.py), with the closed form above
    the table's highest frequency (where both give responses below 2 % of the wave)."""

    def __init__(self, comps: WaveComponents, ship: dict, env: dict, U: float, hydrodynamics: str = "jensen",
                 panel_hull: str = "hull"):
        g = env["g"]
        # Jensen's equivalent box: breadth B Cb keeps the displacement of a box of length L and draught d
        # (Jensen et al. 2004; DTU's NetSSE implements it the same way: "correction of the breadth for
        # the shape effect of the hull geometry")
        L, B, d = ship["L"], ship["B"] * ship["Cb"], ship["d"]
        chi = HEAD_SEAS
        w = comps.omega
        k = ph.wave_number(w, g)
        we = ph.encounter_frequency(w, k, U, chi)
        alpha = ph.forward_speed_alpha(w, we)
        ke = np.abs(k * np.cos(chi))
        H = ph.heave_pitch_transfer(k, w, we, B, d)
        self.heave_c = ph.heave_excitation(comps.a, k, ke, B, d, L, alpha) * H   # heave = Re sum heave_c e^{i psi}
        self.pitch_c = ph.pitch_excitation(comps.a, k, ke, B, d, L, alpha) * H   # pitch, bow-up positive
        orbital = ph.wave_inflow_amplitude(ship["orbital_factor"], w, comps.a, k, ship["shaft_depth"], chi) + 0j
        if hydrodynamics == "panel":
            tab = panel_table(panel_hull)
            inside = w <= tab["omega"][-1]
            self.heave_c = np.where(inside, comps.a * _interp_complex(w, tab["omega"], tab["heave"]), self.heave_c)
            self.pitch_c = np.where(inside, comps.a * _interp_complex(w, tab["omega"], tab["pitch"]), self.pitch_c)
            if tab["orbital_ratio"] is not None:   # the hull's own effect on the inflow replaces orbital_factor
                raw = ph.wave_inflow_amplitude(1.0, w, comps.a, k, ship["shaft_depth"], chi)
                orbital = np.where(inside, raw * _interp_complex(w, tab["omega"], tab["orbital_ratio"]), orbital)
        elif hydrodynamics != "jensen":
            raise ValueError(f"[sea] hydrodynamics must be 'jensen' or 'panel', not {hydrodynamics!r}")
        # First-order surge force (eq. 7) on a box of the ship's full breadth B, as the paper's hexahedron
        # (configs/plant.toml [ship] surge_breadth explains the choice against B Cb)
        self.x1_amp = ph.first_order_surge_force_amplitude(comps.a, k, env["rho_w"], g, ship["d"], L,
                                                           ship["B"] * ship.get("surge_breadth_factor", 1.0))
        self.zeta_amp, self.kx_p = comps.a, k * ship["x_p"]
        self.we, self.phi = we, comps.phi
        self.orbital_c = orbital
        self.drift = ph.second_order_drift_force(comps.Hs, env["rho_w"], g, ship["B"], L, ship["C_XW"])
        self.x_p, self.h0 = ship["x_p"], ship["shaft_depth"]
        self.stern_c = self.heave_c + self.x_p * self.pitch_c   # vertical motion at the propeller, z up

    def at(self, t):
        """Wave-driven signals at times t: wave elevation at the propeller zeta_p [m], heave [m],
        pitch [rad, bow-up], heave velocity w [m/s], pitch rate q [rad/s], surge wave force X_W
        (eqs. 7-8) [N], wave part of the propeller inflow (eq. 11) [m/s], submergence h [m], and the
        stern's vertical motion z_stern [m] and acceleration acc_z_stern [m/s^2] at the propeller's
        longitudinal position (z up)."""
        psi = self.we * np.asarray(t, dtype=float)[..., None] + self.phi
        c, s_ = np.cos(psi), np.sin(psi)
        cx, sx = np.cos(psi + self.kx_p), np.sin(psi + self.kx_p)

        def re(coef):  # Re sum_j coef_j e^{i psi_j}, summed explicitly (no multi-threaded BLAS for small products)
            return (c * coef.real - s_ * coef.imag).sum(axis=-1)
        heave, pitch = re(self.heave_c), re(self.pitch_c)
        w, q = re(1j * self.we * self.heave_c), re(1j * self.we * self.pitch_c)
        z_stern = re(self.stern_c)
        acc_z_stern = re(-self.we**2 * self.stern_c)
        zeta_p = (cx * self.zeta_amp).sum(axis=-1)
        X_W = (s_ * self.x1_amp).sum(axis=-1) + self.drift
        va_wave = (cx * self.orbital_c.real - sx * self.orbital_c.imag).sum(axis=-1)
        h = ph.propeller_submergence(self.h0, zeta_p, heave, pitch, self.x_p)
        return dict(zeta_p=zeta_p, heave=heave, pitch=pitch, w=w, q=q, X_W=X_W, va_wave=va_wave, h=h,
                    z_stern=z_stern, acc_z_stern=acc_z_stern)
