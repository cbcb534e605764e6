"""The drill's observer of the running system (an authorised, read-only Zenoh client)."""
from __future__ import annotations

import collections
import threading
import time

from propvent.core import config, wire
from propvent.core.constants import WARMING
from propvent.monitor.stream_guard import StreamGuard


class Watch:
    """The drill's observer: the newest motor sample (stream, seq, mode) per thruster, the monitor
    state stream and heartbeats, with arrival times (callbacks only record)."""

    def __init__(self, session, prefix, vessel, names):
        self.names = names
        # the monitor's own stream rules (monitor/stream_guard.py, configs/runtime.toml [monitor]), so the
        # observer and the monitor judge a sequence number, a lie or a new stream id alike
        rate = float(config.load("runtime.toml")["publisher"]["rate"])
        self.guards = {n: StreamGuard(rate) for n in names}
        self.motor = {n: None for n in names}       # (sid, newest seq, mode, t)
        self.head = {n: None for n in names}        # (t_ns, t_sim, period_ns) of the newest sample
        self.state = {n: None for n in names}       # (monitor sid, plant sid, t, the mode the monitor wants, sample seq)
        # when a state or a command last said a monitor wants adverse: states are telemetry (decimated, and
        # dropped where a link is congested), commands are not, and the monitor's guard judges a mode by them
        self.wanted_adverse = {n: 0.0 for n in names}
        self.adverse_cmds: dict = {n: collections.deque(maxlen=1000) for n in names}   # arrival times of each
        self.hb = None                              # (monitor sid, t)
        self.hb_first: dict = {}                    # monitor sid -> its first heartbeat's arrival
        self.decided: dict = {}                     # (monitor sid, thruster) -> its first state past the warm-up
        self.mode_changes: list = []                # (t, name, mode)
        self.lock = threading.Lock()
        self.subs = [session.declare_subscriber(wire.key(prefix, vessel, "*", t), cb) for t, cb in
                     (("motor", self._on_motor), ("state", self._on_state), ("heartbeat", self._on_hb),
                      ("cmd", self._on_cmd))]
        # the drive's tokens carry its stream ids: a new stream is adopted only once its token shows it
        self.subs.append(session.liveliness().declare_subscriber(wire.key(prefix, vessel, "*", "alive") + "/plant/*",
                                                                 self._on_token, history=True))

    @staticmethod
    def _name(s):
        return str(s.key_expr).split("/")[-2]

    def _on_motor(self, s):
        t = time.monotonic()
        try:
            m = wire.decode_motor(s.payload.to_bytes())
        except wire.WireError:
            return
        n = self._name(s)
        g = self.guards.get(n)
        if g is None:
            return
        v, m = g.update(m, int(t * 1e9))
        if v.kind not in ("accept", "new_stream"):
            return   # the drill's own hostile messages and lies
        old = self.motor.get(n)
        if old is None or old[2] != m.mode:
            with self.lock:
                self.mode_changes.append((t, n, m.mode))
        self.motor[n] = (m.sid, m.seq + m.n - 1, m.mode, t)
        self.head[n] = (m.t_ns + (m.n - 1) * m.period_ns, m.t_sim + (m.n - 1) * m.period_ns * 1e-9, m.period_ns)

    def _on_token(self, s):
        import zenoh
        parts = str(s.key_expr).rsplit("/", 4)
        g = self.guards.get(parts[-4])
        if g is not None:
            g.plant_token(s.kind == zenoh.SampleKind.PUT, time.monotonic_ns(), wire.token_sid(parts[-1]))

    def _on_state(self, s):
        try:
            st = wire.decode_monitor_state(s.payload.to_bytes())
        except wire.WireError:
            return
        n, t = self._name(s), time.monotonic()
        self.state[n] = (st["sid"], st["plant_sid"], t, st["mode"], st["seq"])
        if st["state"] != WARMING:
            self.decided.setdefault((st["sid"], n), t)
        if st["mode"] != "normal":
            self.wanted_adverse[n] = t

    def _on_cmd(self, s):
        try:
            cmd = wire.decode_command(s.payload.to_bytes())
        except wire.WireError:
            return
        n = self._name(s)
        if cmd["mode"] != "normal" and n in self.adverse_cmds:
            self.wanted_adverse[n] = t = time.monotonic()
            self.adverse_cmds[n].append(t)

    def adverse_near(self, n, t, before, after) -> bool:
        """Whether a command to adverse for thruster n arrived from `before` s before t to `after` s after it."""
        return any(t - before <= c <= t + after for c in list(self.adverse_cmds.get(n, ())))

    def _on_hb(self, s):
        try:
            self.hb = (wire.decode_heartbeat(s.payload.to_bytes())["sid"], time.monotonic())
            self.hb_first.setdefault(self.hb[0], self.hb[1])
        except wire.WireError:
            pass

    def states_flowing(self, since, monitor_sid=None, plant_sids=None) -> bool:
        """Every thruster has a state after `since` (from that monitor / for those plant streams)."""
        for n in self.names:
            st = self.state[n]
            if st is None or st[2] < since or (monitor_sid and st[0] != monitor_sid):
                return False
            if plant_sids and st[1] != plant_sids.get(n):
                return False
        return True

    def close(self):
        for s in self.subs:
            s.undeclare()

    def first_decision(self, monitor_sid) -> float | None:
        """When every thruster had a state past the warm-up from that monitor incarnation (None: not yet)."""
        ts = [self.decided.get((monitor_sid, n)) for n in self.names]
        return None if None in ts else max(ts)

    def progress(self) -> dict:
        """Per thruster (plant stream, the plant's newest seq, the newest seq the monitor decided), both as
        this observer sees them now: one clock, so the monitor's lag shows as a share not served."""
        out = {}
        for n in self.names:
            mot, st = self.motor[n], self.state[n]
            if mot and st and st[1] == mot[0]:
                out[n] = (mot[0], mot[1], st[4])
        return out
