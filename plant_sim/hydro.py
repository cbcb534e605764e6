"""Panel-method check of the heave/pitch model: `python -m propvent.plant_sim.hydro` (needs the optional extra
`pip install -e '.[hydro]'`, capytaine 3.0).

It solves the linear radiation and diffraction problems with capytaine (a 3-D boundary element
method on the Green function of the free surface; Ancellin & Dias 2019, JOSS 4(36):1341) for two
documented hulls, at the encounter frequencies of 6 kn in head seas, and writes the complex heave
and pitch responses per unit wave amplitude into `configs/hydro_panel.json` with the command that
produced it. `[sea] hydrodynamics = "panel"` in configs/plant.toml makes propvent.plant_sim.sea use that
table (for the hull named by `[sea] panel_hull`) instead of the closed form of Jensen et al. (2004);
the plant then needs only the committed table, not capytaine.

Hulls (both L 235 m, draught 7.9 m, the ship of configs/plant.toml):
- "box": Jensen's equivalent box, breadth B Cb = 21.35 m, homogeneously loaded (centre of mass at
  half draught, pitch radius of gyration L / sqrt(12)): the same body the closed form describes, so
  the comparison tests the closed form's hydrodynamics, not the hull shape.
- "hull": a ship-shaped hull of breadth 31.4 m: superellipse sections, exponent 6 (U, midship
  coefficient 0.96) in a 55 m parallel middle body falling to 1.5 (V) at the ends, parabolic
  waterlines over the fore and aft 90 m (waterplane coefficient 0.745), and a buttock that rises over the aft 40 m to 0.5 m draught at the stern, so the pods hang
  below a shallow aft body as on a pod-driven cruise ship (0.84 m draught above the propeller at
  x = -112 m); block coefficient 0.679 (printed by the script). Centre of mass above the centre of
  buoyancy, KG 14 m [est: cruise ships 13-16 m], pitch radius of gyration 0.25 L [est: 0.24-0.26 L
  is the usual range for ships, e.g. Journee & Massie, Offshore Hydromechanics 2001].

Forward speed: capytaine's `forward_speed` option, the encounter-frequency (low-speed) approximation:
the zero-speed free-surface Green function at the encounter frequency omega_e = omega + k U, plus the
U d/dx terms in the body boundary condition (m-terms for rigid-body radiation) and in the pressure.
It neglects the steady wave field and the speed terms in the free-surface condition, which is valid
for tau = U omega_e / g < 1/4 and small Froude numbers; here Fn = 0.064 and tau = 0.03-0.15, so the
approximation is well inside its range. Strip theory (Jensen's closed form) makes the same kind of
approximation.

Per frequency the script also evaluates the fluid's horizontal velocity (incident + diffracted +
radiated by the computed motions) at the propeller centre (x_p, +-7 m, -shaft_depth) against the
incident wave's alone: its complex ratio is the hull's effect on the orbital inflow of eq. (11),
written as `orbital_ratio` (read by the "panel" path; the "jensen" path uses [ship] orbital_factor).

Conventions of the table: complex amplitudes c mean Re(c e^{+i omega_e t}) (capytaine uses
e^{-i omega t}; its values are conjugated here), relative to the incident wave elevation at midship
x = 0; heave z up [m/m], pitch bow-up positive [rad/m] (capytaine's pitch is bow-down positive), so
the vertical motion at x is heave + x pitch, x forward from midship.
"""
from __future__ import annotations

import argparse
import json
import shlex
import sys
import time

import numpy as np

TABLE = "hydro_panel.json"


def hull_surface(kind: str, L: float, B: float, d: float, Cb: float, nx: int, ng: int):
    """Vertices (nx+1, ng+1, 3) of the starboard half of the wetted hull surface (y >= 0), from the
    waterline (g = 0) down the girth to the keel (g = ng); x forward from midship, z up."""
    x = np.linspace(-L / 2, L / 2, nx + 1)
    t = np.linspace(0.0, np.pi / 2, ng + 1)
    if kind == "box":
        # rectangular section: the side from the waterline to the bilge, then the bottom to the keel
        n_side = ng // 2
        s = np.concatenate([np.linspace(0, 1, n_side + 1)[:-1], np.linspace(1, 2, ng - n_side + 1)])
        half = B * Cb / 2
        y = np.where(s <= 1, half, half * (2 - s))[None, :] * np.ones((nx + 1, 1))
        z = np.where(s <= 1, -d * s, -d)[None, :] * np.ones((nx + 1, 1))
        return np.stack([np.repeat(x[:, None], ng + 1, 1), y, z], axis=-1)
    L_e, L_r, L_cut, d_t, p_mid, p_end = 90.0, 90.0, 40.0, 0.5, 6.0, 1.5
    x_f, x_a, x_c = L / 2 - L_e, -L / 2 + L_r, -L / 2 + L_cut
    X = np.ones_like(x)
    X = np.where(x > x_f, 1 - ((x - x_f) / L_e) ** 2, X)
    X = np.where(x < x_a, 1 - ((x_a - x) / L_r) ** 2, X)
    # sections: superellipse exponent 6 (full, U) in the middle body, falling linearly to 1.5 (V) at the ends
    frac = np.clip(np.maximum((x - x_f) / L_e, (x_a - x) / L_r), 0.0, 1.0)
    p = (p_mid + (p_end - p_mid) * frac)[:, None]
    dl = np.where(x < x_c, d_t + (d - d_t) * np.cos(0.5 * np.pi * (x_c - x) / (x_c + L / 2)) ** 2, d)
    ys = np.cos(t)[None, :] ** (2 / p)
    zs = np.sin(t)[None, :] ** (2 / p)
    y = (B / 2) * X[:, None] * ys
    z = -dl[:, None] * zs
    return np.stack([np.repeat(x[:, None], ng + 1, 1), y, z], axis=-1)


def hull_mesh(kind, L, B, d, Cb, nx=72, ng=10):
    """capytaine Mesh of the whole wetted hull (both sides), outward normals."""
    import capytaine as cpt
    V = hull_surface(kind, L, B, d, Cb, nx, ng)
    pts = V.reshape(-1, 3)
    idx = np.arange(len(pts)).reshape(V.shape[:2])
    quads = np.stack([idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]], axis=-1).reshape(-1, 4)
    starboard = cpt.Mesh(vertices=pts * np.array([1, -1, 1]), faces=quads[:, ::-1], name="stbd")
    port = cpt.Mesh(vertices=pts, faces=quads, name="port")
    mesh = starboard.join_meshes(port)
    if kind == "box":  # the box's flat ends (the ship-shaped hull closes at both ends)
        for x_end in (-L / 2, L / 2):
            end = cpt.mesh_rectangle(size=(B * Cb, d), center=(x_end, 0.0, -d / 2), normal=(-np.sign(x_end), 0.0, 0.0),
                                     resolution=(max(2, ng), max(2, ng // 2)))
            mesh = mesh.join_meshes(end)
    # keep the normals pointing out of the hull (into the water)
    c, nrm = mesh.faces_centers, mesh.faces_normals
    if np.mean(np.sign(nrm[:, 1]) == np.sign(c[:, 1])) < 0.5:
        mesh = cpt.Mesh(vertices=mesh.vertices, faces=mesh.faces[:, ::-1])
    return mesh


def solve(kind: str, params: dict, omegas, y_pod: float = 7.0, log=print):
    import capytaine as cpt
    from capytaine.bem.airy_waves import airy_waves_velocity
    ship, env = params["ship"], params["environment"]
    L, B, d, Cb = ship["L"], ship["B"], ship["d"], ship["Cb"]
    rho, g = env["rho_w"], env["g"]
    U = ship["speed_kn"] * 0.514444
    mesh = hull_mesh(kind, L, B, d, Cb)
    lid = mesh.generate_lid(z=-0.01)
    V = mesh.disp_volume if hasattr(mesh, "disp_volume") else mesh.volume
    # centre of buoyancy
    cb_body = cpt.FloatingBody(mesh=mesh, lid_mesh=lid)
    zB = cb_body.center_of_buoyancy if hasattr(cb_body, "center_of_buoyancy") else None
    xB = float(zB[0]) if zB is not None else 0.0
    cb = V / (L * B * d)   # block coefficient on the ship's own L B d (the box: B Cb by construction)
    if kind == "box":
        cog, kyy = np.array([0.0, 0.0, -d / 2]), L / np.sqrt(12.0)
    else:
        cog, kyy = np.array([xB, 0.0, 14.0 - d]), 0.25 * L
    m = rho * V
    body = cpt.FloatingBody(mesh=mesh, lid_mesh=lid, dofs=cpt.rigid_body_dofs(only=["Surge", "Heave", "Pitch"],
                                                                               rotation_center=cog),
                            center_of_mass=cog, mass=m, name=kind)
    C = body.compute_hydrostatic_stiffness(rho=rho, g=g)
    dofs = list(body.dofs)
    Cm = np.array([[float(C.sel(influenced_dof=i, radiating_dof=j)) for j in dofs] for i in dofs])
    M = np.diag([m, m, m * kyy**2])
    log(f"{kind}: {mesh.nb_faces} panels, displacement {V:.0f} m^3, block coefficient {cb:.3f}, "
        f"LCB {xB:+.2f} m, centre of mass {cog.round(2).tolist()}, kyy {kyy:.1f} m")
    solver = cpt.BEMSolver()
    x_p, z_p = ship["x_p"], -ship["shaft_depth"]
    pts = np.array([[x_p, y_pod, z_p], [x_p, -y_pod, z_p]])
    rows = []
    for w in omegas:
        t0 = time.perf_counter()
        kw = dict(body=body, omega=float(w), forward_speed=U, wave_direction=np.pi, rho=rho, g=g)
        dif = solver.solve(cpt.DiffractionProblem(**kw), keep_details=True)
        rad = {dof: solver.solve(cpt.RadiationProblem(radiating_dof=dof, **kw), keep_details=True) for dof in dofs}
        we = dif.encounter_omega
        A = np.array([[rad[j].added_masses[i] for j in dofs] for i in dofs])
        Bd = np.array([[rad[j].radiation_dampings[i] for j in dofs] for i in dofs])
        pb = dif.problem
        F = excitation(body, dif, dofs)
        Z = -we**2 * (M + A) - 1j * we * Bd + Cm
        X = np.linalg.solve(Z, F)                    # capytaine convention e^{-i omega t}, rotation about cog
        iS, iH, iP = (dofs.index(k) for k in ("Surge", "Heave", "Pitch"))
        pitch = -X[iP]                               # bow-up positive
        heave0 = X[iH] - cog[0] * pitch              # vertical motion at midship: z(x) = heave0 + x pitch
        # fluid velocity at the propeller: incident + diffracted + radiated by the motions
        u_inc = airy_waves_velocity(pts, pb)
        u_tot = u_inc + solver._compute_potential_gradient(pts, dif)   # perturbation velocity (compute_velocity subtracts U)
        for dof, xj in zip(dofs, X):
            u_tot = u_tot + xj * solver._compute_potential_gradient(pts, rad[dof])
        # (inside the box the point is in the body: no inflow ratio for it)
        ratio = np.mean(u_tot[:, 0] / u_inc[:, 0]) if kind != "box" else np.nan
        rows.append(dict(omega=float(w), omega_e=float(we),
                         heave_re=float(np.conj(heave0).real), heave_im=float(np.conj(heave0).imag),
                         pitch_re=float(np.conj(pitch).real), pitch_im=float(np.conj(pitch).imag),
                         surge_force_abs=float(abs(F[iS])),
                         orbital_ratio_re=None if kind == "box" else float(np.conj(ratio).real),
                         orbital_ratio_im=None if kind == "box" else float(np.conj(ratio).imag)))
        log(f"  omega {w:.3f} (T {2 * np.pi / w:5.2f} s, omega_e {we:.3f}): |heave| {abs(heave0):.3f} m/m, "
            f"|pitch|/k {abs(pitch) / (w * w / g):.3f}, orbital ratio {abs(ratio):.2f} "
            f"at {np.degrees(np.angle(np.conj(ratio))):+.0f} deg  ({time.perf_counter() - t0:.1f} s)")
    return dict(kind=kind, panels=int(mesh.nb_faces), displacement_m3=float(V), block_coefficient=float(cb),
                center_of_mass=[float(c) for c in cog], kyy=float(kyy), y_pod=y_pod, rows=rows)


def excitation(body, dif, dofs):
    """Wave excitation (Froude-Krylov + diffraction) on each dof, capytaine convention [N or N m]."""
    from capytaine.bem.airy_waves import froude_krylov_force
    fk = froude_krylov_force(dif.problem)
    return np.array([dif.forces[dof] + fk[dof] for dof in dofs])


def default_omegas():
    """Absolute wave frequencies: the four periods of Table 1 plus a grid 0.25-1.2 rad/s (above that
    the responses are below 2 % of the wave and the closed form is used; propvent.plant_sim.sea)."""
    grid = np.round(np.arange(0.25, 1.2001, 0.05), 3)
    table1 = 2 * np.pi / np.array([15.0, 13.0, 11.0, 9.0])
    return np.unique(np.concatenate([grid, table1]))


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m propvent.plant_sim.hydro", description=__doc__.split("\n")[0])
    ap.add_argument("--hulls", default="box,hull", help="box, hull or both (comma-separated)")
    ap.add_argument("--out", default=None, help=f"output file (default configs/{TABLE})")
    ap.add_argument("--omegas", default=None, help="comma-separated wave frequencies [rad/s] (default: grid)")
    a = ap.parse_args(argv)
    try:
        import capytaine  # noqa: F401
    except ImportError:
        raise SystemExit("propvent.plant_sim.hydro needs capytaine: pip install -e '.[hydro]'")
    import capytaine
    from ..core import config
    params = config.plant_params()
    omegas = default_omegas() if a.omegas is None else np.array([float(v) for v in a.omegas.split(",")])
    t0 = time.perf_counter()
    out = {"kind": "propvent-hydro-panel",
           "command": "python -m propvent.plant_sim.hydro " + " ".join(shlex.quote(s) for s in (argv if argv is not None else sys.argv[1:])),
           "solver": f"capytaine {capytaine.__version__}", "speed_kn": params["ship"]["speed_kn"],
           "wave_direction": "head seas (pi)", "conventions": __doc__.split("Conventions of the table: ")[1].strip(),
           "hulls": {}}
    for kind in a.hulls.split(","):
        out["hulls"][kind] = solve(kind.strip(), params, omegas)
    out["wall_s"] = round(time.perf_counter() - t0, 1)
    path = a.out or str(config.packaged_configs_dir() / TABLE)
    with open(path, "w") as f:
        json.dump(out, f, indent=1)
    print(f"wrote {path} ({out['wall_s']} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
