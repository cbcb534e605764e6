"""A thruster's score against the simulator's truth (`TruthScoring`, a part of propvent.monitor.thruster.Monitor):
truth messages fill the true-state rings beside the predicted ones (accuracy from the stream's first
sample, a warm-up sample counted as no decision) and judge each adverse episode (ineffective: no full
ventilation in it). Truth is simulation only; nothing here feeds back into a decision."""
from __future__ import annotations

import numpy as np

from ..core import wire
from ..core.constants import WARMING, state_known_at_once
from ..core.series import ineffective_episode

STATE_OF_LEVEL = np.array([state_known_at_once(lv) for lv in range(3)], np.int8)   # level -> state (0 = pending)


class TruthScoring:
    """Monitor's truth: `on_truth(payload)`, the episodes of adverse mode and their judgement. Uses the
    Monitor's rings (pred, truth, level), counts and stream state."""

    # --- ineffective switches: adverse episodes with no full ventilation in truth ---------------------
    def close_episode(self, off: int | None = None) -> None:
        if getattr(self, "adverse_on", None) is not None:
            self.episodes.append((self.adverse_on, (self.newest + 1) if off is None else off, self.plant_sid))
            self.adverse_on = None

    def _judge_episodes(self, final=False) -> None:
        while self.episodes:
            on, off, sid = self.episodes[0]
            if sid == self.plant_sid and not final and self.truth_newest < off - 1:
                return   # truth has not covered the episode yet
            self.episodes.popleft()
            if sid != self.plant_sid or on < self.newest - self.H + 1:
                continue   # its stream ended or it left the window: not judged
            lv = self.level[np.arange(on, off) % self.H]
            self.episodes_judged += 1
            self.ineffective += ineffective_episode(lv)
            if self.recorder is not None:
                self._log_judgement(on, off, lv)

    # --- truth (simulation only) -----------------------------------------------------------------
    def on_truth(self, payload: bytes) -> None:
        try:
            t = wire.decode_truth(payload)
        except wire.WireError as e:
            self._bad("truth_bad", f"truth: {e}")
            return
        if self.newest < 0:
            self.counts["truth_early"] += 1   # before the first samples of a stream (reconnects): not hostile
            return
        if t.sid != self.plant_sid:
            self._bad("truth_bad", f"truth of stream {t.sid}, not of the current stream {self.plant_sid}")
            return
        self.counts["truth_messages"] += 1
        lo, hi = max(0, self.newest - self.H + 1), self.newest
        if t.n:
            a, b = max(t.seq, lo), min(t.seq + t.n - 1, hi)
            if t.seq + t.n - 1 > hi + self.jump_slack:
                self._bad("truth_bad", f"truth for samples {t.seq}..{t.seq + t.n - 1} not received (newest {hi})")
                return
            if a <= b:
                off = a - t.seq
                lv = t.level[off:off + b - a + 1]
                self._set_truth(a, b, STATE_OF_LEVEL[lv], lv)
                self.truth_newest = max(self.truth_newest, b)
            if self.recorder is not None:
                self._log_truth(t, lo)
        budget = self.max_resolve   # samples one truth message may resolve: bounded work per message
        for a0, b0, st in t.resolve:
            if b0 > hi + self.jump_slack or b0 - a0 + 1 > budget:
                self._bad("truth_bad", f"resolve {a0}..{b0} beyond the samples held (newest {hi})")
                return
            a, b = max(a0, lo), min(b0, hi)
            if self.recorder is not None and b0 >= lo:
                self._log_resolve(max(a0, lo), b0, st, a0, b0, max(hi, t.seq + t.n - 1))
            if a > b:
                continue
            budget -= b - a + 1
            self._set_truth(a, b, np.full(b - a + 1, st, np.int8), None)
        self._judge_episodes()

    def _set_truth(self, a, b, st, lv):
        idx = np.arange(a, b + 1) % self.H
        if lv is not None:
            self.level[idx] = lv
        new = (st > 0) & (self.truth[idx] == 0)
        pred = self.pred[idx]
        counted = new & (pred > 0)
        p, t = pred[counted], st[counted]
        self.acc_n += int(counted.sum())
        # a warm-up sample is no decision: right where the drive should stay normal (truth 1 or 4)
        self.acc_ok += int(((p == t) | ((p == WARMING) & ((t == 1) | (t == 4)))).sum())
        self.warm_n += int((p == WARMING).sum())
        self.truth[idx] = np.where(new, st, self.truth[idx])
