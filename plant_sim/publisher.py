"""Real-time plant (the stand-in drive): publishes motor samples and truth over Zenoh at a fixed rate,
obeys switch commands only from a live, authorised monitor, and falls back to its safe strategy when
that monitor goes.

Fixed rate without coordinated omission (REFERENCE.md section 2): sample i is scheduled at
t0 + i / rate, carries that scheduled time, is never skipped; lateness (send time minus scheduled
time) is measured in a bounded histogram. The plant step for a message is computed `compute_lead` s
before it is due and the message is sent at its due time. K thrusters are one vectorised Plant; each
period sends K columnar messages (wire v2), one numpy array each.

Every incarnation draws a random stream id per thruster (wire.new_id), carried by every message:
a restarted plant is a new stream, never inferred from sequence numbers.

Watchdog (fail-safe): for each thruster the plant watches the monitors' liveliness tokens
(.../alive/monitor/<sid>) and heartbeats (.../heartbeat, configs/runtime.toml [watchdog]), and knows
its monitor (plant_sim/watchdog.py): it obeys one incarnation while that one alone is live (its
token, a fresh heartbeat). On the token's loss, heartbeat silence beyond `heartbeat_timeout`, or an
alarm (two live incarnations, a new one while the old one's token is still there, a counter that
goes back within one incarnation) it returns to `fallback_mode`, logs and counts it, and obeys again
once exactly one authorised monitor is live.

Commands (never handled inside a Zenoh callback: the callbacks only queue bytes) are applied only if
they: decode and pass the bounds; answer this thruster's own stream (plant_sid); come from the
monitor incarnation whose heartbeat is live (sid); answer a sample this plant has already sent, no
longer ago than `max_command_age` on the plant's own clock; and answer a later sample than the last
applied command (no replays, and no sequence number can lock the monitor out). The rest are
counted per reason and never applied.
"""
from __future__ import annotations

import collections
import copy
import json
import logging
import math
import os
import signal
import time

import numpy as np
import zenoh

from ..core.constants import MODES, PARTIAL
from ..core.series import Histogram
from .plant import Plant
from .truth import StateLabeler
from .watchdog import MonitorWatch
from ..core import config, net, wire

log = logging.getLogger("propvent.sim")


def _sleep_until(t_ns: int) -> None:
    wait = (t_ns - time.monotonic_ns()) / 1e9
    if wait > 0:
        time.sleep(wait)


class Reject(Exception):
    """A command the plant does not apply; the text is the reason (counted per reason)."""


class RealtimePlant:
    """Plant + Zenoh I/O for one or more thrusters (one vectorised Plant, one stream per thruster).
    `run(duration)` blocks; `stop()` ends it from a signal. Thruster k is named `thruster` when
    there is one, else `<thruster><k+1>` (pod1, pod2, ...)."""

    def __init__(self, params, condition, sea="regular", seed=0, rate=1000.0, batch=1, vessel="fantasy",
                 thruster="pod1", prefix="propvent", zenoh_config=None, listen=None, connect=None,
                 max_command_age=1.0, thrusters=1, truth_every=10, compute_lead=0.002, watchdog=None,
                 max_inbox=1000, retry_s=30.0, mru=True, mru_dropout_at=None, mru_back_at=None):
        """mru: also send the motion reference unit's channel (the optional motor field `mru`);
        mru_dropout_at: stop sending it from this many seconds of samples on (an MRU failure, for tests);
        mru_back_at: send it again from this many seconds on (the MRU back after the failure)."""
        self.k = int(thrusters)
        self.mru = bool(mru)
        self.mru_until = None if mru_dropout_at is None else int(round(float(mru_dropout_at) * rate))
        self.mru_back = None if mru_back_at is None else int(round(float(mru_back_at) * rate))
        self.names = wire.thruster_names(thruster, self.k)
        self.plant = Plant(params, [condition] * self.k, sea, seed, rate)
        self.rate, self.batch, self.max_age_ns = rate, int(batch), int(max_command_age * 1e9)
        self.sid = [wire.new_id() for _ in range(self.k)]
        wd = watchdog or config.load("runtime.toml")["watchdog"]
        self.fallback = wd["fallback_mode"]
        if self.fallback not in MODES:
            raise ValueError(f"configs/runtime.toml [watchdog] fallback_mode must be one of {MODES}, got {self.fallback!r}")
        self.hb_timeout_ns = int(float(wd["heartbeat_timeout"]) * 1e9)
        alarm_hold_ns = int(float(wd["alarm_hold"]) * 1e9)
        self.keys = [{t: wire.key(prefix, vessel, name, t) for t in ("motor", "truth", "cmd", "heartbeat", "alive")}
                     for name in self.names]
        self.session = net.open_session(zenoh_config, listen, connect, retry_s=retry_s)
        self.pub_motor = [net.publisher(self.session, k["motor"]) for k in self.keys]
        self.pub_truth = [net.publisher(self.session, k["truth"]) for k in self.keys]
        self.max_inbox = int(max_inbox)
        # watchdog state per thruster (before the subscribers: a liveliness history arrives at once)
        self.watch = [MonitorWatch(self.hb_timeout_ns, alarm_hold_ns) for _ in range(self.k)]
        self.obeying = [False] * self.k
        self.last_applied = [(-1, -1)] * self.k          # (sample_seq, seq) of the last applied command
        # callbacks only queue bytes (bounded: a flood drops the oldest, the real monitor re-sends)
        self.cmd_q = [collections.deque(maxlen=self.max_inbox) for _ in self.keys]
        self.token_in = [collections.deque(maxlen=1000) for _ in range(self.k)]  # (token key, alive, arrival)
        self.subs = []
        # heartbeats wait in Zenoh's own ring (the newest 64), not in a Python callback, which would need the
        # interpreter lock this loop holds (and a loaded host may deschedule it holding it): the loop drains
        # the ring each pass, and what has arrived is there (issue 20 item 4)
        self.hb_in = []
        for j, k in enumerate(self.keys):
            self.subs.append(self.session.declare_subscriber(k["cmd"], lambda s, q=self.cmd_q[j]: q.append(s.payload.to_bytes())))
            self.hb_in.append(self.session.declare_subscriber(k["heartbeat"], zenoh.handlers.RingChannel(64)))
            self.subs.append(self.hb_in[-1])
            self.subs.append(self.session.liveliness().declare_subscriber(k["alive"] + "/monitor/*",
                                                                          lambda s, j=j: self._on_token(j, s), history=True))
        # .../alive/plant/<stream id>: a monitor adopts a new stream id only once its token shows it (issue 20)
        self.tokens = [self.session.liveliness().declare_token(f"{k['alive']}/plant/{sid}")
                       for k, sid in zip(self.keys, self.sid)]
        # when each sample was sent (plant's clock): commands are judged against it
        self.ring = max(16, int(math.ceil(max_command_age * rate)) + 2 * self.batch)
        self.sent_seq = np.full(self.ring, -1, np.int64)
        self.sent_ns = np.zeros(self.ring, np.int64)
        self.last_sent = -1
        self.labelers = [StateLabeler() for _ in self.keys]
        self.truth_every = max(1, int(truth_every))   # truth is not latency-critical: batch it
        cap = self.truth_every + self.batch
        self.t_level = np.zeros((self.k, cap), np.uint8)
        self.t_vals = np.zeros((self.k, cap, len(wire.TRUTH_FIELDS)))
        self.t_fill, self.t_seq0, self.t_res = 0, 0, [[] for _ in self.keys]
        self.lateness = Histogram()
        self.cmd_applied_us = Histogram()
        self.stats = {"thrusters": self.k, "sid": self.sid, "samples": 0, "messages": 0, "commands_applied": 0,
                      "commands_rejected": 0, "rejected": {}, "mode_changes": 0, "late_over_period": 0,
                      "failsafes": 0, "alarms": 0, "alarm_reasons": {}, "monitor_back": 0, "applied_seq_max": 0, "errors": 0, "inbox_dropped": 0,
                      "stalled_passes": 0, "silence_beats_came": 0, "silence_beats_lost": 0}
        # after a heartbeat-silence fail-safe: the obeyed incarnation's newest beat seq then, so the beats
        # that end the silence tell whether the missing ones were late (several in that one pass) or never came
        self._silent_seq: list = [None] * self.k
        self.failsafe_ms: collections.deque = collections.deque(maxlen=1000)   # detection delays
        # watchdog passes come every batch; one this much later than that follows a stall of this process
        self._watch_ns, self._last_stall = None, (0, 0)
        self._stall_ns = int(self.batch * 1e9 / rate + self.hb_timeout_ns / 3)
        self._stall_grace_ns = int(float(wd["stall_grace"]) * 1e9)
        self.applied: collections.deque = collections.deque(maxlen=1000)      # (sid, seq, sample_seq) applied
        self.summary_json = None
        self._stop = False
        self._t0 = 0
        self._period_ns = 1e9 / rate
        self._wire_period = max(1, int(round(self._period_ns)))
        self._lead_ns = int(compute_lead * 1e9)
        self._logged: collections.Counter = collections.Counter()

    def stop(self, *_):
        self._stop = True

    # --- callbacks: record only ---------------------------------------------------------------
    def _on_token(self, k, s):
        self.token_in[k].append((str(s.key_expr), s.kind == zenoh.SampleKind.PUT, time.monotonic_ns()))

    # --- watchdog --------------------------------------------------------------------------------
    def _watchdog(self, now: int) -> None:
        # a pass that comes late follows a stall of this process (a loaded host): counted, named in a
        # fail-safe's log line, and no silence is judged for `stall_grace` after it: the heartbeats that
        # came meanwhile may still be in the transport's threads, stopped too and racing this loop on
        # waking (a drive SIGSTOPped 0.4 s fell back on them in one of three runs of tests/test_publisher.py
        # without it). An alarm or a token gone still falls back at once (issue 20 item 4)
        gap = now - (self._watch_ns or now)
        self._watch_ns = now
        if gap > self._stall_ns:
            self.stats["stalled_passes"] += 1
            self._last_stall = (now, gap)
        judge_silence = now - self._last_stall[0] >= self._stall_grace_ns     # (0, 0): no stall yet
        for k in range(self.k):
            w = self.watch[k]
            alarms0 = w.alarms
            tq, hq = self.token_in[k], self.hb_in[k]
            while tq:
                w.token(*tq.popleft())
            beats = 0                                 # of the obeyed incarnation, in this pass
            while (s := hq.try_recv()) is not None:   # arrived by now (stamped with the pass's time)
                payload, t = s.payload.to_bytes(), now
                try:
                    m = wire.decode_heartbeat(payload)
                except wire.WireError as e:
                    self._rejected(k, f"bad heartbeat: {e.kind}")
                    continue
                old = w.sid
                if w.heartbeat(m["sid"], m["seq"], t):
                    if old is not None:
                        log.info("%s: monitor incarnation %d replaces %d", self.names[k], m["sid"], old)
                    self.last_applied[k] = (-1, -1)
                elif m["sid"] == w.sid:
                    beats += 1
            ok, why, since = w.status(now, judge_silence)
            self._count_alarms(k, alarms0)
            if ok is None:
                continue                             # judged once the grace after this loop's stall is over
            if self.obeying[k] and not ok:
                self.obeying[k] = False
                delay_ms = max(0.0, (now - since) / 1e6)
                changed = MODES[int(self.plant.target[k])] != self.fallback
                self.plant.set_mode(self.fallback, k)
                self.stats["failsafes"] += 1
                self.stats["mode_changes"] += changed
                self.failsafe_ms.append(round(delay_ms, 3))
                t_st, g_st = self._last_stall
                stall = f"; this loop last stalled {g_st / 1e6:.0f} ms, {(now - t_st) / 1e6:.0f} ms ago" if t_st else ""
                log.warning("%s FAIL-SAFE: monitor lost (%s); %s mode (%.1f ms after detection%s)", self.names[k], why,
                            self.fallback, delay_ms, stall)
                self._silent_seq[k] = (w.sid, w.hb_seq) if why.startswith("heartbeat silent") else None
            elif not self.obeying[k] and ok:
                self.obeying[k] = True
                self.stats["monitor_back"] += 1
                log.info("%s: monitor %d alive: obeying its commands%s", self.names[k], w.sid, self._after_silence(k, beats))

    def _after_silence(self, k, beats) -> str:
        """After a heartbeat-silence fail-safe, what ended it: of the beats the incarnation sent meanwhile
        (its seq span), how many came in the pass that ended it (more than one: delayed on their way) and
        how many never came (lost); '' otherwise."""
        was, self._silent_seq[k] = self._silent_seq[k], None
        w = self.watch[k]
        if was is None or was[0] != w.sid:
            return ""
        span = w.hb_seq - was[1]
        came, lost = min(beats, span), max(0, span - beats)
        self.stats["silence_beats_came"] += came
        self.stats["silence_beats_lost"] += lost
        return f" (after the silence: {came} heartbeats came in this pass, {lost} never came)"

    def _count_alarms(self, k, before):
        w = self.watch[k]
        if w.alarms > before:
            self.stats["alarms"] += w.alarms - before
            log.warning("%s ALARM: %s (alarm %d); %s mode until exactly one monitor is live", self.names[k],
                        w.alarm_why, self.stats["alarms"], self.fallback)
        self.stats["alarm_reasons"] = dict(sum((x.reasons for x in self.watch), collections.Counter()))

    # --- commands --------------------------------------------------------------------------------
    def _rejected(self, k, reason):
        if not reason.startswith("bad heartbeat"):
            self.stats["commands_rejected"] += 1
        r = self.stats["rejected"]
        r[reason] = r.get(reason, 0) + 1
        self._logged[reason] += 1
        if self._logged[reason] <= 5 or self._logged[reason] % 1000 == 0:
            log.warning("%s: rejected command (%s), %d so far", self.names[k], reason, self._logged[reason])

    def _judge(self, k, payload, now) -> dict:
        try:
            c = wire.decode_command(payload)
        except wire.WireError as e:
            raise Reject(f"undecodable ({e.kind})") from None
        if c["plant_sid"] != self.sid[k]:
            raise Reject("answers another plant stream")
        if not self.obeying[k]:
            raise Reject("alarm: not one live monitor (fail-safe)" if self.watch[k].alarmed(now)
                         else "no live monitor (fail-safe)")
        if c["sid"] != self.watch[k].sid:
            raise Reject("not from the live monitor incarnation")
        ss = c["sample_seq"]
        if ss > self.last_sent:
            raise Reject("answers a sample not yet sent")
        j = ss % self.ring
        if self.sent_seq[j] != ss or now - self.sent_ns[j] > self.max_age_ns:
            raise Reject("stale (answers a sample sent more than max_command_age ago)")
        if (ss, c["seq"]) <= self.last_applied[k]:
            raise Reject("replayed or older than the last applied command")
        w = self.watch[k]
        alarms0 = w.alarms
        if not w.command_seq(c["sid"], c["seq"], now):
            self._count_alarms(k, alarms0)
            self._watchdog(now)          # the alarm's fail-safe at once, before the next command
            raise Reject("alarm: two command histories on one incarnation")
        return c

    def _poll_commands(self):
        now = time.monotonic_ns()
        self._watchdog(now)
        for k, q in enumerate(self.cmd_q):
            if len(q) == self.max_inbox:
                self.stats["inbox_dropped"] += 1
            while q:
                payload = q.popleft()
                try:
                    cmd = self._judge(k, payload, now)
                except Reject as e:
                    self._rejected(k, str(e))
                    continue
                except Exception as e:  # never let one message stop the drive
                    self.stats["errors"] += 1
                    log.error("%s: error judging a command: %r", self.names[k], e)
                    continue
                self.last_applied[k] = (cmd["sample_seq"], cmd["seq"])
                self.applied.append((cmd["sid"], cmd["seq"], cmd["sample_seq"]))
                self.stats["applied_seq_max"] = max(self.stats["applied_seq_max"], cmd["seq"])
                self.cmd_applied_us.add((now - self._t0 - cmd["sample_seq"] * self._period_ns) / 1e3)
                if MODES[int(self.plant.target[k])] != cmd["mode"]:
                    self.stats["mode_changes"] += 1
                self.plant.set_mode(cmd["mode"], k)
                self.stats["commands_applied"] += 1
                if self.stats["commands_applied"] <= 50 or self.stats["commands_applied"] % 100 == 0:
                    log.info("%s command %d.%d: mode %s (state %d, sample %d)", self.names[k], cmd["sid"], cmd["seq"],
                             cmd["mode"], cmd["state"], cmd["sample_seq"])

    def wait_for_monitor(self, timeout: float) -> bool:
        """Block until a monitor's liveliness token is seen for every thruster, or timeout s."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not self._stop:
            self._watchdog(time.monotonic_ns())
            if all(w.tokens for w in self.watch):
                return True
            time.sleep(0.05)
        return False

    # --- the loop --------------------------------------------------------------------------------
    def _truth(self, out, i, m, flush):
        """Append m samples of truth per thruster; returns [(k, payload)] when a message is due."""
        f = self.t_fill
        self.t_level[:, f:f + m] = out["level"]
        for c, name in enumerate(wire.TRUTH_FIELDS):
            self.t_vals[:, f:f + m, c] = out[name]
        for k, lab in enumerate(self.labelers):
            lv = out["level"][k]
            if lab.pending_first is None and not (lv == PARTIAL).any():
                continue   # nothing pending, nothing partial: every state is known at once
            for j in range(m):
                for a, b, st in lab.update(i + j, int(lv[j])):
                    if st in (2, 4):
                        self.t_res[k].append((a, b, st))
        self.t_fill = f + m
        if self.t_fill < self.truth_every and not flush:
            return []
        n, s0 = self.t_fill, self.t_seq0
        msgs = [(k, wire.encode_truth(self.sid[k], s0, s0 / self.rate, self._wire_period, self.t_level[k, :n],
                                      self.t_vals[k, :n], self.t_res[k])) for k in range(self.k)]
        self.t_fill, self.t_seq0 = 0, s0 + n
        self.t_res = [[] for _ in self.keys]
        return msgs

    def run(self, duration: float | None = None, start_delay=0.2, status_every=5.0) -> dict:
        """Publish until `duration` s of samples are out (None: until stopped)."""
        total = None if duration is None else int(round(duration * self.rate))
        period_ns = self._period_ns
        # warm up on a copy before the clock starts: the compiled step loads on its first call (~1-2 s
        # here), which would make the first second of samples late
        copy.deepcopy(self.plant).step(1)
        t0 = self._t0 = time.monotonic_ns() + int(start_delay * 1e9)
        cpu0 = time.process_time()
        next_status = time.monotonic() + status_every
        i = 0
        while not self._stop and (total is None or i < total):
            m = self.batch if total is None else min(self.batch, total - i)
            due = t0 + int((i + m - 1) * period_ns)  # a message goes out when its last sample is due
            _sleep_until(due - min(self._lead_ns, int(m * period_ns)))
            self._poll_commands()
            out = self.plant.step(m)
            x = np.concatenate([out["i_abc"], out["speed_rpm"][:, :, None]], axis=2)   # (K, m, 4)
            send_mru = self.mru and (self.mru_until is None or i < self.mru_until
                                     or (self.mru_back is not None and i >= self.mru_back))
            mru = np.stack([out[c] for c in wire.MRU_FIELDS], axis=2) if send_mru else None   # (K, m, 2)
            t_first = t0 + int(i * period_ns)
            motor = [wire.encode_motor(self.sid[k], i, t_first, self._wire_period, float(out["t_sim"][k, 0]),
                                       MODES[int(self.plant.target[k])], x[k], None if mru is None else mru[k])
                     for k in range(self.k)]
            truth_out = self._truth(out, i, m, total is not None and i + m >= total)
            _sleep_until(due)
            for k, payload in enumerate(motor):
                self.pub_motor[k].put(payload)
                if k == 0:
                    sent = time.monotonic_ns()
            idx = np.arange(i, i + m)
            self.sent_seq[idx % self.ring] = idx
            self.sent_ns[idx % self.ring] = sent
            self.last_sent = i + m - 1
            for k, payload in truth_out:   # truth is for evaluation: after the motor samples
                self.pub_truth[k].put(payload)
            late = (sent - due) / 1e3
            self.lateness.add(max(late, 1e-3))
            if late > period_ns / 1e3:
                self.stats["late_over_period"] += 1
            i += m
            self.stats["samples"] = i
            self.stats["messages"] += self.k
            if time.monotonic() >= next_status:
                next_status += status_every
                self._finish_stats(cpu0, t0)
                self.write_summary()
        self._poll_commands()
        for k, lab in enumerate(self.labelers):
            tail = lab.finish()
            if tail:
                self.pub_truth[k].put(wire.encode_truth(self.sid[k], i, i / self.rate, self._wire_period, [],
                                                        np.zeros((0, len(wire.TRUTH_FIELDS))), tail))
        return self._finish_stats(cpu0, t0)

    def _finish_stats(self, cpu0, t0) -> dict:
        wall = max(1e-9, (time.monotonic_ns() - t0) / 1e9)
        lat = self.lateness.summary() or {"p50": math.nan, "p99": math.nan, "max": math.nan}
        self.stats.update({"lateness_us_p50": lat["p50"], "lateness_us_p99": lat["p99"], "lateness_us_max": lat["max"],
                           "final_mode": MODES[int(self.plant.target[0])],
                           "cpu_percent": 100.0 * (time.process_time() - cpu0) / wall,
                           "failsafe_detect_ms": list(self.failsafe_ms), "applied": [list(a) for a in self.applied],
                           "obeying": list(self.obeying)})
        if self.cmd_applied_us.n:
            self.stats["command_applied_us"] = self.cmd_applied_us.summary((50, 99))
        return self.stats

    def write_summary(self):
        if self.summary_json:
            tmp = f"{self.summary_json}.tmp"
            with open(tmp, "w") as f:
                json.dump({"sim": self.stats}, f)
            os.replace(tmp, self.summary_json)

    def close(self):
        for t in self.tokens:
            t.undeclare()
        for s in self.subs:
            s.undeclare()
        self.session.close()


def main(args, params, condition):
    """`propvent sim`: run until --duration or Ctrl-C / SIGTERM, then print the stats as one JSON line."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s sim %(levelname)s %(message)s")
    rt = config.load("runtime.toml")
    pub_cfg = rt["publisher"]
    rt_plant = RealtimePlant(params, condition, args.sea, args.seed, args.rate, args.batch, args.vessel, args.thruster,
                             args.prefix, args.zenoh_config, args.listen, args.connect, args.max_command_age,
                             args.thrusters, pub_cfg["truth_every"], pub_cfg["compute_lead"], rt["watchdog"],
                             pub_cfg["max_inbox"], rt["zenoh"]["connect_retry"], args.mru,
                             getattr(args, "mru_dropout_at", None), getattr(args, "mru_back_at", None))
    rt_plant.summary_json = args.summary_json
    signal.signal(signal.SIGINT, rt_plant.stop)
    signal.signal(signal.SIGTERM, rt_plant.stop)
    if hasattr(signal, "SIGUSR1"):
        signal.signal(signal.SIGUSR1, lambda *_: rt_plant.write_summary())
    log.info("publishing %s at %g Hz (batch %d, %d thruster%s), condition %s, %s sea, seed %d, stream %d",
             rt_plant.keys[0]["motor"], args.rate, args.batch, rt_plant.k, "s" if rt_plant.k > 1 else "", condition,
             args.sea, args.seed, rt_plant.sid[0])
    try:
        if args.wait_monitor:
            found = rt_plant.wait_for_monitor(args.wait_monitor)
            log.info("monitor %s", "is alive: starting" if found else f"not seen within {args.wait_monitor} s: starting anyway")
        stats = rt_plant.run(args.duration, status_every=rt["monitor"]["status_every"])
    finally:
        rt_plant.close()
    rt_plant.write_summary()
    print(json.dumps({"sim": stats}), flush=True)
    return 0
