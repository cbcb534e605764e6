"""The drive's two controllers and their switch (kept apart from the plant, as in Fossen's vehicle
models): elementwise on arrays over conditions, plain arithmetic, so plant_sim/plant.py steps them in
numpy and plant_sim/compiled.py compiles the same functions."""
from __future__ import annotations

import numpy as np


def speed_pi_command(omega_ref, omega, integ, Kp):
    """Normal mode: PI motor-speed control, Q_c = Kp (omega_ref - omega) + integral state [N m]."""
    return Kp * (omega_ref - omega) + integ


def anti_spin_command(P_ref, omega, omega_ref, overspeed_zero, inv_band):
    """Adverse mode: power control Q_c = P_ref / omega (Smogeli 2006: Q_c = P_c / (2 pi |n|)) with a
    speed limiter that ramps the torque to zero between the two levels of `adverse_speed_band`, factor
    ((1 + overspeed_zero) omega_ref - omega) / band clipped to [0, 1], band = (zero - start) omega_ref [N m]."""
    limiter = np.minimum(np.maximum(((1.0 + overspeed_zero) * omega_ref - omega) * inv_band, 0.0), 1.0)
    return P_ref / np.maximum(omega, 0.1 * omega_ref) * limiter


ADVERSE_MODES = ("power", "antispin")


def adverse_speed_band(ctl: dict) -> tuple[float, float]:
    """The adverse controller's speed-limiter levels (start, zero) as fractions of the speed reference:
    the torque is reduced from (1 + start) omega_ref and is zero at (1 + zero) omega_ref [-].
    "power": [control] overspeed_start / overspeed_zero (the shaft may run up to 10-25 % fast);
    "antispin": [control.antispin] speed_start / speed_zero (zero at or below the reference: no race)."""
    mode = ctl.get("adverse", "power")
    if mode == "power":
        start, zero = ctl["overspeed_start"], ctl["overspeed_zero"]
    elif mode == "antispin":
        start, zero = ctl["antispin"]["speed_start"], ctl["antispin"]["speed_zero"]
    else:
        raise ValueError(f"configs/plant.toml [control] adverse must be one of {ADVERSE_MODES}, not {mode!r}")
    if not zero > start:
        raise ValueError(f"adverse mode {mode!r}: the limiter's zero-torque level ({zero}) must lie above its "
                         f"start ({start})")
    return float(start), float(zero)


def blended_command(Qc_normal, Qc_adverse, lam, Q_limit):
    """The applied command: a linear blend lam in [0, 1] from normal to adverse, within the drive's
    torque limit [N m]."""
    return np.minimum(np.maximum(Qc_normal + lam * (Qc_adverse - Qc_normal), -Q_limit), Q_limit)


def pi_integrator_step(integ, error, Q_c, Kp, Ki, dt, Q_limit, tracking):
    """PI integral with anti-windup; where `tracking` (adverse mode fully active, lam = 1) it tracks
    the applied torque, integ = Q_c - Kp e, so the return to normal mode is bumpless [N m]."""
    free = np.minimum(np.maximum(integ + Ki * dt * error, -Q_limit), Q_limit)
    return tracking * (Q_c - Kp * error) + (1.0 - tracking) * free


def power_reference_step(P_ref, P_m, a_pref, hold):
    """The anti-spin power set-point follows the motor power (first order, a_pref = dt / tau) in normal
    mode and is frozen while adverse mode is commanded (hold = 1) [W]."""
    return P_ref + (1.0 - hold) * a_pref * (P_m - P_ref)


def mode_blend_step(lam, target, a_ramp):
    """Controller blend ramps toward the commanded mode (0 normal, 1 adverse) at a_ramp = dt / T_switch."""
    return np.minimum(np.maximum(lam + a_ramp * np.sign(target - lam), 0.0), 1.0)
