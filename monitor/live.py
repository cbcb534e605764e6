"""`propvent monitor`: the live monitor beside the plant (or a drive), over Zenoh, run as a service.

Receives motor messages in its own loop, judges each against its stream, runs the same
FeaturePipeline as training, the classifier and the switching strategy per sample, publishes
commands on .../cmd, its state on .../state and a heartbeat on .../heartbeat, declares a liveliness
token, and logs to Rerun in batches (segmented files).

Hostile input changes nothing (docs/wire.md, "What a receiver does"):
- every field is bounded by core.wire before use; a bad message is counted by kind and skipped;
  an unexpected error while handling one message is counted ("errors") and logged, and the loop
  goes on;
- a stream is its plant incarnation's random id (sid). Only a new sid, accepted once the current
  stream has been silent for `stream_silence`, resets a thruster's filters; a new sid while the
  current stream flows is "foreign_stream". Within a stream a sequence number is judged against the
  newest accepted one: not newer is "replayed", further ahead than the monitor's own elapsed time
  allows is "far_jump"; neither resets anything or changes "lost";
- truth and resolve ranges are clipped to the samples the monitor holds (ring buffers);
- bad messages reach Rerun as counts per second (`input/bad/<kind>`), never one event each;
- a command is only ever caused by a sample that was accepted.

Service: the monitor outlives the plant and the router (Zenoh reconnects; a silent stream resets
its thruster, which then waits), stops only on SIGINT/SIGTERM or --duration, and then flushes its
recording. A status line every `status_every` s; a human summary at the end (--json FILE: also as JSON; --json -: one JSON line instead).

Two ways to receive (configs/runtime.toml [monitor] receive, or --receive):
- "block": Zenoh callbacks only queue the bytes and the loop waits on that queue; CPU in proportion
  to the load (cold caches after each sleep, docs/results.md "Real time: latency, throughput and the simulator").
- "spin": the loop polls Zenoh's FIFO channels without sleeping: the shortest latency, one busy core.
"""
from __future__ import annotations

import array
import collections
import gc
import json
import logging
import math
import os
import queue
import signal
import threading
import time
from pathlib import Path

import numpy as np

from core.constants import FULL, MODES, STATE_SHORT, WARMING, state_known_at_once
from core.series import Histogram, ineffective_episode
from monitor.classifier import Classifier
from monitor.detector import Detector, features_block
from monitor.model_file import check_pipeline, check_trigger, load_model, settings_for, shipped_name
from monitor.pipeline import PipelineBank, PipelineSettings
from monitor.stream_guard import FloodBudget, StreamGuard
from core import config, net, wire

log = logging.getLogger("propvent.monitor")
STAGES = ("decode", "features", "classifier", "strategy", "publish", "logging")
LOG_BATCH = 100  # samples per Recorder.log_rows call
# one buffer row per logged sample: seq, sim_time, the monitor's CLOCK_MONOTONIC when it processed the sample
# (ns as float64: exact below 2^53 ns, 104 days of uptime; turned into the wall_time timeline at flush), then the series
LOG_COLUMNS = ("seq", "sim_time", "mono_ns", "signals/i_a", "signals/i_b", "signals/i_c", "signals/speed_rpm", "features/omega",
               "features/domega", "features/i_rms_raw", "features/i_rms", "features/di_rms", "state/p/1", "state/p/2",
               "state/p/3", "state/p/4", "state/predicted", "commands/mode", "latency/end_to_end_us")
BAD = ("malformed", "nan", "out_of_range", "replayed", "far_jump", "foreign_stream", "missing_input", "truth_bad",
       "errors", "suspect", "flooded", "wrong_rate")    # suspect, flooded, wrong_rate: monitor/stream_guard.py
_KNOWN = np.array([state_known_at_once(lv) for lv in range(3)], np.int8)   # level -> state (0 = pending)


def ring_write(ring: array.array, k0: int, values: bytes) -> None:
    """values into the int8 ring from index k0 on, wrapping at its end (len(values) <= len(ring))."""
    n, H = len(values), len(ring)
    if k0 + n <= H:
        ring[k0:k0 + n] = array.array("b", values)
    else:
        ring[k0:] = array.array("b", values[:H - k0])
        ring[:k0 + n - H] = array.array("b", values[H - k0:])


class Chain:
    """One model set a monitor process can run: the states model, the pipeline settings of its feature
    set, for the horizon strategy the trigger of the same feature set, and (after `build`) their
    classifiers and one bank of filters with a row per thruster. Checked at construction (before any
    network I/O); `build` compiles the classifiers (~10-30 s once per new model)."""

    def __init__(self, model, strategy: str, capacity: int, trigger_model=None):
        self.booster, self.manifest, self.model_path = load_model(model)    # model None: the shipped drive model
        self.settings = settings_for(self.manifest)
        self.needs_mru = "acc_z_stern" in self.settings.inputs
        self.trigger_booster = self.threshold = self.trigger_path = None
        if strategy == "horizon":    # the trigger model of the same feature set
            self.trigger_path = trigger_model or shipped_name("horizon", self.settings.variant)
            self.trigger_booster, self.threshold, _ = check_trigger(self.trigger_path, self.settings)
        self.capacity = max(1, int(capacity))
        self.classifier = self.trigger = self.bank = None

    @property
    def loaded(self) -> tuple:
        """(booster, manifest, path): what a Monitor takes instead of reading the model again."""
        return self.booster, self.manifest, self.model_path

    def build(self) -> "Chain":
        self.classifier = Classifier(self.booster)
        if self.trigger_booster is not None:
            self.trigger = (Classifier(self.trigger_booster), self.threshold)
        self.bank = PipelineBank(self.settings, self.capacity)
        self.settings.warmup_seconds       # the filter design behind it, cached for every Monitor
        return self


def stream_chains(strategy: str, capacity: int) -> dict:
    """The monitor without --model: the model its stream supports, "mru" (configs/training.toml
    [default_model] with_mru) when the stream carries the MRU channel, "drive" ([default_model] name)
    otherwise; each with the trigger of its feature set."""
    return {"mru": Chain(config.default_model_name(mru=True), strategy, capacity),
            "drive": Chain(None, strategy, capacity)}


def chain_text(chains: dict) -> str:
    """How the model is chosen, for logs and the recording."""
    return (f"by stream: {config.shown(chains['mru'].model_path)} when it carries the MRU channel, else "
            f"{config.shown(chains['drive'].model_path)}")


class Monitor:
    """One thruster's monitor. Transport-free core: `process(payload)` for motor messages,
    `on_truth(payload)` for truth, `tick(now_ns)` for time-driven work; `run()` adds the Zenoh loop."""

    def __init__(self, model_path, strategy="predict", recorder=None, settings: PipelineSettings | None = None,
                 publish_cmd=None, publish_state=None, decimate_state=10, classifier: Classifier | None = None,
                 sid: int | None = None, name: str = "", trigger=None, entity: str | None = None,
                 log_every: int | None = None, bank: PipelineBank | None = None, row: int = 0,
                 chains: dict | None = None):
        """classifier: one already built from the same model (the monitors of one process share it:
        it is stateless between calls), else built here. sid: the monitor incarnation's id (one per
        process, in every command, state and heartbeat). settings: the pipeline's (default: the
        configured settings of the model's own feature set; a model trained with others is refused).
        trigger: (Classifier, threshold) of the horizon strategy (monitor.model_file.load_trigger).
        entity: this thruster's root in the recording ("fantasy/pod1"; default: name). log_every: record every
        k-th sample of the dense series (default configs/runtime.toml [monitor] recording_decimate).
        bank, row: the feature pipeline this thruster's filters live in, as its row `row` (the thrusters
        of one process share one bank, so `features_of` runs their messages as one block); default a
        bank of its own. chains: {"mru": Chain, "drive": Chain}, built (`stream_chains`): the model follows
        the stream (the MRU model while the stream carries the MRU channel; a dropout continues on the
        drive-only model after its warm-up); model_path, settings, classifier, trigger and bank then come
        from the chain in use (the drive one until a stream starts). model_path may be the model already
        read, (booster, manifest, path): checked, not read again (a forked monitor must not: supervisor.py)."""
        self.chains, self.chain = chains, None
        if chains is not None:
            c = chains["drive"]
            model_path, settings, classifier, trigger, bank = c.loaded, c.settings, c.classifier, c.trigger, c.bank
        if isinstance(model_path, tuple):
            booster, self.manifest, self.model_path = model_path
            check_pipeline(self.manifest, settings or settings_for(self.manifest), self.model_path.with_suffix(".json"))
        else:
            booster, self.manifest, self.model_path = load_model(model_path, settings)  # refuses other settings
        self.settings = settings or settings_for(self.manifest)
        self.needs_mru = "acc_z_stern" in self.settings.inputs     # the motion feature set: a stream must carry it
        self.strategy_name = strategy
        self.stage_ns = dict.fromkeys(STAGES, 0)
        # the detection loop (monitor/detector.py): one per model chain, this thruster's row of its bank
        if chains is not None:
            self.detectors = {k: Detector(strategy, c.settings, c.classifier, c.trigger, c.bank, row,
                                          stage_ns=self.stage_ns, name=name) for k, c in chains.items()}
        else:
            self.detectors = {"given": Detector(strategy, self.settings, classifier or Classifier(booster), trigger,
                                                bank if bank is not None else PipelineBank(self.settings, 1), row,
                                                stage_ns=self.stage_ns, name=name)}
        self.det = self.detectors["drive" if chains is not None else "given"]
        self.recorder = None
        self.publish_cmd, self.publish_state = publish_cmd, publish_state
        self.decimate = max(1, int(decimate_state))
        self.sid = sid or wire.new_id()
        self.name = name
        mcfg = config.load("runtime.toml")["monitor"]
        self.fallback = config.load("runtime.toml")["watchdog"]["fallback_mode"]   # the plant's fail-safe mode
        self.rate = float(self.settings.sample_rate)
        self.jump_slack = int(mcfg["jump_slack"])      # truth ranges ahead of the samples (the guard judges motor jumps)
        self.silence_ns = int(float(mcfg["stream_silence"]) * 1e9)
        self.resend_ns = int(float(mcfg["resend_after"]) * 1e9)
        self.bad_log_limit = int(mcfg["bad_log_limit"])
        self.log_every = max(1, int(log_every if log_every is not None else mcfg["recording_decimate"]))
        self.counts = {"samples": 0, "messages": 0, "lost": 0, "gaps": 0, **dict.fromkeys(BAD, 0), "streams": 0,
                       "stream_ends": 0, "commands": 0, "resends": 0, "truth_messages": 0, "truth_early": 0,
                       "contested": 0, "mru_dropouts": 0}
        # evaluation history in rings indexed by seq % H (bounded, O(1) per sample): valid for the
        # window newest - H + 1 .. newest of the current stream
        self.H = int(mcfg["history_samples"])
        self.max_resolve = min(self.H, int(mcfg["max_resolve_samples"]))
        # array.array for the per-sample item writes (a few times cheaper than numpy scalars), numpy
        # views of the same memory for the vectorised truth updates
        self._pred_a, self._truth_a = (array.array("b", bytes(self.H)) for _ in range(2))
        self._level_a = array.array("b", b"\xff" * self.H)
        self.pred = np.frombuffer(self._pred_a, np.int8)     # predicted state (0: none)
        self.truth = np.frombuffer(self._truth_a, np.int8)   # true state (0: not known yet)
        self.level = np.frombuffer(self._level_a, np.int8)   # true ventilation level (-1: not known)
        self.latency = Histogram()
        self._lat = array.array("d")                   # latencies waiting for the histogram
        self.state_counts = [0] * 6     # index: state 1..4, 5 warming up (0 unused)
        self.acc_n = self.acc_ok = 0
        self.warm_n = 0               # samples with truth that fell in a warm-up (counted in acc_n)
        self.switches = 0
        self.episodes: collections.deque = collections.deque(maxlen=10000)   # closed (on, off) adverse episodes
        self.ineffective = self.episodes_judged = 0
        self.truth_newest = -1
        self._buf = np.empty((LOG_BATCH, len(LOG_COLUMNS)))  # one row per sample, flushed to Rerun in batches
        self._nbuf = 0
        self._tbuf = {"seq": [], "t": [], "wall": [], "state": [], "level": [], "beta_T": []}   # truth rows (arrays)
        self._rbuf = {"seq": [], "t": [], "wall": [], "state": []}     # resolved true states (arrays)
        self._lanes: list = []              # predicted state changes (seq, t_sim, mono_ns, state)
        self._switch_at: dict = {}          # adverse switch seq -> (t_sim, wall_ns, switch number), until judged
        self._last_proc = (0, time.monotonic_ns())   # (seq, mono_ns) of the newest sample processed
        self.entity = name if entity is None else entity
        self._warned = 0
        self._bad_logged = dict.fromkeys(BAD, 0)     # counts already written to Rerun
        # the stream's own history (monitor/stream_guard.py); flood, flood_key: the process's FloodBudget
        self.guard = StreamGuard(self.rate, self.fallback, mcfg)
        self.flood, self.flood_key = None, None
        self._reset_stream(None)
        if recorder is not None:
            self.attach_recorder(recorder)

    # the detection loop of the chain in use: its bank and row, classifier, trigger and strategy
    bank = property(lambda self: self.det.bank)
    row = property(lambda self: self.det.row)
    trigger = property(lambda self: self.det.trigger)
    strategy = property(lambda self: self.det.strategy)
    warming = property(lambda self: self.det.warming)

    @property
    def classifier(self):
        return self.det.classifier

    @classifier.setter
    def classifier(self, clf):           # another backend of the same model (monitor/bench_classifier.py)
        self.det.classifier = clf

    # --- streams ---------------------------------------------------------------------------------
    def _reset_stream(self, sid, now: int = 0) -> None:
        """A fresh thruster: filters, strategy and mode start afresh (a new plant starts in normal)."""
        if getattr(self, "plant_sid", None) is not None:
            self.flush_log()
            self.close_episode()
            self._judge_episodes(final=True)
        if getattr(self, "newest", -1) >= 0:   # the rings hold this stream's samples (else they are clear):
            self.pred[:] = 0                   # 3 x history_samples bytes, ~1 ms each, so not at every start
            self.truth[:] = 0
            self.level[:] = -1
        self.det.reset()              # filters and strategy afresh: it warms up from the stream's first sample
        self.mode = "normal"
        self.plant_mode = None       # the mode the plant's samples report (its fail-safe shows as a change to normal)
        self.plant_sid = sid
        self.newest = -1
        self.newest_ns = now
        self.last_msg_ns = now
        self.cmd_seq_sent_ns = 0
        self.adverse_on = None
        self.truth_newest = -1
        self._lane_state = 0     # the predicted-state lane starts afresh (0: nothing logged in this stream)
        self._truth_prev = (-2, -1)   # (seq, level) of the last sample of the last truth message (recording)
        self._switch_at.clear()

    def _use(self, key: str) -> None:
        """Run the chain `key` ("mru", "drive") from the next sample; the caller resets its filters and
        strategy (a stream start, or `_mru_dropout`)."""
        c = self.chains[key]
        self.chain, self.det = key, self.detectors[key]
        self.manifest, self.model_path, self.settings = c.manifest, c.model_path, c.settings
        self.needs_mru = c.needs_mru

    def _choose(self, m: wire.Motor) -> None:
        """A stream starts: the model its samples support."""
        key = "mru" if m.mru is not None else "drive"
        self._use(key)
        log.info("%s: stream %d %s: model %s", self.name, m.sid, "carries the MRU channel" if key == "mru" else
                 "has no MRU channel: drive only", config.shown(self.model_path))

    def _mru_dropout(self, m: wire.Motor) -> None:
        """The stream's MRU channel stopped (a message without `mru` after ones with it): the drive-only
        model from this message on, its filters and strategy afresh, so it warms up (no decision, the
        drive in normal mode) before it decides. It stays on it until the next stream."""
        self.counts["mru_dropouts"] += 1
        self.flush_log()
        self._use("drive")
        self.det.reset()
        text = (f"MRU channel lost at seq {m.seq} (stream {m.sid}): continuing on the drive-only model "
                f"{config.shown(self.model_path)} after its {self.settings.warmup_seconds:.2f} s warm-up (drive in "
                f"normal mode meanwhile)")
        log.warning("%s: %s", self.name, text)
        if self.recorder is not None:
            self._event(m.seq, m.t_sim, text, "WARN", wall=time.time_ns())

    def end_stream(self, why: str) -> None:
        """The plant's stream stopped (silence, or its liveliness token went): reset and wait."""
        if self.plant_sid is None:
            return
        log.warning("%s: plant stream %d ended (%s): thruster reset, waiting for a stream", self.name, self.plant_sid, why)
        self.counts["stream_ends"] += 1
        seq = self._last_proc[0]
        self._reset_stream(None, time.monotonic_ns())
        if self.recorder is not None:    # after the reset's flush, so it is the stream's last row
            wall = time.time_ns()
            self._event(seq, seq / self.rate, f"plant stream ended ({why}): thruster reset, drive mode normal, "
                                              f"waiting for a stream", "WARN", wall=wall)
            self.recorder.log_states(self._key("lanes/mode"), seq, seq / self.rate, ["normal"], wall_ns=wall)

    def tick(self, now: int) -> None:
        if self.flood is not None:
            self.counts["flooded"] = self.flood.dropped_of(self.flood_key)
        if self.plant_sid is not None and now - self.last_msg_ns > self.silence_ns:
            self.end_stream(f"silent for more than {self.silence_ns / 1e9:g} s")

    # --- motor samples ---------------------------------------------------------------------------
    def _bad(self, kind, why):
        self.counts[kind] += 1
        if self._warned < self.bad_log_limit or (kind == "suspect" and self.counts[kind] % 1000 == 1):
            self._warned += 1     # (every 1000th suspect message too: what breaks the stream's history matters)
            log.warning("%s: %s message skipped: %s%s", self.name, kind, why[:200],
                        " (further ones are only counted)" if self._warned == self.bad_log_limit else "")

    def process(self, payload: bytes, recv_ns: int | None = None) -> None:
        """One motor message: checked, then its samples through features, classifier and strategy."""
        m = self.accept(payload, recv_ns)
        if m is not None:
            self.decide(m, *self.features(m))

    def accept(self, payload: bytes, recv_ns: int | None = None) -> wire.Motor | None:
        """Decode and check one motor message (counted and skipped when bad: None); a new plant stream
        resets the thruster. The accepted message's samples still need `features` and `decide`."""
        t0 = time.perf_counter_ns()
        self.counts["messages"] += 1
        try:
            m = wire.decode_motor(payload)
        except wire.WireError as e:
            self._bad(e.kind, str(e))
            return
        now = time.monotonic_ns() if recv_ns is None else recv_ns
        if self.needs_mru and m.mru is None and self.chains is None:     # an explicit model: refused
            self._bad("missing_input", "the model's motion features need the stream's `mru` field (a motion "
                                       "reference unit); this stream has none")
            return
        contests = self.guard.contests
        self.guard.check_mode = self.publish_cmd is not None      # it commands the drive: it knows its modes
        v = self.guard.update(m, now)          # the stream's own history judges it (monitor/stream_guard.py)
        if self.guard.contests > contests:
            self.counts["contested"] += 1
            log.warning("%s: plant stream %d CONTESTED (two histories on one stream id): no commands, no heartbeat "
                        "for this thruster until it is not (the drive falls back)", self.name, m.sid)
        if v.kind not in ("accept", "new_stream"):
            self._bad(v.kind, v.why)
            return
        if m.sid != self.plant_sid:        # a new stream, or this one again after it fell silent
            if self.plant_sid is not None:
                log.info("%s: new plant stream %d replaces %d", self.name, m.sid, self.plant_sid)
            if self.chains is not None:
                self._choose(m)
            self._reset_stream(m.sid, now)
            self.counts["streams"] += 1
            if self.flood is not None:
                self.flood.live[self.flood_key] = m.sid
        elif self.chain == "mru" and m.mru is None:
            self._mru_dropout(m)
        first, last = m.seq, m.seq + m.n - 1
        if v.gap:
            self.counts["gaps"] += 1
            self.counts["lost"] += v.gap
            self._clear(first - v.gap, first - 1)
            self.det.gap()                        # the features warm up again from `first`
        self.newest, self.newest_ns, self.last_msg_ns = last, now, now
        self.stage_ns["decode"] += time.perf_counter_ns() - t0
        return m

    def _clear(self, a: int, b: int) -> None:
        """Forget ring entries of seqs a..b (lost samples), at most H of them."""
        if b - a + 1 >= self.H:
            self.pred[:] = 0
            self.truth[:] = 0
            self.level[:] = -1
            return
        idx = np.arange(a, b + 1) % self.H
        self.pred[idx] = 0
        self.truth[idx] = 0
        self.level[idx] = -1

    def features(self, m: wire.Motor):
        """(features, raw RMS, class probabilities) per sample of one accepted message, as lists
        (`features_of` for this thruster alone)."""
        return features_of([self], [m])[0]

    def _one_sample(self, m: wire.Motor):
        """`features` of a one-sample message on the per-sample path: plain floats, no numpy (bit-for-bit
        the block path's numbers, monitor/pipeline.py)."""
        a, b, c, w = m.rows[0]
        return self.det.one((a, b, c), w, m.mode, m.mru[0][0] if m.mru is not None else 0.0)

    def decide(self, m: wire.Motor, FS, RMS, PS) -> None:
        """The samples of one accepted message, in order, from their features and class probabilities:
        the detector's strategy (monitor/detector.py), then a command for each sample that decided one
        and states published every `decimate`-th sample, then per message the accuracy rings, counts,
        latency (each sample's scheduled time to the decision of the message's last sample) and the
        recording."""
        n, seq0, period = m.n, m.seq, m.period_ns
        dt = period * 1e-9
        rec = self.recorder is not None
        pub = self.publish_state is not None
        now_ns, perf = time.monotonic_ns, time.perf_counter_ns
        sn = self.stage_ns
        tc = perf()
        det = self.det
        was = det.warming
        states, modes = det.decide([m.t_sim + j * dt for j in range(n)], FS, PS)
        if det.warming != was:
            if det.warming:
                log.info("%s: warming up for %.2f s (the features' longest window and the filters' settling)",
                         self.name, det.strategy.seconds)
            else:
                log.info("%s: warm from seq %d: deciding", self.name, m.seq)
        t_pub = 0
        for j in range(n):        # a command for each sample that decided one, states every decimate-th
            seq, state, mode = seq0 + j, states[j], modes[j]
            if mode != self.mode:
                self._command(mode, state, seq, m.t_sim + j * dt, switch=True)
            if pub and seq % self.decimate == 0:
                tp = perf()
                t_ns = m.t_ns + j * period
                self.publish_state(wire.pack(wire.monitor_state(self.sid, self.plant_sid, seq, t_ns, PS[j], state, mode,
                                                                (now_ns() - t_ns) / 1e3)))
                t_pub += perf() - tp
        if mode != m.mode and now_ns() - self.cmd_seq_sent_ns > self.resend_ns:   # the plant shows another mode:
            self._command(mode, states[-1], seq0 + n - 1, m.t_sim + (n - 1) * dt, switch=False)   # say it again
        if rec and m.mode != self.plant_mode and self.plant_mode is not None and m.mode == self.fallback != mode:
            self._event(seq0, m.t_sim, f"plant fail-safe: the plant's samples show {m.mode} mode while this monitor "
                                       f"wants {mode} (the plant lost this monitor's heartbeat or token)", "WARN")
        self.plant_mode = m.mode
        tn = now_ns()
        td = perf()
        lats = [(tn - m.t_ns - j * period) / 1e3 for j in range(n)]
        self._lat.extend(lats)
        if len(self._lat) >= 1024:
            self._flush_latency()
        k0 = seq0 % self.H
        sc = self.state_counts
        if n == 1:                     # one sample (the latency-critical path): item writes
            self._pred_a[k0], self._truth_a[k0], self._level_a[k0] = states[0], 0, -1
            sc[states[0]] += 1
        else:
            ring_write(self._pred_a, k0, bytes(states))
            ring_write(self._truth_a, k0, bytes(n))
            ring_write(self._level_a, k0, b"\xff" * n)
            for st in (1, 2, 3, 4, WARMING):
                sc[st] += states.count(st)
        self.counts["samples"] += n
        if rec:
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
                                             lats[j])
                    self._nbuf += 1
                    if self._nbuf == LOG_BATCH:
                        self.flush_log()
            self._last_proc = (seq0 + n - 1, tn)
        sn["strategy"] += td - tc - t_pub
        sn["publish"] += t_pub
        sn["logging"] += perf() - td

    def _flush_latency(self) -> None:
        """Add the buffered latencies to the histogram at once (numpy), not one Python call each."""
        h, v = self.latency, np.frombuffer(self._lat, np.float64)
        v = v[v == v]
        if v.size:
            k = np.zeros(v.size, np.int64)
            pos = v > h.lo
            k[pos] = ((np.log10(v[pos]) - h._log_lo) * h.per).astype(np.int64)
            add = np.bincount(np.minimum(k, h.nbins - 1), minlength=h.nbins)
            for j in np.flatnonzero(add):
                h.counts[j] += int(add[j])
            h.n += int(v.size)
            h.max = max(h.max, float(v.max()))
        del self._lat[:]

    def _command(self, mode, state, seq, t_sim, switch):
        on = getattr(self, "adverse_on", None)    # for the recording: the episode a switch to normal closes
        self.cmd_seq_sent_ns = time.monotonic_ns()
        self.counts["commands"] += 1
        if switch:
            self.mode = mode
            if mode == "adverse":
                self.switches += 1
                self.adverse_on = seq
            else:
                self.close_episode(seq)
        else:
            self.counts["resends"] += 1
        if self.publish_cmd is not None and not self.guard.contested(self.newest_ns):   # contested: the drive falls back
            self.guard.command(mode, self.newest_ns)
            self.publish_cmd(wire.pack(wire.command(self.sid, self.counts["commands"], self.plant_sid, seq, mode, state)))
        if self.recorder is not None:
            self._log_command(mode, state, seq, t_sim, switch, on)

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
                self._set_truth(a, b, _KNOWN[lv], lv)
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

    # --- recording -------------------------------------------------------------------------------
    # Everything below only writes to the recorder: nothing here feeds back into a decision.
    def attach_recorder(self, recorder, entity: str | None = None) -> None:
        """Log this thruster to `recorder` under `entity` (default self.entity: "<vessel>/<thruster>"):
        the static series styles (names, one colour per state) are sent now, once."""
        from monitor.recording_layout import series_styles
        self.recorder = recorder
        if entity is not None:
            self.entity = entity
        self._keys = {}
        for key, arch in series_styles().items():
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
            st = _KNOWN[lv[keep]].astype(float)
            st[st == 0] = np.nan                     # partial: the true state comes with its resolve entry
            tb = self._tbuf
            tb["seq"].append(seqs[keep])
            tb["t"].append(ts[keep])
            tb["wall"].append(self._wall(seqs[keep]))
            tb["state"].append(st)
            tb["level"].append(lv[keep].astype(float))
            tb["beta_T"].append(np.asarray(beta, float)[keep])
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
                lane_st.append(int(_KNOWN[new]))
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
        for buf, cols in ((self._tbuf, (("state", "state/truth"), ("level", "truth/level"), ("beta_T", "truth/beta_T"))),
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
                                   {self._key(k): b[:, j] for j, k in enumerate(LOG_COLUMNS) if j >= 3}, wall_ns=wall)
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

    # --- summary -----------------------------------------------------------------------------------
    def predicted_states(self, a: int, b: int) -> np.ndarray:
        """Predicted states of seqs a..b of the current stream (0 where none); the last H only."""
        return self.pred[np.arange(a, b + 1) % self.H]

    def summary(self, final: bool = False) -> dict:
        """final: the run is over (an open adverse episode is closed and judged on the truth so far)."""
        self._flush_latency()
        if final:
            self.close_episode()
            self._judge_episodes(final=True)
        n = max(1, self.counts["samples"])
        lat = self.latency.summary((50, 90, 99)) or {"p50": math.nan, "p90": math.nan, "p99": math.nan, "max": math.nan}
        total = max(1, sum(self.state_counts))
        return {
            "model": str(self.model_path), "model_chain": self.chain, "strategy": self.strategy_name, "sid": self.sid, "plant_sid": self.plant_sid,
            "counts": dict(self.counts), "bad": sum(self.counts[k] for k in BAD),
            "accuracy_vs_truth": self.acc_ok / self.acc_n if self.acc_n else None, "samples_with_truth": self.acc_n,
            "warmup_samples_with_truth": self.warm_n,
            "switches": self.switches, "ineffective_switches": self.ineffective if (self.episodes_judged or not self.switches) else None,
            "state_share": {str(s): self.state_counts[s] / total for s in range(1, 6)},
            "latency_us": {k: lat[k] for k in ("p50", "p90", "p99", "max")},
            "latency_bins_us": self.latency.bins(),
            "stage_us_per_sample": {k: v / n / 1e3 for k, v in self.stage_ns.items()},
            "compute_us_per_sample": sum(self.stage_ns.values()) / n / 1e3,
            "classifier_backend": self.classifier.backend,
        }


def features_of(mons: list, msgs: list) -> list:
    """(features, raw RMS, class probabilities) per sample, as lists, for accepted messages of distinct
    thrusters of one bank: messages of the same length go through the bank as one block (rows: their
    thrusters) and the classifier as one matrix; a lone one-sample message takes the per-sample path.
    -> (FS, RMS, PS) per message, in order. A block's time is shared out equally among its messages."""
    out = [None] * len(msgs)
    groups: dict = {}
    for i, (mon, m) in enumerate(zip(mons, msgs)):
        groups.setdefault((m.n, m.mru is not None, id(mon.bank)), []).append(i)   # one block per bank (chain)
    for (n, mru, _), idx in groups.items():
        if n == 1 and len(idx) == 1:
            out[idx[0]] = mons[idx[0]]._one_sample(msgs[idx[0]])
            continue
        X = np.frombuffer(b"".join([msgs[i]._x for i in idx]), "<f8").reshape(len(idx), n, wire.NCOL)   # (g, n, 4)
        mode = np.array([[1.0 if msgs[i].mode == "adverse" else 0.0] for i in idx]).repeat(n, axis=1)
        acc = np.array([[r[0] for r in msgs[i].mru] for i in idx]) if mru else None
        F, P = features_block([mons[i].det for i in idx], X[:, :, :3], X[:, :, 3], mode, acc, extra=("i_rms_raw",))
        FS, RMS, PS = F[:, :, :-1].tolist(), F[:, :, -1].tolist(), P.tolist()
        for j, i in enumerate(idx):
            out[i] = (FS[j], RMS[j], PS[j])
    return out


def handle_items(mons: list, items, failed) -> None:
    """What one wake-up brought, every thruster's, as (kind 0 motor / 1 truth, thruster, payload):
    motor messages checked in arrival order and their samples run as one block per pass (a thruster's
    next message starts the next pass: its filters must see its messages in order), then the truth
    messages. failed(thrusters, exception) counts and logs what raised; the others go on."""
    batch: dict = {}        # thruster -> accepted Motor of this pass
    truths = []

    def flush():
        ks, msgs = list(batch), list(batch.values())
        batch.clear()
        try:
            results = features_of([mons[k] for k in ks], msgs)
        except Exception as e:
            return failed(ks, e)
        for k, m, r in zip(ks, msgs, results):
            try:
                mons[k].decide(m, *r)
            except Exception as e:
                failed([k], e)
    for kind, k, payload in items:
        if kind != 0:
            truths.append((k, payload))
            continue
        if k in batch:
            flush()
        try:
            m = mons[k].accept(payload)
        except Exception as e:
            failed([k], e)
            continue
        if m is not None:
            batch[k] = m
    if batch:
        flush()
    for k, payload in truths:
        try:
            mons[k].on_truth(payload)
        except Exception as e:
            failed([k], e)


class CallbackInbox:
    """receive = "block": Zenoh callbacks only queue (kind, key, bytes); `get` waits up to `wait` s.
    routes: (key expression, kind) per subscriber."""

    def __init__(self, session, routes, wait=0.02, admit=None):
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self.wait = wait
        self.admit = admit          # admit(key, payload, now_ns) -> bool for motor messages (FloodBudget)
        self.subscribers = [session.declare_subscriber(key, lambda s, kind=kind: self._put(kind, s)) for key, kind in routes]

    def _put(self, kind, s):
        key, b = str(s.key_expr), s.payload.to_bytes()
        if kind == 0 and self.admit is not None and not self.admit(key, b, time.monotonic_ns()):
            return
        self._q.put((kind, key, b))

    def get(self):
        try:
            return self._q.get(timeout=self.wait)
        except queue.Empty:
            return None

    def get_nowait(self):
        try:
            return self._q.get_nowait()
        except queue.Empty:
            return None


class ChannelInbox:
    """receive = "spin": one Zenoh FIFO channel per key, polled round-robin; `get` never sleeps."""

    def __init__(self, session, routes, capacity=65536, wait=None, admit=None):
        import zenoh
        self.admit = admit
        self.subscribers = [session.declare_subscriber(key, zenoh.handlers.FifoChannel(capacity)) for key, _ in routes]
        self._polls = [(kind, sub.try_recv) for (_, kind), sub in zip(routes, self.subscribers)]
        self._next = 0

    def get(self):
        n = len(self._polls)
        for j in range(n):
            kind, try_recv = self._polls[(self._next + j) % n]
            s = try_recv()
            if s is not None:
                self._next = (self._next + j + 1) % n
                key, b = str(s.key_expr), s.payload.to_bytes()
                if kind == 0 and self.admit is not None and not self.admit(key, b, time.monotonic_ns()):
                    return None
                return kind, key, b
        return None

    get_nowait = get


INBOXES = {"block": CallbackInbox, "spin": ChannelInbox}


def _recorder(a, segment_s, roots, name):
    """One recorder (one stream, one recording) for every thruster of this process; the blueprint has a
    tab per thruster root."""
    from monitor.recording import Recorder, default_blueprint
    bp = default_blueprint(roots)
    if a.rerun:
        return Recorder(a.rerun, "save", recording_id=None, prefix="", segment_s=segment_s, blueprint=bp, name=name)
    if a.rerun_spawn:
        return Recorder("", "spawn", blueprint=bp, name=name)
    if a.rerun_connect:
        return Recorder(a.rerun_connect, "connect", blueprint=bp, name=name)
    return None


def recording_properties(a, mon: "Monitor", names, sid) -> dict:
    """The recording's properties: the run (what the caller says, e.g. condition, sea, seed, plus the
    vessel, thrusters, strategy, decimation), the model (path relative to the working directory, its
    manifest's name and feature set) and the software versions."""
    import platform
    import socket
    import sys

    import rerun
    import xgboost

    from core import __version__
    man = mon.manifest or {}
    run_props = dict(getattr(a, "recording_property", None) or [])
    run_props.update({"vessel": a.vessel, "thrusters": ",".join(names), "strategy": a.strategy,
                      "recorded_every_k_samples": mon.log_every, "sample_rate_hz": mon.rate,
                      "monitor_incarnation": sid, "host": socket.gethostname(),
                      "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())})
    model = {"path": config.shown(mon.model_path), "sha256": config.file_digest(mon.model_path),
             "name": man.get("name") or Path(mon.model_path).stem,
             "variant": mon.settings.variant, "kind": man.get("model_kind", "states"),
             "features": ",".join(mon.settings.feature_names)}
    if a.strategy == "horizon" and getattr(a, "trigger_model", None):
        model["trigger"] = config.shown(a.trigger_model)
    if mon.chains is not None:    # the model follows the stream (an event marks an MRU dropout)
        model["chosen"] = chain_text(mon.chains)
    software = {"propvent": __version__, "rerun_sdk": rerun.__version__, "python": platform.python_version(),
                "xgboost": xgboost.__version__, "numpy": np.__version__, "platform": sys.platform}
    return {"run": run_props, "model": model, "software": software}


def _status_line(mons, since, prev) -> str:
    if not mons:
        return "status: no thruster discovered yet"
    samples = sum(m.counts["samples"] for m in mons)
    rate = (samples - prev) / max(1e-9, since)
    sc = [sum(m.state_counts[s] for m in mons) for s in range(6)]
    tot = max(1, sum(sc))
    mons[0]._flush_latency()
    lat = mons[0].latency
    bad = sum(m.counts[k] for m in mons for k in BAD)
    return (f"status: {rate:.0f} samples/s, states " + " ".join(f"{s}:{100 * sc[s] / tot:.0f}%" for s in range(1, 5))
            + (f" warming up:{100 * sc[WARMING] / tot:.0f}%" if sc[WARMING] else "")
            + f", {sum(m.switches for m in mons)} switches, {sum(m.counts['commands'] for m in mons)} commands, "
            f"latency p50 {lat.percentile(50):.0f} us p99 {lat.percentile(99):.0f} us, "
            f"{sum(m.counts['lost'] for m in mons)} lost, {bad} bad, "
            f"streams {sum(m.plant_sid is not None for m in mons)}/{len(mons)} live"
            + ("" if mons[0].chains is None else ", model " + _models_in_use(mons)))


def _models_in_use(mons) -> str:
    """The models the thrusters run now, with how many (the model follows each stream)."""
    used = collections.Counter(f"{Path(m.model_path).stem} ({'MRU' if m.chain == 'mru' else 'drive only'})"
                               for m in mons if m.plant_sid is not None)
    return ", ".join(f"{k}" + (f" x{n}" if len(mons) > 1 else "") for k, n in used.items()) or "none yet (no stream)"


def warmup_note(s: dict) -> str:
    """How the summary's accuracy counted the warm-up (issue 19)."""
    w = s.get("warmup_samples_with_truth") or 0
    return f" ({w} in warm-up, counted as no decision: right where the truth is 1 or 4)" if w else ""


def human_summary(s: dict) -> str:
    c = s["counts"]
    acc = s.get("accuracy_vs_truth")
    lat = s["latency_us"]
    bad = {k: c[k] for k in BAD if c.get(k)}
    lines = [
        "propvent monitor summary",
        f"  samples      {c['samples']} accepted, {c['lost']} lost ({c['gaps']} gaps), {c['streams']} stream(s), "
        f"{c['stream_ends']} ended",
        f"  bad input    {sum(bad.values())} skipped" + (" (" + ", ".join(f"{k} {v}" for k, v in bad.items()) + ")" if bad else ""),
        f"  accuracy     {acc:.3f} over {s['samples_with_truth']} samples with truth from the first sample"
        f"{warmup_note(s)}" if acc is not None else
        "  accuracy     n/a (no truth received)",
        *([f"  model        {Path(s['model']).name}"
           + (f" ({'the stream carries the MRU channel' if s['model_chain'] == 'mru' else 'drive only: no MRU channel'}"
              + (f"; {c['mru_dropouts']} MRU dropout(s)" if c.get("mru_dropouts") else "") + ")"
              if s.get("model_chain") else "")] if s.get("model") else []),
        f"  switches     {s['switches']} to adverse, {s['ineffective_switches']} ineffective; {c['commands']} commands "
        f"({c['resends']} re-sent)",
        f"  latency      p50 {lat['p50']:.0f} us, p99 {lat['p99']:.0f} us (sample's scheduled time to the output)",
        f"  compute      {s['compute_us_per_sample']:.1f} us/sample ({s['classifier_backend']} classifier), "
        f"CPU {s.get('cpu_percent', float('nan')):.0f} %",
    ]
    if s.get("recording"):
        lines.append(f"  recording    {s['recording']}  (propvent review {s['recording']} --summary)")
    return "\n".join(lines)


class Prepared:
    """What a monitor process needs before it talks to anyone: the models read and checked (one Chain,
    or without --model one per stream kind), their classifiers compiled and filters designed (1-3 s of a
    cold start; ~10-30 s once per new model for the compile). The model is checked before any network
    I/O, so a wrong model fails fast and clearly. `--supervise` keeps it in a parent process and forks
    each monitor incarnation from it, so a restart skips all of it (monitor/supervisor.py)."""

    def __init__(self, a):
        self.rt = config.load("runtime.toml")
        net.zenoh_config(a.zenoh_config, a.listen, a.connect)     # a wrong endpoint or config: refused first
        match = getattr(a, "match", None)
        self.names = [] if match else (getattr(a, "names", None) or wire.thruster_names(a.thruster, a.thrusters))
        mcfg = self.rt["monitor"]
        self.capacity = (getattr(a, "max_thrusters", None) or int(mcfg["max_thrusters"])) if match else len(self.names)
        # without --model (and --trigger-model) the model follows the stream: the MRU model while it carries
        # the MRU channel, else the drive-only one (Chain, stream_chains); an explicit model is the only one
        self.auto = a.model is None and getattr(a, "trigger_model", None) is None
        self.chains = stream_chains(a.strategy, self.capacity) if self.auto else {
            "given": Chain(a.model, a.strategy, self.capacity, getattr(a, "trigger_model", None))}
        for c in self.chains.values():
            c.build()
        self.main = self.chains["drive" if self.auto else "given"]
        if getattr(a, "rerun", None):
            import rerun  # noqa: F401 - its import (~0.7 s) out of a supervised restart's path


class Heartbeat:
    """The monitor's heartbeat, sent from its own thread at `heartbeat_rate` while the processing loop
    proves it is alive: the loop calls `loop_alive()` every time round (at least every 20 ms when idle),
    and the thread sends only while the last of those is younger than `[monitor] loop_stall`. A busy
    host that delays one pass of the loop no longer silences the heartbeat (issue 20 item 4: 92 spurious
    fail-safes in 120 s with the heartbeat sent from the loop itself, two busy loops beside it); a hung
    loop still stops it (after loop_stall), and a killed or frozen process stops it at once. Per
    thruster, `allowed(k)` (the stream is neither contested nor blind) is asked at each beat."""

    def __init__(self, sid: int, period_s: float, loop_stall_s: float, pubs: list, allowed):
        self.sid, self.period, self.stall_ns = sid, float(period_s), int(float(loop_stall_s) * 1e9)
        self.pubs, self.allowed = pubs, allowed
        self.loop_ns = time.monotonic_ns()
        self.seq = 0
        self.withheld = 0          # beats not sent because the loop had stalled
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="heartbeat", daemon=True)

    def loop_alive(self) -> None:
        self.loop_ns = time.monotonic_ns()

    def start(self) -> "Heartbeat":
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=1.0)

    def beat(self) -> None:
        ns = time.monotonic_ns()
        if ns - self.loop_ns > self.stall_ns:
            self.withheld += 1
            return
        self.seq += 1
        hb = wire.heartbeat(self.sid, self.seq)
        for k, p in enumerate(list(self.pubs)):
            if self.allowed(k, ns):
                p.put(hb)

    def _run(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            try:
                self.beat()
            except Exception as e:   # a closed session at shutdown; never a reason to die loudly
                if not self._stop.is_set():
                    log.warning("heartbeat: %r", e)
            next_t = max(next_t + self.period, time.monotonic() - self.period)
            self._stop.wait(max(0.0, next_t - time.monotonic()))


def run(a, prep: Prepared | None = None) -> dict:
    """The Zenoh loop. One Monitor per thruster, one incarnation id per process; stops on a signal,
    --duration or (if given) --idle-timeout, never because the plant or the router went away.
    prep: what was prepared before (a supervisor's copy); None: prepared here."""
    import zenoh
    prep = prep or Prepared(a)
    match = getattr(a, "match", None)
    names = list(prep.names)
    rt = prep.rt
    mcfg, wd = rt["monitor"], rt["watchdog"]
    capacity = prep.capacity
    # one key expression per process (one subscriber per topic: per-key subscribers cost a Python thread
    # and ~3.7 us of CPU per sample each at 40 thrusters, one wildcard ~1 us): the thruster's own key, the
    # vessel's `*` (several thrusters; the messages of others are dropped unread), or --match's
    chunk = match or (names[0] if len(names) == 1 else "*")
    stop = {"flag": False, "dump": False}
    decimate = config.load("strategy.toml")["switching"]["decimate_state"]
    auto, chains, main_chain = prep.auto, prep.chains, prep.main
    settings, model_path = main_chain.settings, main_chain.model_path
    classifier, trigger, bank = main_chain.classifier, main_chain.trigger, main_chain.bank
    session = net.open_session(a.zenoh_config, a.listen, a.connect, retry_s=rt["zenoh"]["connect_retry"])
    sid = wire.new_id()
    log_every = getattr(a, "rerun_decimate", None)     # None: the configured recording_decimate
    mons: list[Monitor] = []
    index: dict = {}             # motor / truth key -> (kind, thruster)
    hb_pubs, tokens = [], []
    props = dict(getattr(a, "recording_property", None) or [])
    served = [f"{match} (discovered)"] if match else names     # what the recording says this process serves
    rec_name = " ".join([f"{a.vessel} {','.join(served)}:"] + [f"{k}={v}" for k, v in props.items()] + [a.strategy])
    rec = _recorder(a, float(mcfg["recording_segment"]), [f"{a.vessel}/{n}" for n in names], rec_name)
    ignored = {"unserved": 0, "over_capacity": 0}
    flood = FloodBudget(mcfg)      # a flood of foreign stream ids is bounded before decoding (monitor/stream_guard.py)

    def add_thruster(name: str) -> int:
        """Serve one more thruster: its Monitor (row k of the bank), publishers and liveliness token."""
        k = len(mons)
        keys = {t: wire.key(a.prefix, a.vessel, name, t) for t in ("motor", "truth", "cmd", "state", "heartbeat", "alive")}
        mon = Monitor(main_chain.loaded, a.strategy, None, settings, decimate_state=decimate, classifier=classifier,
                      sid=sid, name=name, trigger=trigger, log_every=log_every, bank=bank, row=k,
                      chains=chains if auto else None)
        mon.publish_cmd = net.publisher(session, keys["cmd"], "control").put
        mon.publish_state = net.publisher(session, keys["state"], "telemetry").put
        mon.flood, mon.flood_key = flood, keys["motor"]
        if rec is not None:
            if k == 0:
                for prop, values in recording_properties(a, mon, served, sid).items():
                    rec.set_property(prop, values)
            mon.attach_recorder(rec, f"{a.vessel}/{name}")
            if match:                              # a tab for it in the viewer
                from monitor.recording import default_blueprint
                rec.send_blueprint(default_blueprint([f"{a.vessel}/{m.name}" for m in mons + [mon]]))
        mons.append(mon)
        if match:
            names.append(name)
        hb_pubs.append(net.publisher(session, keys["heartbeat"], "heartbeat"))
        tokens.append(session.liveliness().declare_token(f"{keys['alive']}/monitor/{sid}"))   # the drive knows its monitor
        index[keys["motor"]], index[keys["truth"]] = (0, k), (1, k)
        if match:
            log.info("thruster %s discovered (%d of at most %d): serving it", name, k + 1, capacity)
            gc.freeze()
        return k

    def thruster_of(key: str):
        """The thruster a key belongs to; under --match a new valid name is served while there is room."""
        if key in index:
            return index[key]
        if not match:
            ignored["unserved"] += 1
            return None
        parts = key.rsplit("/", 2)
        name, topic = (parts[1], parts[2]) if len(parts) == 3 else ("", "")
        if len(mons) >= capacity or not wire.valid_thruster_name(name) or key != wire.key(a.prefix, a.vessel, name, topic):
            if ignored["over_capacity"] == 0:
                log.warning("%s: not served (%s); further ones are only counted", key,
                            f"at most {capacity} thrusters (--max-thrusters)" if len(mons) >= capacity else "bad name")
            ignored["over_capacity"] += 1
            return None
        add_thruster(name)
        return index.get(key)

    try:
        for n in list(names):
            add_thruster(n)
    except BaseException:
        session.close()
        raise
    hb_period = 1.0 / float(wd["heartbeat_rate"])
    inbox = INBOXES[a.receive](session, [(wire.key(a.prefix, a.vessel, chunk, t), kind)
                                         for kind, t in ((0, "motor"), (1, "truth"))], wait=min(0.02, hb_period / 2),
                                admit=flood.admit)
    subs = list(inbox.subscribers)
    plant_gone: collections.deque = collections.deque(maxlen=1000)

    def on_alive(s):             # .../<thruster>/alive/plant/<sid>: its plant came (PUT) or went (DELETE)
        parts = str(s.key_expr).rsplit("/", 4)
        plant_gone.append((parts[-4], s.kind == zenoh.SampleKind.PUT, wire.token_sid(parts[-1])))
    subs.append(session.liveliness().declare_subscriber(wire.key(a.prefix, a.vessel, chunk, "alive") + "/plant/*",
                                                        on_alive, history=True))

    def _stop(*_):
        stop["flag"] = True
    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    if hasattr(signal, "SIGUSR1"):
        signal.signal(signal.SIGUSR1, lambda *_: stop.update(dump=True))
    log.info("monitor %d: %s (%s): model %s (%s), strategy %s, receive %s, %s", sid,
             wire.key(a.prefix, a.vessel, chunk, "motor"), f"{len(mons)} thrusters" if not match else
             f"thrusters discovered, at most {capacity}", chain_text(chains) if auto else config.shown(model_path),
             classifier.backend, a.strategy,
             a.receive, a.listen or a.connect)
    t_start = time.monotonic()
    cpu0 = time.process_time()
    last_data = None
    next_sec = time.monotonic()
    # contested or blind: no heartbeat for that thruster, so the drive falls back
    heartbeat = Heartbeat(sid, hb_period, float(mcfg["loop_stall"]), hb_pubs,
                          lambda k, ns: not (mons[k].guard.contested(ns) or mons[k].guard.blind(ns))).start()
    status_every = float(mcfg["status_every"])
    next_status, status_t, status_n = t_start + status_every, t_start, 0

    def summarize(final=False):
        wall = max(1e-9, time.monotonic() - t_start)
        summaries = [m.summary(final) for m in mons]
        if not summaries:        # --match and nothing discovered: an idle thruster's zeros
            summaries = [Monitor(main_chain.loaded, a.strategy, None, settings, classifier=classifier, bank=bank,
                                 row=0, trigger=trigger).summary(final)]
        summary = dict(summaries[0])
        summary["cpu_percent"] = 100.0 * (time.process_time() - cpu0) / wall
        summary["receive"] = a.receive
        summary["uptime_s"] = wall
        # share of the wall time spent in the pipeline stages (in "spin" mode CPU % is ~100 by design)
        summary["compute_percent"] = 100.0 * sum(sum(m.stage_ns.values()) for m in mons) / 1e9 / wall
        summary["rss_mb"] = _rss_mb()
        summary["ignored_messages"] = dict(ignored)
        if len(mons) > 1 or match:
            summary["thrusters"] = {n: s for n, s in zip(names, summaries if mons else [])}
            summary["counts"] = {c: sum(s["counts"][c] for s in summaries) for c in summaries[0]["counts"]}
            summary["bad"] = sum(s["bad"] for s in summaries)
            summary["switches"] = sum(s["switches"] for s in summaries)
            every = Histogram()      # the latency of every thruster's samples, not the first one's
            for m in mons:
                every.merge(m.latency)
            if every.n:
                summary["latency_us"] = {k: v for k, v in every.summary((50, 90, 99)).items() if k != "n"}
                summary["latency_bins_us"] = every.bins()
        summary["recording"] = str(rec.target) if rec is not None and a.rerun else None
        return summary

    def write_status():
        if a.summary_json:
            tmp = f"{a.summary_json}.tmp"
            Path(tmp).write_text(json.dumps(summarize()))
            os.replace(tmp, a.summary_json)

    errors_logged = [0]

    def failed(ks, e):          # one message must never stop the monitor
        for k in ks:
            mons[k].counts["errors"] += 1
        if errors_logged[0] < 20:
            errors_logged[0] += 1
            log.exception("%s: error handling a message (counted, loop goes on): %r", names[ks[0]], e)

    gather = max(1, int(mcfg["gather_messages"]))
    # what exists now (model, filters, rings: ~1e6 objects) leaves the garbage collector's view: a full
    # collection over it stalled the loop ~60 ms every ~1.5 s at 40 thrusters (p99 80 ms -> 16 ms)
    gc.freeze()
    linger = float(mcfg["gather_wait"])

    def route(items):
        """(kind, key, payload) -> (kind, thruster, payload); messages of thrusters not served are dropped."""
        out = []
        for kind, key, payload in items:
            r = thruster_of(key)
            if r is not None and r[0] == kind:
                out.append((kind, r[1], payload))
        return out
    try:
        while not stop["flag"]:
            item = inbox.get()
            now = time.monotonic()
            if item is not None:
                last_data = now
                if linger and len(mons) > 1:
                    time.sleep(linger)           # the rest of this period's burst: one block, not one per message
                items = [item]
                while len(items) < gather and (item := inbox.get_nowait()) is not None:
                    items.append(item)
                handle_items(mons, route(items), failed)
            while plant_gone:
                name, came, psid = plant_gone.popleft()
                key = wire.key(a.prefix, a.vessel, name, "motor")
                if came:
                    thruster_of(key)             # --match: a new plant's thruster is served before its first sample
                elif key in index:
                    mons[index[key][1]].end_stream("plant liveliness token gone")
                if key in index:
                    mons[index[key][1]].guard.plant_token(came, time.monotonic_ns(), psid)
            heartbeat.loop_alive()   # the heartbeat thread sends while this loop keeps coming round
            if now >= next_sec:
                next_sec = now + 1.0
                ns = time.monotonic_ns()
                for m in mons:
                    m.tick(ns)
                    m.log_bad_counts()
                if stop["dump"]:
                    stop["dump"] = False
                    write_status()
                if now >= next_status:
                    n = sum(m.counts["samples"] for m in mons)
                    log.info(_status_line(mons, now - status_t, status_n))
                    status_t, status_n, next_status = now, n, now + status_every
                    write_status()
                if a.duration and now - t_start > a.duration:
                    break
                if a.idle_timeout and last_data is not None and now - last_data > a.idle_timeout:
                    log.info("no message for %.1f s: stopping (--idle-timeout)", a.idle_timeout)
                    break
        items = []
        while (item := inbox.get_nowait()) is not None:  # drain what already arrived
            items.append(item)
        handle_items(mons, route(items), failed)
    finally:
        heartbeat.stop()
        for m in mons:
            m.flush_log()
        summary = summarize(final=True)
        summary["heartbeats_withheld"] = heartbeat.withheld
        for t in tokens:
            t.undeclare()
        for s in subs:
            s.undeclare()
        session.close()
        if rec is not None:
            where = config.shown(rec.target) if a.rerun else None
            for m, s in zip(mons, summaries_of(summary, names)):
                m.log_final(s, where)
            rec.set_property("summary", {
                "samples": summary["counts"]["samples"], "lost": summary["counts"]["lost"], "bad": summary["bad"],
                "switches": summary["switches"], "commands": summary["counts"]["commands"],
                "ineffective_switches": sum(m.ineffective for m in mons), "uptime_s": round(summary["uptime_s"], 1),
                **{f"accuracy_{n}": s.get("accuracy_vs_truth") for n, s in zip(names, summaries_of(summary, names))}})
            rec.close()
        if a.summary_json:
            tmp = f"{a.summary_json}.tmp"
            Path(tmp).write_text(json.dumps(summary, indent=1))
            os.replace(tmp, a.summary_json)
    return summary


def summaries_of(summary: dict, names) -> list[dict]:
    """Per-thruster summaries of a run's summary (one thruster: the summary itself)."""
    return [summary["thrusters"][n] for n in names] if "thrusters" in summary else [summary]


def _rss_mb() -> float | None:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def main(a) -> int:
    """`propvent monitor` (options in propvent/cli.py): connects to the default endpoint unless told otherwise."""
    if a.listen is None and a.connect is None:
        a.connect = config.load("runtime.toml")["zenoh"]["default_endpoint"]
    logging.basicConfig(level=logging.INFO, format="%(asctime)s monitor %(levelname)s %(message)s")
    prep = Prepared(a)

    def serve() -> int:
        summary = run(a, prep)
        if a.json != "-":
            print(human_summary(summary), flush=True)
        if a.json:
            config.write_json(a.json, {"monitor": summary})
        return 0
    if not getattr(a, "supervise", False):
        return serve()
    from monitor.supervisor import supervise
    mcfg = prep.rt["monitor"]
    log.info("supervising: each monitor incarnation is forked from this prepared process, a dead one restarted")
    return supervise(serve, float(mcfg["restart_crash_window"]), float(mcfg["restart_max_backoff"]))
