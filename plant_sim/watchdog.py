"""The drive knows its monitor: one thruster's view of the monitor incarnations it hears (issue 20 item 1).

A monitor incarnation is its random id (sid): in its heartbeat (`sid`, `seq`) and in the key of its
liveliness token (`.../alive/monitor/<sid>`). The drive obeys exactly one incarnation at a time, and
only while that incarnation alone is live:

- its token is the only monitor token on this thruster, its heartbeat is fresh (`heartbeat_timeout`),
  and no other incarnation's heartbeat was heard within that timeout;
- a new incarnation is adopted only once the current one's token has gone (a restarted monitor);
  a second incarnation while the current one's token is live is an **alarm**, and so are two
  liveliness tokens at once, a heartbeat counter that goes back within one incarnation (two senders
  copying one sid), and a command counter that goes back within one incarnation (a command that
  passed every other check: the same);
- an alarm makes the drive fall back (the caller's fail-safe), is counted and logged, and lasts
  until `alarm_hold` s after its last cause and until exactly one monitor is live again. The command
  counter restarts with the alarm, so no counter (even the largest) locks the real monitor out for
  longer than that.

Pure state, no I/O: the plant's loop feeds it what its Zenoh callbacks queued (times are the plant's
CLOCK_MONOTONIC in ns) and asks `status(now)`. What it cannot tell apart: an impostor that holds a
valid monitor identity and replaces the real monitor after it died (that is a restart); everything
else a stolen identity can do ends in the fallback mode (docs/security.md).
"""
from __future__ import annotations

import collections

from ..core import wire


class MonitorWatch:
    def __init__(self, hb_timeout_ns: int, alarm_hold_ns: int):
        self.hb_timeout_ns, self.alarm_hold_ns = int(hb_timeout_ns), int(alarm_hold_ns)
        self.tokens: dict[str, int | None] = {}    # live monitor token keys -> their incarnation id
        self.token_gone_ns = 0                     # when the last token went
        self.sid: int | None = None                # the incarnation obeyed (when status says ok)
        self.hb_ns = 0                             # its newest heartbeat's arrival
        self.hb_seq = 0
        self.cmd_seq = 0                           # its newest command counter that passed every other check
        self.others: dict[int, int] = {}           # other incarnations heard -> their newest heartbeat
        self.alarm_until = 0
        self.alarm_since = 0
        self.alarm_why = ""
        self.alarms = 0                            # alarms raised (a continuing cause counts once)
        self.reasons: collections.Counter = collections.Counter()

    # --- input -------------------------------------------------------------------------------------
    def token(self, key: str, alive: bool, now: int) -> None:
        if alive:
            self.tokens[str(key)] = wire.token_sid(key)
        elif self.tokens.pop(str(key), 0) != 0:
            self.token_gone_ns = now

    def heartbeat(self, sid: int, seq: int, now: int) -> bool:
        """One decoded heartbeat; True when it made `sid` the incarnation obeyed (a new one)."""
        if sid == self.sid:
            if seq <= self.hb_seq:
                self._alarm(now, f"two heartbeat histories on monitor incarnation {sid}")
            self.hb_seq = max(self.hb_seq, seq)
            self.hb_ns = now
            return False
        if self.sid is not None and self.sid in self.tokens.values():
            self.others[sid] = now
            self._alarm(now, f"monitor incarnation {sid} beside the live {self.sid}")
            return False
        self.sid, self.hb_seq, self.hb_ns, self.cmd_seq = sid, seq, now, 0
        self.others.pop(sid, None)
        return True

    def command_seq(self, sid: int, seq: int, now: int) -> bool:
        """A command of the obeyed incarnation that passed every other check: its counter must grow."""
        if sid != self.sid:
            return False
        if seq <= self.cmd_seq:
            self._alarm(now, f"two command histories on monitor incarnation {sid}")
            return False
        self.cmd_seq = seq
        return True

    # --- judgement ------------------------------------------------------------------------------------
    def _alarm(self, now: int, why: str) -> None:
        if now >= self.alarm_until:
            self.alarms += 1
            self.alarm_since = now
        self.reasons[why.split(" incarnation")[0].split(" on monitor")[0]] += 1
        self.alarm_why = why
        self.alarm_until = now + self.alarm_hold_ns
        self.cmd_seq = 0

    def alarmed(self, now: int) -> bool:
        return now < self.alarm_until

    def status(self, now: int, judge_silence: bool = True) -> tuple[bool | None, str, int]:
        """(obey?, why not, since when): the reason and the time the doubt began (for the detection delay).
        judge_silence False (the drive's own loop has just stalled): a heartbeat silence is no verdict yet,
        obey is None (neither fall back nor obey again); an alarm or a token gone still is."""
        for s, t in list(self.others.items()):
            if now - t > self.hb_timeout_ns:
                del self.others[s]
        if len(self.tokens) > 1:
            self._alarm(now, f"{len(self.tokens)} monitor incarnations live (liveliness tokens)")
        if self.others:
            self._alarm(now, f"monitor incarnation {next(iter(self.others))} beside the live {self.sid}")
        if now < self.alarm_until:
            return False, f"ALARM: {self.alarm_why}", self.alarm_since
        if self.sid is None or self.sid not in self.tokens.values():
            return False, "liveliness token gone", self.token_gone_ns
        if now - self.hb_ns > self.hb_timeout_ns:
            if not judge_silence:
                return None, "", 0
            return False, f"heartbeat silent for {(now - self.hb_ns) / 1e6:.0f} ms", self.hb_ns + self.hb_timeout_ns
        return True, "", 0
