"""Ventilation ground truth (paper section 3.2): levels from beta_T, the four states, categories.

level: 0 none, 1 partial, 2 full (thresholds on beta_T in configs/plant.toml [ventilation]).
state: 1 none; 2 partial that becomes full before the propeller returns to non-ventilated;
       3 full; 4 partial that does not become full before returning.
The 2-versus-4 label needs the future: offline `label_states` looks ahead over a whole series;
online `StateLabeler` holds partial samples pending and resolves them when it is known.
"""
from __future__ import annotations

import numpy as np

from ..core.constants import FULL, NONE, PARTIAL, state_known_at_once

_KNOWN = np.array([state_known_at_once(lv) for lv in (NONE, PARTIAL, FULL)], np.int8)  # level -> state, 0 = pending


def ventilation_level(beta_T, partial_below, full_at_or_below):
    """0 none (beta_T >= partial_below), 1 partial, 2 full (beta_T <= full_at_or_below)."""
    beta_T = np.asarray(beta_T)
    return np.where(beta_T <= full_at_or_below, FULL, np.where(beta_T < partial_below, PARTIAL, NONE)).astype(np.int8)


def label_states(level) -> np.ndarray:
    """Offline look-ahead labels 1..4 for a level series (1-D). A partial sample is state 2 if a full
    sample follows before the next non-ventilated sample, else 4 (also 4 if the series ends first)."""
    level = np.asarray(level)
    state = _KNOWN[level]
    # for each sample, the level of the next non-partial sample after it (end of series = none)
    anchors = np.flatnonzero(level != PARTIAL)
    j = np.searchsorted(anchors, np.arange(len(level)), side="right")
    nxt = np.append(level[anchors], NONE)[j]
    partial = level == PARTIAL
    state[partial] = np.where(nxt[partial] == FULL, 2, 4)
    return state


def category(level) -> int:
    """Condition category from its maximum level: 1 full occurs, 2 only partial, 3 none."""
    top = int(np.max(level)) if len(level) else NONE
    return {FULL: 1, PARTIAL: 2, NONE: 3}[top]


class StateLabeler:
    """Online labels: `update(seq, level)` returns a list of (first_seq, last_seq, state) that became
    known with this sample. None/full samples are known at once; partial samples wait."""

    def __init__(self):
        self.pending_first = None  # first seq of the pending partial run
        self.pending_last = None

    def update(self, seq: int, level: int):
        out = []
        if level == PARTIAL:
            if self.pending_first is None:
                self.pending_first = seq
            self.pending_last = seq
            return out
        if self.pending_first is not None:
            out.append((self.pending_first, self.pending_last, 2 if level == FULL else 4))
            self.pending_first = self.pending_last = None
        out.append((seq, seq, state_known_at_once(level)))
        return out

    def finish(self):
        """End of the stream: pending partial samples never saw full ventilation, so state 4."""
        if self.pending_first is None:
            return []
        out = [(self.pending_first, self.pending_last, 4)]
        self.pending_first = self.pending_last = None
        return out
