"""The monitor's heartbeat thread (`Heartbeat`): it beats only while the processing loop proves it is alive."""
from __future__ import annotations

import logging
import threading
import time

from core import wire

log = logging.getLogger("propvent.monitor")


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

