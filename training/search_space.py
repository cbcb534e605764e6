"""The XGBoost search space of configs/tuning.toml [space]: decodes a unit vector to a params dict
(integers rounded, log scales), ``Space.key(params)`` for the cache, Optuna's distributions of the
same space. Searched by training/optimizers.py and training/search.py."""
from __future__ import annotations

import math

import numpy as np
from optuna.distributions import FloatDistribution, IntDistribution

from ..core.config import load


class Space:
    """Search space from a tuning.toml [space] table ``{name: {type, low, high, log?, xgb?}}``.

    A unit vector u in [0,1]^d decodes, per dimension, to
        float: v = low + u (high - low)                 log: v = exp(ln low + u (ln high - ln low))
        int:   v = floor(low + u (high + 1 - low))      log: the same between ln low and ln(high + 1)
    Integers are rounded down into equal-width bins so every integer (the end ones included) gets an
    equal share of the unit interval, then clipped to [low, high]; floats are clipped to [low, high]
    so Optuna's distributions always contain them. Values are plain Python int / float.
    """

    def __init__(self, table: dict):
        self.names = list(table)
        self.specs = {}
        for name, s in table.items():
            kind = s.get("type", "float")
            if kind not in ("int", "float"):
                raise ValueError(f"space.{name}: type must be 'int' or 'float', not {kind!r}")
            cast = int if kind == "int" else float
            low, high, log = cast(s["low"]), cast(s["high"]), bool(s.get("log", False))
            if not low < high:
                raise ValueError(f"space.{name}: need low < high, got [{low}, {high}]")
            if log and low <= 0:
                raise ValueError(f"space.{name}: log = true needs low > 0, got {low}")
            self.specs[name] = {"type": kind, "low": low, "high": high, "log": log, "xgb": s.get("xgb", name)}
        self.dim = len(self.names)

    @classmethod
    def from_config(cls, cfg: dict | None = None) -> "Space":
        return cls((cfg if cfg is not None else load("tuning.toml"))["space"])

    def _range(self, s):
        return s["low"], s["high"] + (1 if s["type"] == "int" else 0)

    def decode(self, u) -> dict:
        u = np.clip(np.asarray(u, dtype=float), 0.0, 1.0)
        if u.shape != (self.dim,):
            raise ValueError(f"expected a point of shape ({self.dim},), got {u.shape}")
        out = {}
        for ui, name in zip(u.tolist(), self.names):
            s = self.specs[name]
            lo, hi = self._range(s)
            if ui <= 0.0 or ui >= 1.0:                      # exact end points (no exp/log round-off)
                v = lo if ui <= 0.0 else hi
            elif s["log"]:
                v = math.exp(math.log(lo) + ui * (math.log(hi) - math.log(lo)))
            else:
                v = lo + ui * (hi - lo)
            if s["type"] == "int":
                out[name] = int(min(max(math.floor(v), s["low"]), s["high"]))
            else:
                out[name] = float(min(max(v, s["low"]), s["high"]))
        return out

    def encode(self, params: dict) -> np.ndarray:
        """Inverse of decode (an integer maps to the centre of its bin)."""
        u = []
        for name in self.names:
            s = self.specs[name]
            lo, hi = self._range(s)
            v = float(params[name]) + (0.5 if s["type"] == "int" else 0.0)
            u.append((math.log(v) - math.log(lo)) / (math.log(hi) - math.log(lo)) if s["log"] else (v - lo) / (hi - lo))
        return np.clip(np.array(u), 0.0, 1.0)

    def key(self, params: dict) -> tuple:
        """Hashable cache key: ints exact, floats to 12 significant digits."""
        return tuple(int(params[n]) if self.specs[n]["type"] == "int" else float(f"{params[n]:.12g}")
                     for n in self.names)

    def contains(self, params: dict) -> bool:
        """True if params has every name, ints are ints, and every value is within [low, high]."""
        for n in self.names:
            s, v = self.specs[n], params.get(n)
            if s["type"] == "int" and not (isinstance(v, int) and not isinstance(v, bool)):
                return False
            if s["type"] == "float" and not isinstance(v, float):
                return False
            if not s["low"] <= v <= s["high"]:
                return False
        return True

    def distributions(self) -> dict:
        """The same space as Optuna distributions (for TPE / random, and for the trial store)."""
        return {n: (IntDistribution if s["type"] == "int" else FloatDistribution)(s["low"], s["high"], log=s["log"])
                for n, s in self.specs.items()}

    def to_xgb(self, params: dict) -> dict:
        """Rename to XGBClassifier keywords (alpha -> reg_alpha, lambda -> reg_lambda)."""
        return {self.specs[n]["xgb"]: v for n, v in params.items()}
