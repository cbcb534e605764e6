"""The drive's data sheet: the constants a drive and the ship's documents give, derived once.

The plant (plant_sim) and the chain's features and observer read the same few constants of the motor,
shaft and propeller. Each derived constant is one small function here, and `drive_constants` the one
place they are gathered, so no side re-derives them and the chain does not import the simulator to
know its drive.

Every value is derived deterministically (issue 17): the same bits on every CPU. IEEE-754 basic
operations (+ - * / sqrt) are correctly rounded everywhere; the one least-squares fit is solved in
exact rational arithmetic instead of LAPACK, whose last bits depend on the machine's BLAS kernels.
Only `math.exp` (orbital_inflow_per_metre) is left to the C library, which may differ by an ulp
between libm versions: the model manifest check compares derived floats with a relative tolerance
(chain/pipeline_settings.py SETTING_RULES), so that ulp is never a refusal.
"""
from __future__ import annotations

import math
from fractions import Fraction

from ..core.constants import KN


def fit_open_water(J_table, K_table, degree: int = 3) -> tuple[float, ...]:
    """Least-squares polynomial K(J) [-] of an open-water table (B-series, configs/plant.toml
    [propeller]), highest power first (as numpy.polyfit): the coefficients c minimise
    sum_i (sum_j c_j J_i^(d-j) - K_i)^2. Solved exactly: the normal equations (A^T A) c = A^T K in
    Fractions of the tables' exact binary values, by Gauss-Jordan elimination, each coefficient
    rounded once to the nearest double. Same bits on every machine; agrees with numpy.polyfit to
    ~1e-15 (tests/test_physics.py)."""
    J = [Fraction(float(x)) for x in J_table]
    K = [Fraction(float(x)) for x in K_table]
    if len(J) != len(K) or len(J) <= degree:
        raise ValueError(f"open-water table: {len(J)} advance ratios and {len(K)} values; a degree-{degree} "
                         f"fit needs more than {degree} points of each (configs/plant.toml [propeller])")
    n = degree + 1
    powers = [[x ** (degree - j) for j in range(n)] for x in J]          # Vandermonde rows, highest power first
    M = [[sum(r[a] * r[b] for r in powers) for b in range(n)] + [sum(r[a] * k for r, k in zip(powers, K))]
         for a in range(n)]
    for col in range(n):
        pivot = next((r for r in range(col, n) if M[r][col] != 0), None)
        if pivot is None:
            raise ValueError("open-water table: the advance ratios do not determine the fit (repeated J values?)")
        M[col], M[pivot] = M[pivot], M[col]
        p = M[col][col]
        M[col] = [v / p for v in M[col]]
        for r in range(n):
            if r != col and M[r][col] != 0:
                f = M[r][col]
                M[r] = [v - f * w for v, w in zip(M[r], M[col])]
    return tuple(float(M[r][n]) for r in range(n))


def open_water_coefficient(coeffs, J):
    """K_T(J) or K_Q(J) from a fitted polynomial (Horner); eq. (3)'s coefficients [-]. Works on floats
    and numpy arrays alike."""
    out = coeffs[0] * J + coeffs[1]
    for c in coeffs[2:]:
        out = out * J + c
    return out


def pmsm_flux_linkage(P_rated, n_rated_rpm, pole_pairs, I_rated_rms) -> float:
    """PM flux linkage psi_f [Wb] that gives rated torque P_rated / omega_rated at the rated phase
    current (amplitude sqrt(2) I_rated_rms) with i_d = 0: Q = 1.5 p psi_f i_q."""
    Q_rated = P_rated / (n_rated_rpm * 2.0 * math.pi / 60.0)
    return Q_rated / (1.5 * pole_pairs * math.sqrt(2.0) * I_rated_rms)


def torque_per_rms_ampere(motor: dict) -> float:
    """k_t [N m / A]: a PMSM with i_d = 0 gives Q_m = 1.5 p psi_f i_q with i_q = sqrt(2) I_rms, so
    Q_m = k_t I_rms. From configs/plant.toml [motor]."""
    psi_f = pmsm_flux_linkage(motor["P_rated"], motor["n_rated_rpm"], motor["pole_pairs"], motor["I_rated_rms"])
    return 1.5 * motor["pole_pairs"] * psi_f * math.sqrt(2.0)


def nominal_inflow(ship: dict) -> float:
    """Calm-water propeller inflow V_a = U (1 - w) [m/s] at the service speed (configs/plant.toml
    [ship] speed_kn, wake_fraction): the drive does not know the wave inflow."""
    return ship["speed_kn"] * KN * (1.0 - ship["wake_fraction"])


def orbital_inflow_per_metre(period: float, depth: float, g: float) -> float:
    """Horizontal orbital velocity at depth per metre of wave elevation, omega e^{-k h} [1/s], for a
    deep-water wave of the given period [s] (k = omega^2 / g): Airy theory."""
    w = 2.0 * math.pi / period
    return w * math.exp(-(w * w / g) * depth)


def drive_constants(plant: dict) -> dict:
    """The drive's and ship's constants from configs/plant.toml alone (here the plant's own file, as a
    drive's data sheet would give them): motor torque per RMS ampere k_t, shaft inertia Is and friction
    k_omega, water density rho, diameter D and radius R, the open-water K_Q fit, the calm-water inflow
    va_nominal, shaft depth h0. Every reader of the drive (the observer, `drive_model`) takes them here."""
    sh, pr, sp, env = plant["shaft"], plant["propeller"], plant["ship"], plant["environment"]
    return {"k_t": float(torque_per_rms_ampere(plant["motor"])), "Is": float(sh["Is"]),
            "k_omega": float(sh["k_omega"]), "rho": float(env["rho_w"]), "D": float(pr["D"]),
            "kq_coeffs": list(fit_open_water(pr["J_table"], pr["KQ_table"])),
            "va_nominal": float(nominal_inflow(sp)), "h0": float(sp["shaft_depth"]), "R": float(pr["D"]) / 2.0}


def drive_model(plant: dict, torque_loss: dict) -> dict:
    """The drive's and ship's constants the monitor may know (chain/features.py TorqueLoss, stored in a
    model's manifest): `drive_constants`, with the advance-ratio range and the orbital inflow per metre
    of configs/pipeline.toml [torque_loss]."""
    c = drive_constants(plant)
    return {**c, "J_lo": float(torque_loss["J_range"][0]), "J_hi": float(torque_loss["J_range"][1]),
            "orbital_per_m": float(orbital_inflow_per_metre(float(torque_loss["orbital_period"]), c["h0"],
                                                            plant["environment"]["g"]))}


# which of drive_model's values are computed (a relative tolerance when a manifest is checked) and which
# are copied from the configs (compared exactly): chain/pipeline_settings.py SETTING_RULES reads this
DERIVED = ("k_t", "kq_coeffs", "va_nominal", "orbital_per_m", "R")
