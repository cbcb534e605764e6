"""A debounced two-state switch: the time hysteresis every switching strategy uses (the live
monitor, closed-loop evaluation, and the switching schedule of generated training data)."""
from __future__ import annotations


class DebouncedSwitch:
    """Adverse once the trigger has held `debounce` s; normal again after `hold` s without it."""

    def __init__(self, debounce: float, hold: float):
        self.debounce, self.hold = debounce, hold
        self.mode = "normal"
        self.since_on = None   # time the trigger started
        self.last_on = None    # last time the trigger was seen

    def update(self, t: float, trigger: bool) -> str:
        if trigger:
            if self.since_on is None:
                self.since_on = t
            self.last_on = t
            if self.mode == "normal" and t - self.since_on >= self.debounce:
                self.mode = "adverse"
        else:
            self.since_on = None
            if self.mode == "adverse" and (self.last_on is None or t - self.last_on >= self.hold):
                self.mode = "normal"
        return self.mode
