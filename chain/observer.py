"""The classical physics baseline without ML, after Smogeli (2006): a propeller load-torque observer
from motor torque and shaft speed, the estimated torque-loss factor, thresholds with hysteresis.

The monitor sees only what a drive exposes, so the motor torque is estimated from the phase-current
RMS with the machine model of the plant (PMSM, i_d = 0: Q_m = 1.5 p psi_f i_q, i_q = sqrt(2) I_rms).
"""
from __future__ import annotations

import math

from . import drive
from .debounce import DebouncedSwitch


class LoadTorqueObserver:
    """Is dw^/dt = Q_m - Q_p^ - k_w w + l1 (w - w^);  dQ_p^/dt = -l2 (w - w^), treating the load Q_p as
    slowly varying. The error dynamics Is s^2 + l1 s + l2 are stable for l1, l2 > 0;
    l1 = 2 zeta w0 Is, l2 = w0^2 Is (docs/sources.md). Explicit Euler at the sample rate."""

    def __init__(self, Is: float, k_omega: float, w0: float, zeta: float, dt: float):
        self.Is, self.kw, self.dt = Is, k_omega, dt
        self.l1, self.l2 = 2 * zeta * w0 * Is, w0 * w0 * Is
        self.w_hat = None
        self.Qp_hat = 0.0

    def update(self, Q_m: float, omega: float) -> float:
        if self.w_hat is None:
            self.w_hat, self.Qp_hat = omega, Q_m - self.kw * omega   # start in equilibrium
        e = omega - self.w_hat
        self.w_hat += self.dt * (Q_m - self.Qp_hat - self.kw * omega + self.l1 * e) / self.Is
        self.Qp_hat += self.dt * (-self.l2 * e)
        return self.Qp_hat


class ObserverStrategy:
    """Adverse while the estimated torque-loss factor beta_Q^ = Q_p^ / (K_Q0 rho D^5 n^2) is below
    `on_below`, until it recovers above `off_above`, then the same hold time as the other strategies."""
    name = "observer"

    def __init__(self, ocfg: dict, swcfg: dict, plant: dict, settings):
        dm = drive.drive_constants(plant)                               # the drive model, derived once there
        self.obs = LoadTorqueObserver(dm["Is"], dm["k_omega"], ocfg["w0"], ocfg["zeta"], 1.0 / settings.sample_rate)
        names = list(settings.feature_names)
        self.k_irms, self.k_omega = names.index("i_rms"), names.index("omega")   # smoothed RMS current, shaft speed
        self.k_torque = dm["k_t"]                                       # Q_m = k_torque * I_rms
        self.KQ = dm["kq_coeffs"]
        self.Va = dm["va_nominal"]                                      # nominal inflow: the drive does not know Va
        self.rhoD5 = dm["rho"] * dm["D"] ** 5
        self.D = dm["D"]
        self.on_below, self.off_above = ocfg["on_below"], ocfg["off_above"]
        self.flag = False
        self.beta_hat = 1.0
        self.switch = DebouncedSwitch(0.0, swcfg["hold"])

    def torque_from_current(self, i_rms: float) -> float:
        return self.k_torque * i_rms

    def update(self, t: float, state: int, features) -> str:
        """The classifier's state is not used: the observer sees only current and speed."""
        i_rms, omega = features[self.k_irms], features[self.k_omega]
        Qp = self.obs.update(self.torque_from_current(i_rms), omega)
        n = max(omega / (2 * math.pi), 1e-3)
        KQ0 = float(drive.open_water_coefficient(self.KQ, self.Va / (n * self.D)))
        self.beta_hat = Qp / (KQ0 * self.rhoD5 * n * n)
        if self.flag and self.beta_hat > self.off_above:
            self.flag = False
        elif not self.flag and self.beta_hat < self.on_below:
            self.flag = True
        return self.switch.update(t, self.flag)
