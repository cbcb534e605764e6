"""One thruster's monitor (`Monitor`): the service around its detection loop (chain/detector.py).

Receives its motor messages (`process`, or `accept` then the detector then `decide` when a process
runs its thrusters as one block: monitor/inbox.py), judges each against its stream, runs the
features, classifier and strategy of its Detector per sample, commands the drive and publishes its
state; it scores the predicted states against the simulator's truth (monitor/thruster_truth.py) and
records to Rerun (monitor/thruster_recording.py). No transport: propvent.monitor.live.run adds Zenoh.

Hostile input changes nothing (docs/wire.md, "What a receiver does"):
- every field is bounded by propvent.core.wire before use; a bad message is counted by kind and skipped;
  an unexpected error while handling one message is counted ("errors") and logged, and the loop
  goes on;
- a stream is its plant incarnation's random id (sid). Only a new sid, accepted once the current
  stream has been silent for `stream_silence`, resets a thruster's filters; a new sid while the
  current stream flows is "foreign_stream". Within a stream a sequence number is judged against the
  newest accepted one: not newer is "replayed", further ahead than the monitor's own elapsed time
  allows is "far_jump"; neither resets anything or changes "lost"; a message whose first samples are
  already held keeps the rest ("overlapped" counts the samples dropped);
- truth and resolve ranges are clipped to the samples the monitor holds (ring buffers);
- bad messages reach Rerun as counts per second (`input/bad/<kind>`), never one event each;
- a command is only ever caused by a sample that was accepted.
"""
from __future__ import annotations

import array
import collections
import logging
import math
import time

import numpy as np

from ..core import config, wire
from ..core.constants import WARMING
from ..core.series import Histogram
from ..chain.classifier import Classifier
from ..chain.detector import Detector, backed_up
from ..chain.model_file import check_pipeline, load_model, settings_for
from ..chain.pipeline import PipelineBank, PipelineSettings
from .inbox import features_of
from .stream_guard import BAD, StreamGuard
from .thruster_recording import ThrusterRecording
from .thruster_truth import TruthScoring

log = logging.getLogger("propvent.monitor")
STAGES = ("decode", "features", "classifier", "strategy", "publish", "logging")


def ring_write(ring: array.array, k0: int, values: bytes) -> None:
    """values into the int8 ring from index k0 on, wrapping at its end (len(values) <= len(ring))."""
    n, H = len(values), len(ring)
    if k0 + n <= H:
        ring[k0:k0 + n] = array.array("b", values)
    else:
        ring[k0:] = array.array("b", values[:H - k0])
        ring[:k0 + n - H] = array.array("b", values[H - k0:])


class Monitor(TruthScoring, ThrusterRecording):
    """One thruster's monitor. Transport-free core: `process(payload)` for motor messages,
    `on_truth(payload)` for truth (monitor/thruster_truth.py), `tick(now_ns)` for time-driven work;
    the recording is monitor/thruster_recording.py; propvent.monitor.live.run adds the Zenoh loop."""

    def __init__(self, model_path, strategy="predict", recorder=None, settings: PipelineSettings | None = None,
                 publish_cmd=None, publish_state=None, decimate_state=10, classifier: Classifier | None = None,
                 sid: int | None = None, name: str = "", trigger=None, entity: str | None = None,
                 log_every: int | None = None, bank: PipelineBank | None = None, row: int = 0,
                 chains: dict | None = None):
        """classifier: one already built from the same model (the monitors of one process share it:
        it is stateless between calls), else built here. sid: the monitor incarnation's id (one per
        process, in every command, state and heartbeat). settings: the pipeline's (default: the
        configured settings of the model's own feature set; a model trained with others is refused).
        trigger: (Classifier, threshold) of the horizon strategy (propvent.chain.model_file.load_trigger).
        entity: this thruster's root in the recording ("fantasy/pod1"; default: name). log_every: record every
        k-th sample of the dense series (default configs/runtime.toml [monitor] recording_decimate).
        bank, row: the feature pipeline this thruster's filters live in, as its row `row` (the thrusters
        of one process share one bank, so `features_of` runs their messages as one block); default a
        bank of its own. chains: {"mru": Chain, "drive": Chain}, built (`stream_chains`): the model follows
        the stream (the MRU model while the stream carries the MRU channel, with the drive-only model
        beside it as its backup, `backup`: it decides until the MRU model is warm and goes on alone, warm,
        through an MRU dropout; an MRU channel that comes back is used again after the MRU model's
        warm-up); model_path, settings, classifier, trigger and bank then come from the chain in use (the
        drive one until a stream starts). model_path may be the model already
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
        self.needs_mru = self.settings.needs_mru     # the motion feature set: a stream must carry it
        self.strategy_name = strategy
        self.stage_ns = dict.fromkeys(STAGES, 0)
        # the detection loop (chain/detector.py): one per model chain, this thruster's row of its bank
        if chains is not None:
            self.detectors = {k: Detector(strategy, c.settings, c.classifier, c.trigger, c.bank, row,
                                          stage_ns=self.stage_ns, name=name) for k, c in chains.items()}
        else:
            self.detectors = {"given": Detector(strategy, self.settings, classifier or Classifier(booster), trigger,
                                                bank if bank is not None else PipelineBank(self.settings, 1), row,
                                                stage_ns=self.stage_ns, name=name)}
        self.det = self.detectors["drive" if chains is not None else "given"]
        self.backup: Detector | None = None    # the drive-only detector beside the MRU one (chains only)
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
                       "contested": 0, "mru_dropouts": 0, "mru_returns": 0, "overlapped": 0}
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
        self._warned = 0
        self._mode_logs = 0
        self._init_recording(name if entity is None else entity)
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
    def classifier(self, clf):           # another backend of the same model (propvent/bench_classifier.py)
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
        if self.backup is not None:
            self.backup.reset()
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
        """Run the chain `key` ("mru", "drive") from the next sample, on "mru" with the drive-only detector
        beside it (`backup`); the caller resets what starts afresh (a stream start: both; `_mru_return`: the
        MRU one; after `_mru_dropout` the drive-only one goes on as it was)."""
        c = self.chains[key]
        self.chain, self.det = key, self.detectors[key]
        self.manifest, self.model_path, self.settings = c.manifest, c.model_path, c.settings
        self.needs_mru = c.needs_mru
        self.backup = self.detectors["drive"] if key == "mru" else None   # the drive-only model beside the MRU one

    def _choose(self, m: wire.Motor) -> None:
        """A stream starts: the model its samples support; on an MRU stream the drive-only model beside
        it (the caller resets both)."""
        key = "mru" if m.mru is not None else "drive"
        self._use(key)
        if key == "mru":
            log.info("%s: stream %d carries the MRU channel: model %s, and %s until it is warm (%.2f s against "
                     "%.2f s)", self.name, m.sid, config.shown(self.model_path),
                     config.shown(self.chains["drive"].model_path), self.settings.warmup_seconds,
                     self.chains["drive"].settings.warmup_seconds)
        else:
            log.info("%s: stream %d has no MRU channel: drive only, model %s", self.name, m.sid,
                     config.shown(self.model_path))

    def _mru_dropout(self, m: wire.Motor) -> None:
        """The stream's MRU channel stopped (a message without `mru` after ones with it): the drive-only
        model, which ran beside the MRU one, decides alone from this message on, with no new warm-up (if
        it was still in its own, it finishes that). An MRU channel that comes back: `_mru_return`."""
        self.counts["mru_dropouts"] += 1
        self.flush_log()
        self._use("drive")
        text = (f"MRU channel lost at seq {m.seq} (stream {m.sid}): continuing on the drive-only model "
                f"{config.shown(self.model_path)}, which ran beside the MRU model (no new warm-up)")
        log.warning("%s: %s", self.name, text)
        if self.recorder is not None:
            self._event(m.seq, m.t_sim, text, "WARN", wall=time.time_ns())

    def _mru_return(self, m: wire.Motor) -> None:
        """The MRU channel is back (a message with `mru` while the drive-only model decides): the MRU
        model's filters and strategy start afresh from this message and it decides once warm; the
        drive-only model goes on deciding meanwhile, as its backup."""
        self.counts["mru_returns"] += 1
        self.flush_log()
        self._use("mru")
        self.det.reset()
        text = (f"MRU channel back at seq {m.seq} (stream {m.sid}): the MRU model {config.shown(self.model_path)} "
                f"decides again after its {self.settings.warmup_seconds:.2f} s warm-up, the drive-only model meanwhile")
        log.info("%s: %s", self.name, text)
        if self.recorder is not None:
            self._event(m.seq, m.t_sim, text, "INFO", wall=time.time_ns())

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
            main, backup = self.features(m)
            self.decide(m, *main, backup=backup)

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
        contests, was = self.guard.contests, self.guard.mode
        self.guard.check_mode = self.publish_cmd is not None      # it commands the drive: it knows its modes
        v, m = self.guard.update(m, now)       # the stream's own history judges it (monitor/stream_guard.py)
        self.counts["overlapped"] += v.held    # samples it already held: the rest of m continues the stream
        if v.kind == "accept" and m.mode != was and self._mode_logs < 100:   # why a mode was believed, for review
            self._mode_logs += 1
            told = self.guard.cmd_ns.get(m.mode)
            log.info("%s: the drive reports %s (was %s), %s", self.name, m.mode, was,
                     "the fallback" if m.mode == self.fallback else
                     f"commanded by this monitor {(now - told) / 1e9:.2f} s before" if told is not None else
                     "never commanded by this monitor")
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
        elif self.chains is not None and self.chain == "drive" and m.mru is not None:
            self._mru_return(m)
        first, last = m.seq, m.seq + m.n - 1
        if v.gap:
            self.counts["gaps"] += 1
            self.counts["lost"] += v.gap
            self._clear(first - v.gap, first - 1)
            self.det.gap()                        # the features warm up again from `first`
            if self.backup is not None:
                self.backup.gap()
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
        """[(features, raw RMS, class probabilities) per sample, as lists, the backup's or None] of one
        accepted message (`features_of` for this thruster alone)."""
        return features_of([self], [m])[0]

    def decide(self, m: wire.Motor, FS, RMS, PS, backup=None) -> None:
        """The samples of one accepted message, in order, from their features and class probabilities:
        the detector's strategy (chain/detector.py), and the backup's from its (FS, RMS, PS) where the
        detector still warms up (`backed_up`); then a command for each sample that decided one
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
        was = det.warming, self.backup is not None and self.backup.warming
        ts = [m.t_sim + j * dt for j in range(n)]
        states, modes = det.decide(ts, FS, PS)
        if self.backup is not None and backup is not None:
            states, modes = backed_up((states, modes), self.backup.decide(ts, backup[0], backup[2]))
        now_warming = det.warming, self.backup is not None and self.backup.warming
        if now_warming != was:
            if det.warming and (self.backup is None or now_warming[1]):
                log.info("%s: warming up for %.2f s (the features' longest window and the filters' settling)",
                         self.name, (det if self.backup is None else self.backup).strategy.seconds)
            else:
                text = (f"deciding from seq {m.seq} on the drive-only model while the MRU model warms up "
                        f"({det.strategy.seconds:.2f} s)" if det.warming else f"warm from seq {m.seq}: deciding")
                log.info("%s: %s", self.name, text)
                if self.backup is not None and rec:     # which model decides, for review
                    self._event(m.seq, m.t_sim, text + (" on the MRU model" if not det.warming else ""), "INFO")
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
            self._record_samples(m, states, modes, FS, RMS, PS, lats, tn)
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
