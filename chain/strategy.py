"""Switching strategies: per-sample objects with one interface,
`update(t, state, features) -> mode` ("normal" or "adverse"), the same in the live monitor and in
closed-loop evaluation (training/control_eval.py). Callers never switch on the name: every strategy
takes the time [s], the state it should act on (the classifier's most probable state 1..4; the true
state for the oracle) and the pipeline's feature row, and uses what it needs.
Hold and debounce times: configs/strategy.toml.

- predict  (the paper): adverse when full ventilation is present or predicted (states 2, 3);
- horizon  (issue 9):   adverse while p(full ventilation within H s) from the trigger model is at or
  above its threshold (chosen on validation for a false-alarm budget, in the model's manifest);
- identify (baseline):  adverse on any ventilation (states 2, 3, 4);
- observer (classical, no ML): Smogeli's load-torque observer and torque-loss threshold (chain/observer.py);
- oracle   (evaluation only): the predict rule on the true states, the best any strategy could do;
- never    (evaluation only): always normal.

Every strategy that acts on the monitor's features is wrapped in `WarmingUp`: no decision (the drive's
normal mode) until the features are valid after a stream starts or a gap.
"""
from __future__ import annotations

from typing import Protocol, Sequence

from .debounce import DebouncedSwitch

TRIGGERS = {"predict": (2, 3), "identify": (2, 3, 4), "oracle": (2, 3)}
NAMES = ("never", "identify", "observer", "predict", "horizon", "oracle")


class Strategy(Protocol):
    name: str

    def update(self, t: float, state: int, features: Sequence[float]) -> str: ...


class StateStrategy:
    """predict / identify / oracle: switch on a set of states (predicted, or true for the oracle)."""

    def __init__(self, name: str, debounce: float, hold: float):
        if name not in TRIGGERS:
            raise ValueError(f"unknown state strategy {name!r}; choose from {sorted(TRIGGERS)}")
        self.name, self.triggers = name, TRIGGERS[name]
        self.switch = DebouncedSwitch(0.0 if name == "oracle" else debounce, hold)

    def update(self, t: float, state: int, features=None) -> str:
        return self.switch.update(t, state in self.triggers)


class HorizonStrategy:
    """horizon: adverse while the trigger model's p(full within H s) of the feature row is at or above
    its threshold, with the same debounce and hold as the state strategies. The trigger model is a
    propvent.chain.classifier.Classifier of two classes on the same features; one may be shared."""
    name = "horizon"

    def __init__(self, classifier, threshold: float, debounce: float, hold: float):
        self.clf, self.threshold = classifier, float(threshold)
        self.switch = DebouncedSwitch(debounce, hold)
        self.p = 0.0

    def update(self, t: float, state: int, features) -> str:
        self.p = self.clf.predict_proba_one(features)[1]
        return self.switch.update(t, self.p >= self.threshold)


class WarmingUp:
    """A strategy that decides only once the pipeline's features are valid (issue 19): for `seconds`
    after the first sample of a stream (or `restart(t)`, after a gap) it answers "normal", the drive's
    fallback mode, as when no monitor is live, and the wrapped strategy sees nothing. `seconds` is
    PipelineSettings.warmup_seconds (its longest window plus the filters' settling)."""

    def __init__(self, inner, seconds: float):
        self.inner, self.seconds = inner, float(seconds)
        self.name = inner.name
        self.until: float | None = None

    def restart(self, t: float) -> None:
        self.until = t + self.seconds

    def warming(self, t: float) -> bool:
        if self.until is None:
            self.until = t + self.seconds
        return t < self.until

    def update(self, t: float, state: int, features) -> str:
        if self.warming(t):
            return "normal"
        return self.inner.update(t, state, features)

    def __getattr__(self, name):        # the wrapped strategy's own state (HorizonStrategy.p, ObserverStrategy.beta_hat)
        if name == "inner":
            raise AttributeError(name)
        return getattr(self.inner, name)


class NeverStrategy:
    name = "never"

    def update(self, t: float, state: int = 1, features=None) -> str:
        return "normal"


def make_strategy(name: str, cfg: dict | None = None, plant_params: dict | None = None, settings=None,
                  trigger=None) -> Strategy:
    """Build a strategy from configs/strategy.toml (and configs/plant.toml for the observer).
    settings: the pipeline's PipelineSettings (sample rate and feature names, for the observer).
    trigger: (Classifier, threshold) of the horizon trigger (propvent.chain.model_file.check_trigger, then a Classifier)."""
    from ..core import config
    cfg = cfg or config.load("strategy.toml")
    sw = cfg["switching"]
    if name not in NAMES:
        raise ValueError(f"unknown strategy {name!r}; choose from {', '.join(NAMES)}")
    if name == "never":
        return NeverStrategy()
    if name == "oracle":                 # the true states: nothing to warm up
        return StateStrategy(name, sw["debounce"], sw["hold"])
    from .pipeline import PipelineSettings
    settings = settings or PipelineSettings.from_config()
    if name == "observer":
        from .observer import ObserverStrategy
        inner = ObserverStrategy(cfg["observer"], sw, plant_params or config.plant_params(), settings)
    elif name == "horizon":
        if trigger is None:
            raise ValueError("the horizon strategy needs a trigger model (propvent train --kind horizon)")
        inner = HorizonStrategy(trigger[0], trigger[1], sw["debounce"], sw["hold"])
    else:
        inner = StateStrategy(name, sw["debounce"], sw["hold"])
    return WarmingUp(inner, settings.warmup_seconds)
