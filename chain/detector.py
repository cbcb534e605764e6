"""The one detection loop: decoded samples -> features -> class probabilities -> states -> drive modes.

`Detector` is one thruster's loop: its row of a `PipelineBank` (the thrusters of one process, or the
conditions of one closed-loop run, share one bank), the classifier, the horizon trigger and the
switching strategy (made once; every stream starts from a fresh copy). Both drivers run it and
nothing else: the live monitor (monitor/thruster.py: one Detector per thruster and model chain,
around it the stream guard, scoring, recording and publishing) and the closed-loop evaluation
(training/closed_loop.py: one per condition). No transport, no simulator.

- `step_block(detectors, ts, i_abc, speed_rpm, mode, ...) -> Step(features, probabilities, states,
  modes)`: n samples of the detectors of one bank as one block (one bank pass, one classifier
  matrix), then each detector's strategy sample by sample;
- `features_block` and `Detector.decide`: the same two halves, for a caller that handles a
  detector's failure alone (the live monitor's `handle_items`);
- `Detector.one`: one sample on the per-sample path (plain floats, no numpy), bit-for-bit the block
  path's numbers (chain/pipeline.py; tests/test_monitor.py, tests/test_pipeline.py);
- `backed_up`: two detectors on one stream, the MRU model's and the drive-only one's: the first's
  decision where it has one, else the second's (a shorter warm-up; it goes on through an MRU dropout).

States are the classifier's most probable (1..4), WARMING (5) while the strategy warms up (no
decision: propvent.chain.strategy.WarmingUp), or given by the caller (the oracle's true states).
"""
from __future__ import annotations

import copy
import time
from typing import NamedTuple

import numpy as np

from ..core.constants import WARMING
from .pipeline import NO_MRU, PipelineBank, PipelineSettings
from .strategy import make_strategy

STAGES = ("features", "classifier")     # what the detector times itself (into its stage_ns)


class Step(NamedTuple):
    """One block of a group of detectors: features (g, n, F) (None without a pipeline), probabilities
    (g, n, C) (None without a classifier), and per detector its n states and n modes (lists)."""
    features: np.ndarray | None
    probabilities: np.ndarray | None
    states: list
    modes: list


class Detector:
    """One thruster's features -> classifier -> strategy loop.

    strategy: a propvent.chain.strategy name; settings: the pipeline's (default: the bank's, else the
    configured ones); classifier: a propvent.chain.classifier.Classifier of the 4 states (None: a strategy
    that needs none, e.g. observer, oracle); trigger: (Classifier, threshold) of the horizon strategy;
    bank, row: the PipelineBank this thruster's filters are row `row` of (None: no features, a
    strategy that acts on given states only); strategy_cfg, plant_params: for make_strategy (default
    configs/strategy.toml, configs/plant.toml). stage_ns: a dict the pipeline and classifier time is
    added to ("features", "classifier", ns; the live monitor passes its own)."""

    def __init__(self, strategy: str, settings: PipelineSettings | None = None, classifier=None, trigger=None,
                 bank: PipelineBank | None = None, row: int = 0, *, strategy_cfg=None, plant_params=None,
                 stage_ns: dict | None = None, name: str = ""):
        self.settings = settings or (bank.settings if bank is not None else PipelineSettings.from_config())
        if bank is not None and bank.settings != self.settings:
            raise ValueError(f"{name}: the pipeline bank was built with other settings than the model's")
        self.bank, self.row = bank, int(row)
        if bank is not None and not 0 <= self.row < bank.K:
            raise ValueError(f"{name}: row {row} is not in a bank of {bank.K} thrusters")
        self.classifier, self.trigger = classifier, trigger
        self.strategy_name = strategy
        self.stage_ns = stage_ns if stage_ns is not None else dict.fromkeys(STAGES, 0)
        # made once: a stream reset copies it (and resets this row of the bank: the filters were designed
        # once, with the bank), so a reset never stalls the live loop
        self.fresh = make_strategy(strategy, strategy_cfg, plant_params, self.settings, trigger)
        self.reset()

    def reset(self) -> None:
        """A new stream: filters and strategy start afresh (the strategy warms up from its first sample)."""
        if self.bank is not None:
            self.bank.reset(self.row)
        self.strategy = copy.deepcopy(self.fresh)
        self.warming = False       # whether the last decided block was (partly) in the warm-up
        self._restart = False

    def gap(self) -> None:
        """Samples were lost: the strategy warms up again from the next decided sample (the filters go on)."""
        self._restart = True

    def one(self, i_abc, speed_rpm: float, mode, mru=NO_MRU):
        """One sample on the per-sample path -> ([features], [raw RMS], [probabilities] or None), lists of one."""
        ta = time.perf_counter_ns()
        FS = [self.bank.update(self.row, i_abc, speed_rpm, mode, mru)]
        RMS = (self.bank.last_value("i_rms_raw"),)
        tb = time.perf_counter_ns()
        PS = [self.classifier.predict_proba_one(FS[0])] if self.classifier is not None else None
        self.stage_ns["features"] += tb - ta
        self.stage_ns["classifier"] += time.perf_counter_ns() - tb
        return FS, RMS, PS

    def decide(self, ts, FS=None, PS=None, states=None) -> tuple[list, list]:
        """The strategy on n samples in order at times ts [s]: their feature rows FS (None: no
        features), probabilities PS (their most probable state), or the states themselves (the
        oracle's; with neither, 1) -> (states, modes), lists of n."""
        n = len(ts)
        if states is None:
            states = [p.index(max(p)) + 1 for p in PS] if PS is not None else [1] * n
        strat = self.strategy
        warming = getattr(strat, "warming", None)
        if warming is not None:
            if self._restart:                   # the first sample after a gap: the features restart
                strat.restart(ts[0])
                self._restart = False
            self.warming = warming(ts[0])       # no decision before the features are valid
            if self.warming:
                states = [WARMING if warming(t) else s for t, s in zip(ts, states)]
        update = strat.update
        if FS is None:
            modes = [update(ts[j], states[j], None) for j in range(n)]
        else:
            modes = [update(ts[j], states[j], FS[j]) for j in range(n)]
        return states, modes


def backed_up(primary: tuple, backup: tuple | None) -> tuple[list, list]:
    """(states, modes) of n samples from two detectors of one stream: the primary's (the MRU model's)
    where it decided, the backup's (the drive-only model's) where the primary was still warming up
    (WARMING). The drive-only model's warm-up is the shorter (its features' windows: 4.5 s against the
    MRU forecaster's 12.5 s, configs/pipeline.toml), so the drive is served from then on; both warming:
    WARMING and the backup's mode, the fallback. backup None: the primary's alone."""
    if backup is None:
        return primary
    (ps, pm), (bs, bm) = primary, backup
    if WARMING not in ps:
        return ps, pm
    take = [p == WARMING for p in ps]
    return ([b if t else p for t, p, b in zip(take, ps, bs)], [b if t else p for t, p, b in zip(take, pm, bm)])


def features_block(dets: list, i_abc, speed_rpm, mode, mru=None, extra=(), classify: bool = True):
    """n samples each of the detectors `dets` (distinct rows of one bank, one classifier) as one block:
    i_abc (g, n, 3) [A], speed_rpm (g, n) [rpm], mode (g, n), mru (g, n, 2) or None -> (F (g, n, F +
    len(extra)) features then the `extra` signals, P (g, n, C) probabilities of the features or None).
    The block's time is shared out equally among the detectors."""
    ta = time.perf_counter_ns()
    first = dets[0]
    rows = [d.row for d in dets]
    F = first.bank.update_block(i_abc, speed_rpm, mode, rows=None if rows == list(range(first.bank.K)) else rows,
                                extra=extra, mru=mru)
    tb = time.perf_counter_ns()
    P = None
    g, n, nf = F.shape
    if classify and first.classifier is not None:
        k = nf - len(extra)
        P = first.classifier.predict_proba((F[:, :, :k] if extra else F).reshape(g * n, k)).reshape(g, n, -1)
    tc = time.perf_counter_ns()
    for d in dets:
        d.stage_ns["features"] += (tb - ta) // g
        d.stage_ns["classifier"] += (tc - tb) // g
    return F, P


def step_block(dets: list, ts, i_abc=None, speed_rpm=None, mode=None, mru=None, states=None) -> Step:
    """One block of n samples of the detectors `dets` (one bank, one classifier, one time base ts of n
    times [s]): `features_block`, then each detector's `decide`. states (g lists of n): the states to
    act on instead of the classifier's (the oracle; its detectors have no bank: no samples needed)."""
    F = P = None
    if dets[0].bank is not None:
        F, P = features_block(dets, i_abc, speed_rpm, mode, mru)
    if states is None and P is not None:
        states = (P.argmax(axis=2) + 1).tolist()
    FS = F.tolist() if F is not None else None
    out_states, out_modes = [], []
    for c, d in enumerate(dets):
        st, md = d.decide(ts, FS[c] if FS is not None else None, None, states[c] if states is not None else None)
        out_states.append(st)
        out_modes.append(md)
    return Step(F, P, out_states, out_modes)
