"""Pure functions on per-sample series, and a bounded latency histogram: one definition each, shared
by the live monitor, closed-loop evaluation, the evaluation reports and the benchmarks.

Conventions: `mode` is the commanded drive mode per sample (0 normal, 1 adverse); `level` the
ventilation level (0 none, 1 partial, 2 full, propvent.core.constants); ranges are (start, end) sample
indices with the end exclusive; `start` drops events that begin before it (a warm-up).
"""
from __future__ import annotations

import math

import numpy as np

from .constants import FULL


def runs(mask) -> tuple[np.ndarray, np.ndarray]:
    """Maximal runs of True in a 1-D boolean array: (starts, ends), end exclusive."""
    m = np.asarray(mask, bool).astype(np.int8)
    d = np.diff(np.concatenate([[0], m, [0]]))
    return np.flatnonzero(d == 1), np.flatnonzero(d == -1)


def switch_onsets(mode, start: int = 0) -> np.ndarray:
    """Indices of normal->adverse transitions (first adverse sample) at or after `start`.
    A series that begins in adverse mode counts a switch at index 0."""
    s, _ = runs(np.asarray(mode) == 1)
    return s[s >= start]


def adverse_episodes(mode, start: int = 0) -> list[tuple[int, int]]:
    """(on, off) sample ranges of adverse command, off exclusive, on >= start."""
    s, e = runs(np.asarray(mode) == 1)
    return [(int(a), int(b)) for a, b in zip(s, e) if a >= start]


def full_events(level, start: int = 0) -> list[tuple[int, int]]:
    """(onset, end) of full-ventilation events (maximal runs of level FULL), onset >= start."""
    s, e = runs(np.asarray(level) == FULL)
    return [(int(a), int(b)) for a, b in zip(s, e) if a >= start]


def ineffective_episode(level) -> bool:
    """The one rule: an adverse episode is ineffective when no full ventilation occurs in it (the
    levels of its samples); the closed-loop metrics and the live monitor's judgement both use it."""
    return not bool(np.any(np.asarray(level) == FULL))


def ineffective_switches(mode, level, start: int = 0) -> int:
    """Adverse episodes during which no full ventilation occurs (the switch did not pay off)."""
    level = np.asarray(level)
    return sum(1 for a, b in adverse_episodes(mode, start) if ineffective_episode(level[a:b]))


def late_events(level, lam, start: int = 0) -> int:
    """Full-ventilation events whose onset has lam < 1 (the adverse controller not fully active)."""
    lam = np.asarray(lam)
    return sum(1 for a, _ in full_events(level, start) if lam[a] < 1.0 - 1e-9)


def missed_events(level, mode, start: int = 0) -> int:
    """Full-ventilation events with no adverse command at any sample of the event."""
    mode = np.asarray(mode)
    return sum(1 for a, b in full_events(level, start) if not np.any(mode[a:b] == 1))


def lead_lag(mode, level, rate: float, start: int = 0) -> dict:
    """Per full-ventilation event: lead (s) of the switch before the onset, within the same
    ventilation episode; lag (s) of a switch that came only during the event; pre-armed count
    (events entered in adverse mode left over from an earlier episode).
    Returns {"lead": [...], "lag": [...], "prearmed": int}."""
    mode, level = np.asarray(mode), np.asarray(level)
    v_s, _ = runs(level >= 1)
    a_s, _ = runs(mode == 1)
    lead, lag, prearmed = [], [], 0
    for on, end in full_events(level, start):
        v0 = v_s[np.searchsorted(v_s, on, side="right") - 1]   # start of the ventilation episode
        if mode[on] == 1:
            sw = a_s[np.searchsorted(a_s, on, side="right") - 1]   # the adverse episode holding the onset
            if sw >= v0:
                lead.append((on - sw) / rate)
            else:
                prearmed += 1
        else:
            later = a_s[(a_s > on) & (a_s < end)]
            if len(later):
                lag.append((later[0] - on) / rate)
    return {"lead": lead, "lag": lag, "prearmed": prearmed}


def grouped_runs(mask, group=None) -> list[tuple[int, int]]:
    """Maximal runs of True that never cross a change of `group` (a stream id: rows of different
    conditions or seas are not neighbours)."""
    mask = np.asarray(mask, bool)
    if group is None:
        s, e = runs(mask)
        return list(zip(s.tolist(), e.tolist()))
    g = np.asarray(group)
    cut = np.flatnonzero(g[1:] != g[:-1]) + 1
    out = []
    for a, b in zip(np.r_[0, cut], np.r_[cut, len(mask)]):
        s, e = runs(mask[a:b])
        out += [(int(a + x), int(a + y)) for x, y in zip(s, e)]
    return out


def percentiles(values, qs=(50, 90, 99)) -> dict | None:
    """{"n", "p50", ..., "max"} of a sample of values (None if empty)."""
    a = np.asarray(values, float)
    if a.size == 0:
        return None
    out = {"n": int(a.size)}
    out.update({f"p{q:g}": float(np.percentile(a, q)) for q in qs})
    out["max"] = float(a.max())
    return out


class Histogram:
    """Bounded-memory distribution of positive values (latencies in us): log-spaced bins, so
    `add` is O(1) and memory does not grow over a voyage. Relative resolution `1 / per_decade`
    decades (~2 % at 128 bins per decade); values below `lo` or above `hi` land in the end bins.

    Kept instead of the `hdrhistogram` package (issue 21 item 7), because it is measurably better for
    the monitor: 200,000 log-normal latencies cost 183 ns each here (the monitor adds them in numpy
    blocks of 1024) and 795 ns through `add`, against 7,000 ns through hdrhistogram 0.10.8's
    `record_value` (pure Python, one call per value, no batch API): at 40 thrusters x 1 kHz that is
    0.3 s of CPU per second. Both put p50 / p99 within 2 % of the exact values (measured 2026-12-18)."""

    def __init__(self, lo: float = 1.0, hi: float = 1e8, per_decade: int = 128):
        self.lo, self.per = float(lo), int(per_decade)
        self.nbins = int(math.ceil(math.log10(hi / lo) * per_decade)) + 1
        self.counts = [0] * self.nbins
        self.n, self.max = 0, -math.inf
        self._log_lo = math.log10(lo)

    def add(self, v: float) -> None:
        if not v == v:      # NaN: not a latency
            return
        self.n += 1
        if v > self.max:
            self.max = v
        k = 0 if v <= self.lo else int((math.log10(v) - self._log_lo) * self.per)
        self.counts[k if k < self.nbins else self.nbins - 1] += 1

    def percentile(self, q: float) -> float:
        """Upper edge of the bin holding the q-th percentile (NaN if empty)."""
        if self.n == 0:
            return math.nan
        rank, acc = q / 100.0 * self.n, 0
        for k, c in enumerate(self.counts):
            acc += c
            if acc >= rank and c:
                return min(self.lo * 10 ** ((k + 1) / self.per), self.max)
        return self.max

    def bins(self) -> dict:
        """The non-empty bins, for a CDF plot: {"upper_edges": [...], "counts": [...]} (same units as add)."""
        ks = [k for k, c in enumerate(self.counts) if c]
        return {"upper_edges": [self.lo * 10 ** ((k + 1) / self.per) for k in ks], "counts": [self.counts[k] for k in ks]}

    def merge(self, other: "Histogram") -> None:
        """Add another histogram of the same bins (several thrusters into one)."""
        if (other.lo, other.per, other.nbins) != (self.lo, self.per, self.nbins):
            raise ValueError("Histogram.merge: different bins")
        self.counts = [a + b for a, b in zip(self.counts, other.counts)]
        self.n += other.n
        self.max = max(self.max, other.max)

    def summary(self, qs=(50, 90, 99)) -> dict | None:
        if self.n == 0:
            return None
        out = {"n": self.n}
        out.update({f"p{q:g}": self.percentile(q) for q in qs})
        out["max"] = self.max
        return out
