"""The pipeline's settings: everything that shapes the features (`PipelineSettings`, stored in every
model manifest), the feature names of a variant's groups, and comparing two settings by what they
mean (`differences`, SETTING_RULES: a model trained on another machine loads here). The stages are
chain/stages.py, the drivers chain/pipeline.py."""
from __future__ import annotations

import functools
import math
from dataclasses import asdict, dataclass

import numpy as np

from ..core.wire import MRU_FIELDS
from . import drive
from .stages import design_kalman

# raw signals of every sample: phase currents [A], measured speed [rpm], the drive's mode, and the
# optional motion reference unit's two channels (the wire's `mru` field): vertical acceleration at the
# stern [m/s^2, z up] and pitch rate [rad/s, bow-up positive] (0 when absent: only the MRU variants'
# stages read them, and a model records which inputs it needs)
OPTIONAL_INPUTS = MRU_FIELDS
INPUTS = ("i_a", "i_b", "i_c", "speed_rpm", "drive_mode") + OPTIONAL_INPUTS

PAPER_FEATURES = ("omega", "domega", "i_rms", "di_rms", "mode")


@dataclass(frozen=True)
class PipelineSettings:
    """Everything that shapes the features; stored in every model manifest. `variant` names the
    feature set (configs/pipeline.toml [variants]); `inputs` the optional raw inputs it needs."""
    sample_rate: float
    rms_window: float
    speed_q: float
    speed_r: float
    current_q: float
    current_r: float
    feature_names: tuple = PAPER_FEATURES
    variant: str = "paper"
    inputs: tuple = ()
    drive_model: dict | None = None    # the drive's and ship's constants (chain/features.py TorqueLoss)
    episode: dict | None = None        # torque-loss episode thresholds (EpisodeClock)
    lags: dict | None = None           # lagged signals and lags [s] (Lags)
    heave: dict | None = None          # stern heave from the MRU (Submergence)
    forecast: dict | None = None       # the h/R forecaster's design: signals, lags, horizons (Forecast)
    forecaster: dict | None = None     # its fitted weights: a model's, not a setting (FITTED: not compared)

    @classmethod
    def from_config(cls, cfg: dict | None = None, variant: str | None = None):
        """configs/pipeline.toml (and the drive model from configs/plant.toml), for `variant` (default:
        the file's `variant`)."""
        from ..core import config
        if cfg is None:
            cfg = config.load("pipeline.toml")
        k = cfg["kalman"]
        variant = variant or cfg.get("variant", "paper")
        vcfg = cfg.get("variants", {}).get(variant, {})
        groups = vcfg.get("groups")
        if groups is None and variant != "paper":
            raise ValueError(f"pipeline variant {variant!r} is not in configs/pipeline.toml [variants] "
                             f"({', '.join(cfg.get('variants', {})) or 'none'})")
        groups = groups or ["paper"]
        # only the parameters of the groups this variant uses: a change elsewhere does not refuse its models
        lags = ({"signals": list(cfg["lags"]["signals"]), "seconds": [float(x) for x in cfg["lags"]["seconds"]]}
                if "lags" in groups else None)
        heave = dict(cfg["heave"]) if "heave" in groups else None
        fc = None
        needed = {"acc_z_stern"} if "heave" in groups else set()
        if "forecast" in groups:
            f = cfg["forecast"]
            fc = {"signals": list(f["drive_signals"]),
                  "history": float(f["history"]), "step": float(f["step"]), "horizons": [float(h) for h in f["horizons"]],
                  "ridge": float(f["ridge"])}
            if vcfg.get("mru"):                  # the variant forecasts from the MRU's channels too, over their own history
                fc.update({"mru_signals": list(f["mru_signals"]), "mru_history": float(f["mru_history"]),
                           "mru_step": float(f["mru_step"]), "ridge": float(f["mru_ridge"])})
                needed |= set(f["mru_signals"]) & set(OPTIONAL_INPUTS)
        names = feature_group_names(groups, lags, heave, fc)
        inputs = tuple(x for x in OPTIONAL_INPUTS if x in needed)
        tl = cfg.get("torque_loss", {}) if {"torque_loss", "episode", "lags", "heave", "forecast"} & set(groups) else {}
        return cls(float(cfg["sample_rate"]), float(cfg["rms_window"]), float(k["speed"]["q"]), float(k["speed"]["r"]),
                   float(k["current"]["q"]), float(k["current"]["r"]), names, variant, inputs,
                   drive.drive_model(config.load(tl["drive_model"]), tl) if tl else None,
                   {"on": float(tl["episode_on"]), "off": float(tl["episode_off"])} if tl else None, lags, heave, fc)

    @property
    def needs_mru(self) -> bool:
        """Whether the features read the motion reference unit (a motion feature set): a stream must
        carry its channel (the wire's optional `mru`)."""
        return "acc_z_stern" in self.inputs

    @property
    def warmup_seconds(self) -> float:
        """How long after a stream's first sample (or a gap) the features are valid [s]: the longest
        history a feature looks back over (RMS window, lags, the heave estimate's settling) plus the
        Kalman filters' settling (`kalman_settle_seconds`). Decisions wait this long (chain/strategy.py
        WarmingUp). Derived from the settings, so it is not a setting of its own."""
        longest = self.rms_window
        if self.lags:
            longest = max(longest, max(self.lags["seconds"]))
        if self.heave and self.needs_mru:
            longest = max(longest, float(self.heave["settle"]), max(self.heave["lags"]))
        if self.forecast:
            longest = max(longest, float(self.forecast["history"]), float(self.forecast.get("mru_history", 0.0)))
        return longest + kalman_settle_seconds(self)

    def as_dict(self) -> dict:
        """JSON-ready (lists, not tuples), as a manifest holds it."""
        import json
        return json.loads(json.dumps(asdict(self)))

    def mismatch(self, other: dict) -> list[str]:
        """The settings that differ in substance from a manifest's pipeline section, each named with
        both values (empty if they agree). Compared by what they mean (SETTING_RULES), never for
        floating-point noise: a model trained on another machine loads here (issue 17)."""
        return differences(other, self.as_dict())


def kalman_settle_seconds(settings: "PipelineSettings", residual: float = 1e-3) -> float:
    """Time [s] for the slower Kalman filter's start-up error to fall to `residual` of itself. At the
    steady-state gain k the error obeys e+ = (I - k H) F e; it shrinks per sample by the spectral radius
    of that matrix (for these designs a complex pair of modulus sqrt(1 - k0), ~0.986: ~0.5 s to 1e-3 at
    1 kHz) [calc]. Not a manifest value: the last bits of eigvals do not matter here. Cached (0.3 s per
    call on this VM: the filter design), so each thruster's monitor does not pay it again."""
    return _settle_seconds(settings.sample_rate, settings.speed_q, settings.speed_r, settings.current_q,
                           settings.current_r, residual)


@functools.lru_cache(maxsize=16)
def _settle_seconds(rate, speed_q, speed_r, current_q, current_r, residual) -> float:
    dt = 1.0 / rate
    worst = 0.0
    for q, r in ((speed_q, speed_r), (current_q, current_r)):
        F, k = design_kalman(dt, q, r)
        A = (np.eye(2) - np.outer(k, [1.0, 0.0])) @ F
        radius = float(np.abs(np.linalg.eigvals(A)).max())
        worst = max(worst, math.log(residual) / math.log(radius))
    return worst * dt


# --- comparing settings by what they mean ------------------------------------------------------
# Every value a manifest records is either copied from a config file's text (a window, a Kalman q, a
# lag: the same decimal parses to the same double on every machine, so any difference is a real change)
# or derived by computation (the drive model's torque constant, K_Q fit, inflow: chain/drive.py), whose
# last bits may differ between machines' maths libraries. Names, integers, choices, list lengths and
# copied numbers are compared exactly; derived floats with a relative tolerance far below any physical
# change. A rule per path; paths not listed are exact.
DERIVED_RTOL = 1e-9     # relative: a 1e-9 change in a torque constant or K_Q is ~1e-6 N m of torque [calc]
SETTING_RULES = {f"drive_model.{k}": "derived" for k in drive.DERIVED}
SETTING_RULES["forecaster"] = "fitted"    # the forecaster's weights are the model's (like its trees): not compared


def _same(a, b, rule: str) -> bool:
    """One leaf: exact, or (rule "derived", both non-integer numbers) within DERIVED_RTOL."""
    if isinstance(a, bool) or isinstance(b, bool) or isinstance(a, str) or isinstance(b, str) or a is None or b is None:
        return type(a) is type(b) and a == b
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        if isinstance(a, int) and isinstance(b, int):
            return a == b                                   # integers (counts, windows in samples): exact
        if rule == "derived":
            return math.isclose(a, b, rel_tol=DERIVED_RTOL, abs_tol=0.0)
        return float(a) == float(b)
    return a == b


def differences(model, mine, path: str = "") -> list[str]:
    """Every path at which two settings trees differ in substance, as 'path: model X vs monitor Y'
    (a missing key, another type, another list length, a value outside its rule)."""
    rule = SETTING_RULES.get(path.split("[")[0], "exact")
    if rule == "fitted":
        return []
    if isinstance(model, dict) and isinstance(mine, dict):
        out = []
        for k in sorted(set(model) | set(mine), key=str):
            sub = f"{path}.{k}" if path else str(k)
            if model.get(k, None) is None and mine.get(k, None) is None:
                continue                                    # absent from an older manifest: a setting not used
            if k not in model or k not in mine:
                out.append(f"{sub}: model {model.get(k)!r} vs monitor {mine.get(k)!r}")
            else:
                out += differences(model[k], mine[k], sub)
        return out
    if isinstance(model, list) and isinstance(mine, list):
        if len(model) != len(mine):
            return [f"{path}: model {model!r} vs monitor {mine!r} (length {len(model)} vs {len(mine)})"]
        return [d for i, (a, b) in enumerate(zip(model, mine)) for d in differences(a, b, f"{path}[{i}]")]
    if isinstance(model, (dict, list)) or isinstance(mine, (dict, list)) or not _same(model, mine, rule):
        return [f"{path}: model {model!r} vs monitor {mine!r}"]
    return []


def feature_group_names(groups, lags: dict | None, heave: dict | None, forecast: dict | None = None) -> tuple:
    """Feature names of a variant's groups (configs/pipeline.toml [variants]), in order."""
    out = []
    for g in groups:
        if g == "paper":
            out += PAPER_FEATURES
        elif g == "torque_loss":
            out += ["beta_q_hat", "zeta_hat"]
        elif g == "episode":
            out += ["t_loss", "loss_depth"]
        elif g == "lags":
            out += [f"{s}_lag{lag:g}" for s in lags["signals"] for lag in lags["seconds"]]
        elif g == "heave":
            out += ["z_hat", "vz_hat", "h_hat"] + [f"h_hat_lag{lag:g}" for lag in heave["lags"]] + ["dh_hat"]
        elif g == "forecast":
            from .features import forecast_names
            out += forecast_names(forecast["horizons"])
        else:
            raise ValueError(f"unknown feature group {g!r} in configs/pipeline.toml [variants] "
                             f"(paper, torque_loss, episode, lags, heave, forecast)")
    return tuple(out)
