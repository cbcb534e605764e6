"""A thruster's recording (`ThrusterRecording`, a part of propvent.monitor.thruster.Monitor): the dense series
in batches of LOG_BATCH rows, the predicted and true state lanes, the events (ventilation onsets,
each episode's outcome, every switch and whether it was justified, plant fail-safes), the bad-input
counts per second and the final summary, on the recorder's three timelines (docs/recordings.md).
Everything here only writes to the recorder: nothing feeds back into a decision."""
from __future__ import annotations

import time

import numpy as np

from ..core.constants import FULL, STATE_SHORT
from ..chain.features import forecast_names
from .stream_guard import BAD
from .thruster_truth import STATE_OF_LEVEL

LOG_BATCH = 100  # samples per Recorder.log_rows call
# one buffer row per logged sample: seq, sim_time, the monitor's CLOCK_MONOTONIC when it processed the sample
# (ns as float64: exact below 2^53 ns, 104 days of uptime; turned into the wall_time timeline at flush), then the series
LOG_COLUMNS = ("seq", "sim_time", "mono_ns", "signals/i_a", "signals/i_b", "signals/i_c", "signals/speed_rpm", "features/omega",
               "features/domega", "features/i_rms_raw", "features/i_rms", "features/di_rms", "state/p/1", "state/p/2",
               "state/p/3", "state/p/4", "state/predicted", "commands/mode", "latency/end_to_end_us")


class ThrusterRecording:
    """Monitor's recording; `attach_recorder` turns it on (without a recorder every method is idle)."""

    def _init_recording(self, entity: str) -> None:
        self.recorder = None
        # the h/R forecaster's outputs, when the model has one, beside the true h/R (issue 19 item 3)
        self._fc_horizons = list(self.settings.forecast["horizons"]) if self.settings.forecast else []
        self._fc_names = forecast_names(self._fc_horizons)                  # features hR_fc<h>
        self._fc_keys = [f"submergence/{n}" for n in self._fc_names]
        self._fc_of = (None, [])            # (settings, feature indices of the forecasts) of the running chain
        self._buf = np.empty((LOG_BATCH, len(LOG_COLUMNS) + len(self._fc_keys)))  # one row per sample, flushed in batches
        self._nbuf = 0
        self._tbuf = {"seq": [], "t": [], "wall": [], "state": [], "level": [], "beta_T": [], "h_over_R": []}   # truth rows
        self._rbuf = {"seq": [], "t": [], "wall": [], "state": []}     # resolved true states (arrays)
        self._lanes: list = []              # predicted state changes (seq, t_sim, mono_ns, state)
        self._switch_at: dict = {}          # adverse switch seq -> (t_sim, wall_ns, switch number), until judged
        self._last_proc = (0, time.monotonic_ns())   # (seq, mono_ns) of the newest sample processed
        self.entity = entity
        self._bad_logged = dict.fromkeys(BAD, 0)     # counts already written to Rerun

    def _record_samples(self, m, states, modes, FS, RMS, PS, lats, tn) -> None:
        """The samples of one decided message: state changes always, every log_every-th sample's row."""
        seq0, dt = m.seq, m.period_ns * 1e-9
        fci = self._forecast_index()
        for j, (a, b, c, w) in enumerate(m.rows):
            seq, state, feats, p, mode = seq0 + j, states[j], FS[j], PS[j], modes[j]
            t_sim = m.t_sim + j * dt
            if state != self._lane_state:        # state changes always, whatever the decimation
                if not self._lane_state:
                    self._lanes.append((seq, t_sim, tn, 0))   # a stream's first sample: the mode lane too
                self._lane_state = state
                self._lanes.append((seq, t_sim, tn, state))
            if seq % self.log_every == 0:
                self._buf[self._nbuf] = (seq, t_sim, tn, a, b, c, w, feats[0], feats[1], RMS[j], feats[2],
                                         feats[3], p[0], p[1], p[2], p[3], state, 1.0 if mode == "adverse" else 0.0,
                                         lats[j], *[feats[i] if i >= 0 else np.nan for i in fci])
                self._nbuf += 1
                if self._nbuf == LOG_BATCH:
                    self.flush_log()
        self._last_proc = (seq0 + m.n - 1, tn)

    def _forecast_index(self) -> list:
        """Where the running chain's features hold the forecasts this recording logs (-1: not in them)."""
        if self._fc_of[0] is not self.settings:
            names = list(self.settings.feature_names)
            self._fc_of = (self.settings, [names.index(n) if n in names else -1 for n in self._fc_names])
        return self._fc_of[1]

    def attach_recorder(self, recorder, entity: str | None = None) -> None:
        """Log this thruster to `recorder` under `entity` (default self.entity: "<vessel>/<thruster>"):
        the static series styles (names, one colour per state) are sent now, once."""
        from .recording_layout import series_styles
        self.recorder = recorder
        if entity is not None:
            self.entity = entity
        self._keys = {}
        for key, arch in series_styles(self._fc_horizons).items():
            recorder.log_static(self._key(key), arch)

    def _key(self, key: str) -> str:
        k = self._keys.get(key)
        if k is None:
            k = self._keys[key] = f"{self.entity.strip('/')}/{key}" if self.entity.strip("/") else key
        return k

    def _wall(self, seq) -> np.ndarray | int:
        """Wall clock (UTC ns) when the monitor processed sample(s) `seq`: from the newest processed
        sample, back or ahead at the sample rate (truth arrives within a message or two of its samples)."""
        s0, mono = self._last_proc
        base = time.time_ns() - time.monotonic_ns() + mono
        return (base + (np.asarray(seq, np.int64) - s0) * (1e9 / self.rate)).astype(np.int64) \
            if np.ndim(seq) else int(base + (int(seq) - s0) * 1e9 / self.rate)

    def _event(self, seq: int, t_sim: float, text: str, level: str = "INFO", wall: int | None = None,
               path: str = "events") -> None:
        self.recorder.log_event(int(seq), float(t_sim), self._key(path), text, level,
                                wall_ns=self._wall(seq) if wall is None else wall)

    def _log_command(self, mode, state, seq, t_sim, switch, on) -> None:
        n = self.counts["commands"]
        wall = time.time_ns()
        if not switch:
            self._event(seq, t_sim, f"command {n}: {mode} again (the plant's samples still show the other mode)",
                        wall=wall, path="commands/events")
            return
        if mode == "adverse":
            self._switch_at[seq] = (t_sim, wall, self.switches)
            text = f"switch {self.switches} to adverse (command {n}): predicted state {state} {STATE_SHORT[state]}"
        else:
            held = f" after {(seq - on) / self.rate:.2f} s in adverse" if on is not None else ""
            text = f"switch back to normal (command {n}){held}: predicted state {state} {STATE_SHORT[state]}"
        self._event(seq, t_sim, text, "WARN" if mode == "adverse" else "INFO", wall=wall)
        self.recorder.log_states(self._key("lanes/mode"), seq, t_sim, [mode], wall_ns=wall)

    def _log_judgement(self, on: int, off: int, lv: np.ndarray) -> None:
        """An adverse episode was judged against the truth: the switch that opened it is flagged
        "ineffective" (no full ventilation before the switch back), at the switch's own sample."""
        t_sim, wall, k = self._switch_at.pop(on, (on / self.rate, None, "?"))
        span = f"seq {on}..{off - 1}, {(off - on) / self.rate:.2f} s"
        if (lv == FULL).any():
            first = on + int(np.argmax(lv == FULL))
            self._event(on, t_sim, f"switch {k} to adverse: justified, full ventilation at seq {first} "
                                   f"in its adverse episode ({span})", wall=wall)
        else:
            self._event(on, t_sim, f"switch {k} to adverse: ineffective, no full ventilation in its adverse "
                                   f"episode ({span})", "WARN", wall=wall)

    def _log_truth(self, t, lo) -> None:
        """Truth message t, its samples from lo on (the oldest held; samples a message or two ahead of the
        newest received are recorded too: truth and motor samples travel on two keys): the dense rows
        (every log_every-th sample), the ventilation onset/end events and the true-state lane."""
        a, b = max(t.seq, lo), t.seq + t.n - 1
        if a > b:
            return
        off = a - t.seq
        lv = t.level[off:]
        beta = t.values[off:, 1]
        dt = t.period_ns * 1e-9
        t0 = t.t_sim + off * dt
        prev = self._truth_prev[1] if self._truth_prev[0] == a - 1 else -1   # level of a-1 (-1: unknown)
        self._truth_prev = (b, int(lv[-1]))
        seqs = np.arange(a, b + 1)
        ts = t0 + (seqs - a) * dt
        keep = seqs % self.log_every == 0
        if keep.any():
            st = STATE_OF_LEVEL[lv[keep]].astype(float)
            st[st == 0] = np.nan                     # partial: the true state comes with its resolve entry
            tb = self._tbuf
            tb["seq"].append(seqs[keep])
            tb["t"].append(ts[keep])
            tb["wall"].append(self._wall(seqs[keep]))
            tb["state"].append(st)
            tb["level"].append(lv[keep].astype(float))
            tb["beta_T"].append(np.asarray(beta, float)[keep])
            tb["h_over_R"].append(np.asarray(t.values[off:, 0], float)[keep])
            if sum(x.size for x in tb["seq"]) >= 10 * LOG_BATCH:
                self._flush_truth()
        # previous level unknown (the stream's first truth): no transition into the first sample, which
        # only starts the lane (and says so when the stream starts ventilated)
        full = np.concatenate(([prev if prev >= 0 else lv[0]], lv)).astype(np.int8)
        idx = np.flatnonzero(full[1:] != full[:-1])
        if prev < 0:
            if lv[0] != 1 and (not idx.size or idx[0] != 0):
                idx = np.concatenate(([0], idx))      # the stream's first known true state, for the lane
            if lv[0] != 0:
                self._event(a, ts[0], f"stream starts ventilated (true level {int(lv[0])}, beta_T {float(beta[0]):.3f})",
                            "WARN" if lv[0] == 2 else "INFO")
        ev_seq, ev_t, ev_text, ev_level, lane_seq, lane_t, lane_st = [], [], [], [], [], [], []
        for q in idx.tolist():
            old, new = int(full[q]), int(full[q + 1])
            s = a + q
            if new != 1:                           # levels none / full give the true state at once
                lane_seq.append(s)
                lane_t.append(ts[q])
                lane_st.append(int(STATE_OF_LEVEL[new]))
            if old == new:
                continue
            text = {(0, 1): "partial ventilation onset", (0, 2): "full ventilation onset",
                    (1, 2): "full ventilation onset", (2, 1): "full ventilation ends: partial again",
                    (1, 0): "ventilation ends", (2, 0): "ventilation ends"}[(old, new)]
            ev_seq.append(s)
            ev_t.append(ts[q])
            ev_text.append(f"{text} (true level {old} -> {new}, beta_T {float(beta[q]):.3f})")
            ev_level.append("WARN" if new == 2 else "INFO")
        if ev_seq:
            self.recorder.log_events(self._key("events"), ev_seq, ev_t, ev_text, ev_level, wall_ns=self._wall(ev_seq))
        if lane_seq:
            self.recorder.log_states(self._key("lanes/truth"), lane_seq, lane_t, lane_st, wall_ns=self._wall(lane_seq))

    def _log_resolve(self, a, b, st, a0, b0, hi) -> None:
        """A resolve entry: partial samples a0..b0 (held: a..b) turned out state st (2: full followed, 4: not)."""
        k = self.log_every
        seqs = np.arange(-(-a // k) * k, b + 1, k)     # the recorded samples (multiples of k) in a..b
        if seqs.size:
            rb = self._rbuf
            rb["seq"].append(seqs)
            rb["t"].append(seqs / self.rate)
            rb["wall"].append(self._wall(seqs))
            rb["state"].append(np.full(seqs.size, float(st)))
            if sum(x.size for x in rb["seq"]) >= 10 * LOG_BATCH:
                self._flush_truth()
        outcome = {2: "became full", 4: "did not become full"}.get(int(st), "resolved")
        at = min(b0 + 1, hi)
        self._event(at, at / self.rate, f"partial ventilation seq {a0}..{b0} ({(b0 - a0 + 1) / self.rate:.2f} s) "
                                        f"{outcome}: true state {st} {STATE_SHORT.get(int(st), '?')}",
                    "WARN" if st == 2 else "INFO")
        self.recorder.log_states(self._key("lanes/truth"), a, a / self.rate, [int(st)], wall_ns=self._wall(a))

    def _flush_truth(self) -> None:
        for buf, cols in ((self._tbuf, (("state", "state/truth"), ("level", "truth/level"), ("beta_T", "truth/beta_T"),
                                        ("h_over_R", "submergence/true"))),
                          (self._rbuf, (("state", "state/truth"),))):
            if buf["seq"]:
                cat = {k: np.concatenate(v) for k, v in buf.items()}
                self.recorder.log_rows(cat["seq"], cat["t"], {self._key(key): cat[k] for k, key in cols},
                                       wall_ns=cat["wall"])
                for v in buf.values():
                    v.clear()

    def _flush_lanes(self) -> None:
        lanes, self._lanes = self._lanes, []
        if not lanes:
            return
        off = time.time_ns() - time.monotonic_ns()
        pred = [r for r in lanes if r[3]]
        for r in lanes:
            if not r[3]:    # a stream's first sample: its drive mode (a new plant starts in normal)
                self.recorder.log_states(self._key("lanes/mode"), r[0], r[1], ["normal"], wall_ns=int(r[2]) + off)
        if pred:
            self.recorder.log_states(self._key("lanes/predicted"), [r[0] for r in pred], [r[1] for r in pred],
                                     [r[3] for r in pred], wall_ns=[int(r[2]) + off for r in pred])

    def flush_log(self):
        if self.recorder is None:
            return
        if self._nbuf:
            b = self._buf[:self._nbuf]
            wall = b[:, 2].astype(np.int64) + (time.time_ns() - time.monotonic_ns())
            self.recorder.log_rows(b[:, 0].astype(np.int64), b[:, 1],
                                   {self._key(k): b[:, j] for j, k in enumerate(LOG_COLUMNS + tuple(self._fc_keys))
                                    if j >= 3}, wall_ns=wall)
            self._nbuf = 0
        self._flush_lanes()
        self._flush_truth()

    def log_final(self, s: dict, recording: str | None) -> None:
        """The thruster's summary as the last event, at its last sample (seq, sim_time, wall clock)."""
        if self.recorder is None:
            return
        self.flush_log()
        seq = self._last_proc[0]      # the last sample processed (a stream that ended was reset: newest -1)
        acc = s.get("accuracy_vs_truth")
        c = s["counts"]
        text = (f"summary: {c['samples']} samples ({c['lost']} lost, {s['bad']} bad), accuracy vs truth "
                + (f"{acc:.3f} over {s['samples_with_truth']} samples" if acc is not None else "n/a")
                + f", {s['switches']} switches to adverse ({'n/a' if s['ineffective_switches'] is None else s['ineffective_switches']}"
                  f" ineffective), "
                  f"{c['commands']} commands, latency p50 {s['latency_us']['p50']:.0f} us p99 {s['latency_us']['p99']:.0f} us"
                + (f"; recording {recording}" if recording else ""))
        self._event(seq, seq / self.rate, text, wall=time.time_ns())

    def log_bad_counts(self) -> None:
        """Bad messages since the last call, per kind, as one row (called once per second)."""
        new = {k: self.counts[k] - self._bad_logged[k] for k in BAD}
        if self.recorder is None or not any(new.values()):
            self._bad_logged = {k: self.counts[k] for k in BAD}
            return
        self._bad_logged = {k: self.counts[k] for k in BAD}
        seq = max(self.newest, self._last_proc[0], 0)     # a reset stream has newest -1: its last sample then
        self.recorder.log_rows(seq, seq / self.rate, {self._key(f"input/bad/{k}"): float(v) for k, v in new.items()},
                               wall_ns=time.time_ns())
