"""The sea-keeping numbers behind docs/results.md (issue 8): relative motion at the propeller per unit
wave amplitude (closed form with and without the excitation's phase, panel method on Jensen's box and on
the ship-shaped hull), and the minimum submergence h/R per Table 1 condition, closed form vs panel.

    python -m propvent.plant_sim.motion_check [--duration-regular 120] [--duration-irregular 600] [--seed 0]

Only the exogenous (wave-driven) signals: no shaft dynamics, so the minimum h/R is what the sea does to
the propeller, before ventilation or control. Sign conventions: z up, pitch bow-up positive, x_p < 0 aft
of midships; h = h0 + zeta_p - (heave + x_p pitch) (plant_sim/physics.py propeller_submergence)."""
from __future__ import annotations

import argparse
import copy

import numpy as np

from ..core import conditions, config
from . import physics as ph
from .plant import Plant
from .sea import SeaResponse, regular_components

PERIODS = (9.0, 11.0, 13.0, 15.0)
HYDRO = (("jensen", "hull"), ("panel", "box"), ("panel", "hull"))   # (hydrodynamics, panel hull)


def relative_motion(T: float, params: dict | None = None, phase: bool = True, hydro: str = "jensen",
                    hull: str = "hull") -> float:
    """|zeta(x_p) - (heave + x_p pitch)| per unit wave amplitude [m/m] in a regular head wave of period T [s].
    phase=False: the excitation's modulus with zero phase (the code before issue 8)."""
    P = params or config.plant_params()
    ship, env = P["ship"], P["environment"]
    U = ship["speed_kn"] * 0.514444
    comps = regular_components(2.0, T)          # Hs 2 m: amplitude 1 m
    sea = SeaResponse(comps, ship, env, U, hydro, hull)
    k = comps.omega**2 / env["g"]
    stern = sea.heave_c + ship["x_p"] * sea.pitch_c
    if not phase:
        fac = ph.strip_excitation_factor(k, ship["B"] * ship["Cb"], ship["d"], sea.we / comps.omega)
        stern = stern / (fac / np.abs(fac))
    return float(np.abs(np.exp(1j * k * ship["x_p"]) - stern)[0])


def min_submergence(sea: str, duration: float, seed: int = 0, hydro: str = "jensen", step: float = 0.01) -> np.ndarray:
    """Minimum h/R [-] per Table 1 condition over `duration` s of the wave-driven signals (grid `step` s)."""
    P = copy.deepcopy(config.plant_params())
    P["sea"]["hydrodynamics"] = hydro
    plant = Plant(P, conditions.table(), sea=sea, seed=seed)
    R = P["propeller"]["D"] / 2
    t = np.arange(0.0, duration, step)
    out = []
    for s in plant.seas:
        h = np.concatenate([s.at(t[i:i + 20000])["h"] for i in range(0, t.size, 20000)])
        out.append(h.min() / R)
    return np.array(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m propvent.plant_sim.motion_check", description=__doc__.split("\n")[0])
    ap.add_argument("--duration-regular", type=float, default=120.0, help="s of regular sea per condition")
    ap.add_argument("--duration-irregular", type=float, default=600.0, help="s of irregular sea per condition")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    print("Relative motion at the propeller per unit wave amplitude [m/m], regular head waves\n")
    print("| T s | phase dropped (before) | Jensen, phase kept (default) | panel, Jensen's box | panel, ship-shaped hull |")
    print("|---|---|---|---|---|")
    for T in PERIODS:
        vals = [relative_motion(T, phase=False)] + [relative_motion(T, hydro=h, hull=b) for h, b in HYDRO]
        print(f"| {T:g} | " + " | ".join(f"{v:.2f}" for v in vals) + " |")
    print(f"\nMinimum h/R per condition, wave-driven signals only, seed {a.seed} "
          f"(regular {a.duration_regular:g} s, irregular {a.duration_irregular:g} s)\n")
    cols = {(sea, hy): min_submergence(sea, a.duration_regular if sea == "regular" else a.duration_irregular,
                                       a.seed, hy)
            for sea in ("regular", "irregular") for hy in ("jensen", "panel")}
    print("| no | T s | Hs m | regular jensen | regular panel | irregular jensen | irregular panel |")
    print("|---|---|---|---|---|---|---|")
    for i, c in enumerate(conditions.table()):
        print(f"| {c.no} | {c.period:g} | {c.hs:g} | " + " | ".join(f"{cols[k][i]:.2f}" for k in cols) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
