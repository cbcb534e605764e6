"""A plant stream's own history, judged message by message: a lie costs the liar, not the stream
(issue 20 items 2 and 3).

`StreamGuard.update(header, now) -> (Verdict, header)` for one thruster, on the decoded header of a motor
message (sid, seq, n, t_ns, period_ns, t_sim, mode) and the monitor's own clock. The history is the
stream's newest accepted sample: its seq, scheduled time t_ns (the plant's clock), t_sim, period and
mode, and when the monitor accepted it. A message is:

- `accept`: it continues the history (first == newest + 1), or leaves a gap that the time the stream
  was silent explains (a loss: `gap` samples), and its fields agree with the history;
- `suspect`: a field breaks the history: its period is not the stream's, its t_ns or t_sim are not
  where sequence and period put them, its mode is one the drive cannot be in (not the reported mode,
  not the fallback, not a mode this monitor commanded within `mode_window`), or it jumps ahead further than the time since
  the newest sample allows (a jump inside `jump_slack` arriving 1 ms after the newest). The history
  does not move: the real samples after it are accepted as if it had never come, and statistics
  (latency, lost) never see it;
- `replayed` (not after the newest) and `far_jump` (beyond the elapsed-time allowance) as before;
- `overlap`: its first samples are already held (another message, say a lie that agrees with the whole
  history, took the next sequence number first) and it goes on past the newest: `update` judges and
  returns the rest (`Motor.tail`, `held` the samples dropped), so such a lie displaces only its own
  samples, with no gap and no re-warm;
- `foreign_stream`: another stream id while the current one is live, or while no restart was seen;
- `new_stream`: another stream id, adopted only once the current one has been silent for
  `stream_silence` *and* the drive's liveliness token shows a restart: a token `.../alive/plant/<sid>`
  with the new stream id is live. A drive that never declared a token: silence alone.

Field-consistent messages that do not continue the history (replays, unexplained jumps) are followed
as a candidate history. A candidate that continues for `contest_samples` samples while the real
history also goes on is a second history on one stream id: the stream is **contested** (`contested`
true, `contests` counted) until no candidate has continued for `contest_hold` s; the caller says so,
stops commanding that thruster and lets the drive fall back. A candidate that continues while the
history itself is silent is the stream after a loss its timing did not explain: it becomes the
history (`resync`, its gap counted lost). A key whose messages keep coming while none has been accepted
for `stream_silence` is `blind`: the caller stops its heartbeat too, so the drive falls back rather
than hold its last mode for a monitor that cannot see it.

`FloodBudget` bounds what a flood can cost before any decoding: per key, messages whose header does not
name the key's live stream id (a cheap peek at the fixed layout propvent.core.wire writes) draw on a token
bucket (`flood_budget` per s, burst `flood_burst`); the live stream's messages never do, so the real
stream is served through a flood of foreign ids. Pure state, no I/O; times are CLOCK_MONOTONIC ns.
"""
from __future__ import annotations

import struct

from ..core import config

# every kind a thruster's bad input is counted under (propvent.core.wire's, this guard's verdicts, the monitor's own)
BAD = ("malformed", "nan", "out_of_range", "replayed", "far_jump", "foreign_stream", "missing_input", "truth_bad",
       "errors", "suspect", "flooded", "wrong_rate")


class Verdict:
    """kind, why; gap: samples lost before the message (accept), or held already (overlap); held: of an
    accepted message, the samples dropped from its front because the stream already held them."""
    __slots__ = ("kind", "why", "gap", "held")

    def __init__(self, kind: str, why: str = "", gap: int = 0, held: int = 0):
        self.kind, self.why, self.gap, self.held = kind, why, gap, held

    def __repr__(self):
        return f"Verdict({self.kind!r}, {self.why!r}, gap={self.gap}, held={self.held})"


ACCEPT = Verdict("accept")


class StreamGuard:
    def __init__(self, rate: float, fallback_mode: str = "normal", cfg: dict | None = None):
        c = cfg or config.load("runtime.toml")["monitor"]
        self.rate = float(rate)
        self.period_ns = int(round(1e9 / self.rate))    # every stream's period: checked at its start
        self.fallback = fallback_mode
        self.jump_tol, self.jump_slack = float(c["jump_tolerance"]), int(c["jump_slack"])
        self.silence_ns = int(float(c["stream_silence"]) * 1e9)
        self.time_tol_ns = int(float(c["time_tolerance"]) * 1e9)
        self.sim_tol = float(c["sim_time_tolerance"])
        self.contest_samples = int(c["contest_samples"])
        self.contest_hold_ns = int(float(c["contest_hold"]) * 1e9)
        self.check_mode = False          # set when this monitor commands the drive (then it knows the modes)
        self.mode_window_ns = int(float(c["mode_window"]) * 1e9)
        self.cmd_ns: dict[str, int] = {}   # mode -> when this monitor last commanded it
        self.sid: int | None = None
        self.newest = -1
        self.t_newest = 0                # plant ns of the newest sample
        self.sim_newest = 0.0
        self.period = 0
        self.mode = fallback_mode
        self.recv_ns = 0                 # monitor ns when the newest was accepted
        self.cand = None                 # [newest, count, started_ns, last_ns, accepts of the history since]
        self.accepts = 0
        self.reject_ns = 0               # when a message of this key was last not accepted
        self.contested_until = 0
        self.contests = 0
        self.token_seen = False          # the drive declares liveliness tokens (.../alive/plant/<sid>)
        self.tokens: set = set()         # the stream ids whose token is live

    # --- what the caller tells it --------------------------------------------------------------------
    def plant_token(self, alive: bool, now: int, sid: int | None = None) -> None:
        self.token_seen = True
        if alive:
            if len(self.tokens) < 64:    # bounded: a flood of tokens cannot grow it
                self.tokens.add(sid)
        else:
            self.tokens.discard(sid)

    def command(self, mode: str, now: int) -> None:
        self.check_mode = True
        self.cmd_ns[mode] = now

    def contested(self, now: int) -> bool:
        return now < self.contested_until

    def blind(self, now: int) -> bool:
        """Messages keep coming, none accepted for `stream_silence`: whatever the cause, the monitor cannot
        see the drive, so it must not keep it in its last mode (the caller stops its heartbeat)."""
        return self.sid is not None and now - self.recv_ns > self.silence_ns and now - self.reject_ns < self.silence_ns

    # --- the judgement -----------------------------------------------------------------------------------
    def _adopt(self, m, now) -> None:
        self.sid, self.period, self.mode = m.sid, m.period_ns, m.mode
        self._move(m, now)
        self.cand, self.contested_until = None, 0

    def _move(self, m, now) -> None:
        last = m.seq + m.n - 1
        self.newest, self.t_newest = last, m.t_ns + (m.n - 1) * m.period_ns
        self.sim_newest = m.t_sim + (m.n - 1) * m.period_ns * 1e-9
        self.mode, self.recv_ns = m.mode, now
        self.accepts += 1

    def update(self, m, now: int) -> tuple[Verdict, object]:
        """(verdict, the message to keep): m itself, or, when its first samples are already held
        (`overlap`), its tail past the newest (propvent.core.wire Motor.tail), judged in turn (`held` says how many
        samples it lost at the front)."""
        v = self._judge(m, now)
        if v.kind == "overlap":
            m = m.tail(v.gap)
            t = self._judge(m, now)
            v = Verdict(t.kind, t.why, t.gap, v.gap)
        if v.kind not in ("accept", "new_stream"):
            self.reject_ns = now
        return v, m

    def _judge(self, m, now: int) -> Verdict:
        if m.sid != self.sid and m.period_ns != self.period_ns:
            # a stream's period is fixed at its start and must be the one the model's filters were designed
            # for (configs/pipeline.toml sample_rate, recorded in the manifest): not a reconfiguration
            return Verdict("wrong_rate", f"stream {m.sid} samples every {m.period_ns} ns; the model's pipeline is "
                                         f"designed for {self.rate:g} Hz ({self.period_ns} ns): run the plant at "
                                         f"{self.rate:g} Hz or use a model trained at its rate")
        if m.sid != self.sid:
            if self.sid is None:
                if self.token_seen and m.sid not in self.tokens:
                    return Verdict("foreign_stream", f"stream {m.sid}: no drive's liveliness token shows it")
                self._adopt(m, now)
                return Verdict("new_stream")
            silent = now - self.recv_ns > self.silence_ns
            if not silent:
                return Verdict("foreign_stream", f"stream {m.sid} while stream {self.sid} is live")
            if self.token_seen and m.sid not in self.tokens:
                return Verdict("foreign_stream", f"stream {m.sid}: stream {self.sid} is silent but no drive's "
                                                 f"liveliness token shows stream {m.sid}")
            self._adopt(m, now)
            return Verdict("new_stream")
        first, last = m.seq, m.seq + m.n - 1
        d = first - self.newest
        # the fields against the history, before the sequence number (a lie must not occupy a seq)
        if m.period_ns != self.period:
            return Verdict("suspect", f"period {m.period_ns} ns, the stream's is {self.period} ns")
        expect = self.t_newest + d * self.period
        if abs(m.t_ns - expect) > self.time_tol_ns + abs(d):
            return Verdict("suspect", f"t_ns {m.t_ns} is not where seq {first} puts it ({expect})")
        sim_expect = self.sim_newest + d * self.period * 1e-9
        if not abs(m.t_sim - sim_expect) <= self.sim_tol + 1e-9 * abs(sim_expect):
            return Verdict("suspect", f"t_sim {m.t_sim:.6g} is not where seq {first} puts it ({sim_expect:.6g})")
        if (self.check_mode and m.mode != self.mode and m.mode != self.fallback
                and now - self.cmd_ns.get(m.mode, -self.mode_window_ns - 1) > self.mode_window_ns):
            return Verdict("suspect", f"mode {m.mode}: the drive reported {self.mode} and was not told {m.mode} "
                                      f"within mode_window")
        if d <= 0:
            if last > self.newest:       # it goes on past the newest: the rest continues the history
                return Verdict("overlap", f"seq {first}..{self.newest} already held", self.newest - first + 1)
            self._follow(m, now)
            return Verdict("replayed", f"seq {first} not after {self.newest}")
        allowed = self.newest + self.jump_slack + int((now - self.recv_ns) * 1e-9 * self.rate * self.jump_tol)
        if last > allowed:
            return Verdict("far_jump", f"seq {last} beyond {allowed} (newest {self.newest})")
        if d > 1 and now - self.recv_ns < (d - 1) * self.period:
            if self._follow(m, now) == "resync":
                gap = first - self.newest - 1 if first > self.newest else 0
                self._move(m, now)
                self.cand = None
                return Verdict("accept", "resync", gap)
            return Verdict("suspect", f"seq {first} is {d - 1} samples ahead, {(now - self.recv_ns) / 1e6:.1f} ms "
                                      f"after the newest")
        self._move(m, now)
        return Verdict("accept", "", d - 1)

    def _follow(self, m, now) -> str:
        """A consistent message off the history: start or continue the candidate history."""
        c = self.cand
        if c is not None and m.seq == c[0] + 1 and now - c[3] <= self.silence_ns:
            c[0], c[1], c[3] = m.seq + m.n - 1, c[1] + m.n, now
            if c[1] >= self.contest_samples:
                if self.accepts > c[4]:
                    if not self.contested(now):
                        self.contests += 1
                    self.contested_until = now + self.contest_hold_ns
                    return "contested"
                if c[0] > self.newest:
                    return "resync"
            return "follow"
        self.cand = [m.seq + m.n - 1, m.n, now, now, self.accepts]
        return "follow"


class FloodBudget:
    """Per key: messages that do not name the key's live stream id draw on a token bucket."""

    def __init__(self, cfg: dict | None = None):
        c = cfg or config.load("runtime.toml")["monitor"]
        self.rate, self.burst = float(c["flood_budget"]), float(c["flood_burst"])
        self.live: dict[str, int] = {}           # key -> live stream id (the loop sets it)
        self._b: dict[str, list] = {}            # key -> [tokens, last ns]
        self.dropped: dict[str, int] = {}        # key -> messages dropped

    def dropped_of(self, key) -> int:
        return self.dropped.get(key, 0)

    def admit(self, key: str, payload: bytes, now: int) -> bool:
        sid = peek_sid(payload)
        if sid is not None and sid == self.live.get(key):
            return True
        b = self._b.get(key)
        if b is None:
            if len(self._b) >= 4096:       # bounded: a flood of key names cannot grow it
                self._b.clear()
            b = self._b[key] = [self.burst, now]
        b[0] = min(self.burst, b[0] + (now - b[1]) * 1e-9 * self.rate)
        b[1] = now
        if b[0] >= 1.0:
            b[0] -= 1.0
            return True
        self.dropped[key] = self.dropped.get(key, 0) + 1
        return False


_HEAD = (b"\x89\xa1v\x02\xa3sid", b"\x8a\xa1v\x02\xa3sid")    # propvent.core.wire.encode_motor's first fields
_INT = {0xcc: (1, ">B"), 0xcd: (2, ">H"), 0xce: (4, ">I"), 0xcf: (8, ">Q")}


def peek_sid(payload: bytes) -> int | None:
    """The stream id of a motor message as propvent.core.wire writes it, without decoding (None: another layout)."""
    if len(payload) < 9 or payload[:8] not in _HEAD:
        return None
    t = payload[8]
    if t < 0x80:
        return t
    spec = _INT.get(t)
    if spec is None or len(payload) < 9 + spec[0]:
        return None
    return struct.unpack_from(spec[1], payload, 9)[0]
