"""Hand-written numpy hyperparameter optimisers (the driver that spends an exact fit budget is
training/search.py, the search space training/search_space.py).

* ``POA``, ``PSO``, ``GA``: population optimisers with one ask/tell protocol, searching a unit box
  (POA a box centred on zero, see its docstring), independent of any data::

      opt = make_optimizer(name, dim, seed, settings)   # name in {"poa", "pso", "ga"}
      X = opt.ask()            # (k, dim) unit-box points to evaluate next (k may vary per call)
      opt.tell(X, f)           # f: (k,) fitness, lower is better; X = the first k rows of ask()
      opt.best_x, opt.best_f

Why hand-written: mealpy (the one library with POA) is GPL, heavy and mis-seeds its population;
pyswarms is unmaintained (docs/sources.md 3).
"""
from __future__ import annotations

import math

import numpy as np

from ..core.config import load

NAMES = ("poa", "pso", "ga", "tpe", "random")
POPULATION = ("poa", "pso", "ga")


def load_settings(name: str, cfg: dict | None = None) -> dict:
    """Settings of optimiser `name` from tuning.toml: its table + budget.population + budget.fits_per_run."""
    cfg = cfg if cfg is not None else load("tuning.toml")
    b = cfg.get("budget", {})
    settings = {"population": b.get("population", 10), "budget": b.get("fits_per_run", 60)}
    settings.update(cfg.get(name, {}))
    return settings


# --------------------------------------------------------------------------------------------
# Population optimisers (ask/tell)
# --------------------------------------------------------------------------------------------
class Optimizer:
    """Common ask/tell protocol. ``ask()`` returns the pending batch (asking twice without a tell
    returns the same batch); ``tell(X, f)`` takes the first k = len(f) rows of it (a truncated last
    batch); rows not told count as +inf (never accepted). NaN fitness counts as +inf.
    ``best_x`` (unit box) / ``best_f``: best point told so far."""

    def __init__(self, dim: int, seed: int, settings: dict):
        self.dim, self.n = int(dim), int(settings.get("population", 10))
        self.rng = np.random.default_rng(seed)
        self.best_x, self.best_f = None, math.inf
        self._pending = None

    def ask(self) -> np.ndarray:
        if self._pending is None:
            self._pending = np.asarray(self._propose(), dtype=float)
        return self._pending.copy()

    def tell(self, X, f) -> None:
        P = self._pending
        if P is None:
            raise RuntimeError("tell() without a pending ask()")
        f = np.asarray(f, dtype=float).reshape(-1)
        X = np.asarray(X, dtype=float).reshape(len(f), self.dim)
        if len(f) > len(P) or not np.array_equal(X, P[:len(f)]):
            raise ValueError("tell(X, f): X must be the first len(f) rows of the last ask()")
        f = np.where(np.isnan(f), np.inf, f)
        if len(f) and f.min() < self.best_f:
            i = int(np.argmin(f))
            self.best_x, self.best_f = X[i].copy(), float(f[i])
        full = np.full(len(P), np.inf)
        full[:len(f)] = f
        self._pending = None
        self._update(full)

    def _propose(self) -> np.ndarray:  # next batch, unit box
        raise NotImplementedError

    def _update(self, f: np.ndarray) -> None:  # fitness of the whole last batch
        raise NotImplementedError


class POA(Optimizer):
    """Pelican Optimization Algorithm, Trojovsky & Dehghani 2022 (Sensors 22(3):855), as in the
    authors' MATLAB code. Population x_i in the box B, fitness F_i. Iteration t = 1..T:
        prey p = x_k with k a random member (fixed for the iteration), F_p its fitness
        phase 1, moving towards prey (eq. 4): I_i in {1, 2}, one scalar r_i ~ U(0,1) per pelican,
            x_new = x_i + r_i (p - I_i x_i)   if F_p < F_i,   else  x_i + r_i (x_i - p)
        phase 2, winging on the water surface (eq. 6): r ~ U(0,1)^d,
            x_new = x_i + R (1 - t/T)(2 r - 1) x_i,   R = 0.2
        after each phase: clip to B, evaluate, keep x_new if F_new <= F_i (eqs. 5, 7; ties accepted).
    The pelicans do not interact within an iteration (the prey is copied at its start), so each phase
    is one batch of N: N initial fits, then 2N per iteration. T = ceil((budget - N) / 2N) from
    settings["budget"] (or settings["iterations"]). In the authors' schedule phase 2 of iteration T is
    a zero step (it re-proposes x_i, which the driver's cache answers without a fit); after T the
    factor stays 0, so POA keeps running phase 1 until the budget is spent.

    Box: both moves scale with x itself (I = 2 pulls x toward 0; phase 2's step is proportional to
    |x|), so POA is drawn to the coordinate origin. In [0,1]^d the origin is the lower corner of every
    range (shallow trees, few estimators, no subsampling...), a bias not a search. We search
    B = [-1,1]^d, centred on the origin, so the pull is toward the middle of each range, and return
    (z + 1) / 2 for decoding (settings["centred"] = false: B = [0,1]^d as in the paper).
    """

    def __init__(self, dim, seed, settings):
        super().__init__(dim, seed, settings)
        self.R = float(settings.get("phase2_scale", 0.2))
        self.lo = -1.0 if settings.get("centred", True) else 0.0
        budget = int(settings.get("budget", 21 * self.n))
        self.T = max(1, int(settings.get("iterations", math.ceil((budget - self.n) / (2 * self.n)))))
        self.t, self.phase = 0, 0
        self.Z = self.F = self.cand = None

    def _propose(self):
        n, d, rng = self.n, self.dim, self.rng
        if self.Z is None:                                  # initial population
            cand = rng.uniform(self.lo, 1.0, (n, d))
        elif self.phase != 1:                               # phase 1 of iteration t
            self.t, self.phase = self.t + 1, 1
            k = rng.integers(n)
            p, Fp = self.Z[k].copy(), self.F[k]
            I = rng.integers(1, 3, size=(n, 1))
            r = rng.random((n, 1))
            toward = (Fp < self.F)[:, None]
            cand = np.where(toward, self.Z + r * (p - I * self.Z), self.Z + r * (self.Z - p))
        else:                                               # phase 2 of iteration t
            self.phase = 2
            r = rng.random((n, d))
            cand = self.Z + self.R * max(0.0, 1.0 - self.t / self.T) * (2.0 * r - 1.0) * self.Z
        self.cand = np.clip(cand, self.lo, 1.0)
        return (self.cand - self.lo) / (1.0 - self.lo)

    def _update(self, f):
        if self.Z is None:
            self.Z, self.F = self.cand.copy(), f.copy()
            return
        keep = f <= self.F
        self.Z[keep], self.F[keep] = self.cand[keep], f[keep]


class PSO(Optimizer):
    """Particle swarm, Clerc & Kennedy 2002 constriction in inertia form, unit box [0,1]^d:
        v <- w v + c1 r1 (pbest_i - x) + c2 r2 (gbest - x),   r1, r2 ~ U(0,1)^d per particle
        v <- clip(v, -vmax, vmax),   vmax = vmax_frac x (box width 1)
        x <- clip(x + v, 0, 1); a velocity component that hit a wall is zeroed.
    w = chi = 0.7298, c1 = c2 = 2.05 chi = 1.49618. Velocities start at 0; pbest and gbest change on
    strict improvement. N fits per iteration (the initial swarm included).
    """

    def __init__(self, dim, seed, settings):
        super().__init__(dim, seed, settings)
        self.w = float(settings.get("w", 0.7298))
        self.c1, self.c2 = float(settings.get("c1", 1.49618)), float(settings.get("c2", 1.49618))
        self.vmax = float(settings.get("vmax_frac", 0.2))
        self.X = self.V = self.P = self.PF = None

    def _propose(self):
        n, d, rng = self.n, self.dim, self.rng
        if self.X is None:
            self.X, self.V = rng.random((n, d)), np.zeros((n, d))
            return self.X
        g = self.best_x if self.best_x is not None else self.X[0]
        r1, r2 = rng.random((n, d)), rng.random((n, d))
        V = self.w * self.V + self.c1 * r1 * (self.P - self.X) + self.c2 * r2 * (g - self.X)
        V = np.clip(V, -self.vmax, self.vmax)
        X = self.X + V
        V[(X < 0.0) | (X > 1.0)] = 0.0
        self.X, self.V = np.clip(X, 0.0, 1.0), V
        return self.X

    def _update(self, f):
        if self.P is None:
            self.P, self.PF = self.X.copy(), f.copy()
            return
        better = f < self.PF
        self.P[better], self.PF[better] = self.X[better], f[better]


class GA(Optimizer):
    """Real-coded generational GA in the unit box [0,1]^d (mixed int/float via the Space decoding).
        selection: tournament of k members (drawn with replacement), the lowest fitness wins
        SBX crossover (Deb & Agrawal 1995), per parent pair with probability pc, on every gene:
            u ~ U(0,1), beta = (2u)^(1/(eta_c+1)) if u <= 1/2 else (1/(2(1-u)))^(1/(eta_c+1))
            c1 = ((1+beta) p1 + (1-beta) p2)/2,   c2 = ((1-beta) p1 + (1+beta) p2)/2
        polynomial mutation (Deb 1996), per gene with probability pm (default 1/d):
            u ~ U(0,1), delta = (2u)^(1/(eta_m+1)) - 1 if u < 1/2 else 1 - (2(1-u))^(1/(eta_m+1))
            x <- x + delta (box width 1)
        children clipped to [0,1]; the `elitism` best members survive unchanged (not re-fitted) and
        N - elitism children fill the next generation: N initial fits, then N - elitism per generation.
    Children identical to an evaluated configuration are answered by the driver's cache.
    """

    def __init__(self, dim, seed, settings):
        super().__init__(dim, seed, settings)
        self.k = int(settings.get("tournament_k", 2))
        self.pc, self.eta_c = float(settings.get("pc", 0.9)), float(settings.get("eta_c", 15.0))
        self.eta_m = float(settings.get("eta_m", 20.0))
        pm = settings.get("pm", "1/d")
        self.pm = 1.0 / self.dim if pm == "1/d" else float(pm)
        self.elite = int(settings.get("elitism", 1))
        if not 0 <= self.elite < self.n:
            raise ValueError(f"GA: elitism must be in [0, population), got {self.elite}")
        self.pop = self.F = self.cand = None

    def _propose(self):
        n, d, rng = self.n, self.dim, self.rng
        if self.pop is None:
            self.cand = rng.random((n, d))
            return self.cand

        def pick():
            idx = rng.integers(n, size=self.k)
            return self.pop[idx[np.argmin(self.F[idx])]]

        kids = []
        while len(kids) < n - self.elite:
            p1, p2 = pick(), pick()
            c1, c2 = p1.copy(), p2.copy()
            if rng.random() < self.pc:
                u = rng.random(d)
                beta = np.where(u <= 0.5, (2 * u) ** (1 / (self.eta_c + 1)),
                                (1 / (2 * (1 - u))) ** (1 / (self.eta_c + 1)))
                c1 = 0.5 * ((1 + beta) * p1 + (1 - beta) * p2)
                c2 = 0.5 * ((1 - beta) * p1 + (1 + beta) * p2)
            kids += [c1, c2]
        C = np.array(kids[:n - self.elite])
        mutate = rng.random(C.shape) < self.pm
        u = rng.random(C.shape)
        delta = np.where(u < 0.5, (2 * u) ** (1 / (self.eta_m + 1)) - 1,
                         1 - (2 * (1 - u)) ** (1 / (self.eta_m + 1)))
        self.cand = np.clip(C + mutate * delta, 0.0, 1.0)
        return self.cand

    def _update(self, f):
        if self.pop is None:
            self.pop, self.F = self.cand.copy(), f.copy()
            return
        elite = np.argsort(self.F, kind="stable")[:self.elite]
        self.pop = np.vstack([self.pop[elite], self.cand])
        self.F = np.concatenate([self.F[elite], f])


OPTIMIZERS = {"poa": POA, "pso": PSO, "ga": GA}


def make_optimizer(name: str, dim: int, seed: int, settings: dict | None = None) -> Optimizer:
    """A POA, PSO or GA searching `dim` dimensions; settings default to tuning.toml (load_settings)."""
    if name not in OPTIMIZERS:
        raise ValueError(f"unknown optimiser {name!r}; choose from {sorted(OPTIMIZERS)}")
    return OPTIMIZERS[name](dim, seed, load_settings(name) if settings is None else settings)
