"""The monitor's heartbeat: sent at `heartbeat_rate` only while the processing loop proves it is alive.

The loop calls `loop_alive()` every time round (at least every 20 ms when idle) and `allow(k, ok)`
for each thruster (no heartbeat for a contested or blind stream, so its drive falls back); a beat is
sent only while the last `loop_alive()` is younger than `[monitor] loop_stall`. A hung loop stops the
heartbeat after loop_stall; a killed or frozen monitor stops it at once.

One loop (`Heartbeat._beat`), run in one of two places:
- a forked sender (the monitor connects to a router, as deployed): a small process with a
  Zenoh session of its own (the monitor's credentials), reading the loop's mark from shared memory.
  It needs no interpreter lock of the monitor's, so a processing thread that the scheduler
  deschedules while it holds the lock cannot delay a beat (issue 20 item 4, the loaded host; the
  heartbeats lost there were Zenoh's, core/net.py `publisher` says how, and
  `python -m propvent.bench_heartbeat` measures both). It dies with the monitor
  (PR_SET_PDEATHSIG), beats no more while the monitor is stopped (SIGSTOP: /proc), and ends when
  the monitor closes its pipe.
- a thread of the monitor (it listens as a peer and the plant connects to it: a second session
  would need a router to reach the plant).
"""
from __future__ import annotations

import gc
import logging
import mmap
import os
import signal
import struct
import threading
import time

from ..core import net, wire
from ..core.realtime import die_with_parent, process_stopped, set_niceness

log = logging.getLogger("propvent.monitor")


def gc_pauses_logged(longer_than_s: float, limit: int = 100) -> None:
    """Log this process's garbage collections longer than `longer_than_s` (at most `limit`), with their
    generation: the forked sender inherits the monitor's heap (~10^5 tracked objects), which a full
    collection walks, so a late beat can be told from a scheduler's delay by its log."""
    start, logged = [0], [0]

    def note(phase, info):
        if phase == "start":
            start[0] = time.perf_counter_ns()
            return
        took = (time.perf_counter_ns() - start[0]) / 1e9
        if took > longer_than_s and logged[0] < limit:
            logged[0] += 1
            log.warning("heartbeat sender: a garbage collection (generation %d) took %.0f ms", info["generation"], took * 1e3)
    gc.callbacks.append(note)


# shared memory: loop mark (ns), beats withheld, the longest interval between two beats sent (ns), one byte per thruster
_LOOP, _WITHHELD, _MAXGAP, _FLAGS = 0, 8, 16, 24


class Heartbeat:
    """The monitor's heartbeat (see the module's text). `start()` forks a sender with its own session
    (zenoh_config, connect): call it before the monitor opens its Zenoh session (a process forked after
    that would inherit a runtime without its threads); `start(session)` sends from a thread on that
    session. Either way the beats read the same shared state and keys come through a pipe: one loop."""

    def __init__(self, sid: int, period_s: float, loop_stall_s: float, capacity: int,
                 zenoh_config=None, connect=None, retry_s: float = 30.0, nice: int = 0):
        self.sid, self.period, self.stall_ns = sid, float(period_s), int(float(loop_stall_s) * 1e9)
        self.nice = int(nice)           # the forked sender's niceness ([monitor] heartbeat_nice; 0: normal)
        self.capacity = int(capacity)
        self.zenoh_config, self.connect, self.retry_s = zenoh_config, connect, float(retry_s)
        self.shm = mmap.mmap(-1, _FLAGS + self.capacity)
        struct.pack_into("q", self.shm, _LOOP, 0)     # no beat before the loop's first pass
        self.n = 0
        self.pid = 0
        self._thread: threading.Thread | None = None
        self._r, self._w = os.pipe()

    # --- the monitor's side ---------------------------------------------------------------------------
    def start(self, session=None) -> "Heartbeat":
        if session is not None:
            self._thread = threading.Thread(target=self._beat, args=(session, None), name="heartbeat", daemon=True)
            self._thread.start()
            return self
        parent = os.getpid()
        pid = os.fork()
        if pid == 0:
            code = 1
            try:
                os.close(self._w)
                code = self._serve(parent)
            except BaseException:                      # noqa: BLE001 - logged; the monitor notices and stops
                log.exception("heartbeat sender failed")
            finally:
                os._exit(code)
        os.close(self._r)
        self._r = -1
        self.pid = pid
        return self

    def add(self, key: str) -> None:
        """One more thruster's heartbeat key (row k = the order of the calls); allowed until told otherwise."""
        if self.n >= self.capacity:
            raise ValueError(f"heartbeat sender: at most {self.capacity} thrusters")
        self.shm[_FLAGS + self.n] = 1
        self.n += 1
        os.write(self._w, key.encode() + b"\n")

    def allow(self, k: int, ok: bool) -> None:
        self.shm[_FLAGS + k] = 1 if ok else 0

    def loop_alive(self) -> None:
        struct.pack_into("q", self.shm, _LOOP, time.monotonic_ns())

    @property
    def withheld(self) -> int:
        """Beats not sent because the loop had stalled (or the monitor was stopped)."""
        return struct.unpack_from("q", self.shm, _WITHHELD)[0]

    @property
    def longest_gap_s(self) -> float:
        """The longest interval between two beats sent [s]: the sender's own scheduling on this host (a drive
        falls back when it exceeds [watchdog] heartbeat_timeout); beats withheld on purpose reset it."""
        return struct.unpack_from("q", self.shm, _MAXGAP)[0] / 1e9

    def alive(self) -> bool:
        """False once the sender has ended (the monitor then stops: its drives would fall back anyway)."""
        if self._thread is not None:
            return self._thread.is_alive()
        if not self.pid:
            return False
        try:
            return os.waitpid(self.pid, os.WNOHANG) == (0, 0)
        except ChildProcessError:
            return False

    def stop(self) -> None:
        if self._w >= 0:
            os.close(self._w)          # EOF: the sender ends (a process closes its session first)
            self._w = -1
        if self._thread is not None:
            self._thread.join(timeout=1.0)
            if self._thread.is_alive():
                self._r = -1                         # still reading it: left open
            self._thread = None
        if not self.pid and self._r >= 0:            # a thread that has ended, or never started
            os.close(self._r)
            self._r = -1
        if self.pid:
            end = time.monotonic() + 2.0
            while time.monotonic() < end and self.alive():
                time.sleep(0.01)
            if self.alive():
                os.kill(self.pid, signal.SIGKILL)
                os.waitpid(self.pid, 0)
            self.pid = 0

    # --- the sender's side ----------------------------------------------------------------------------
    def _serve(self, parent: int) -> int:
        """The forked sender: its own session, then the beats until the monitor closes the pipe."""
        die_with_parent()
        signal.signal(signal.SIGINT, signal.SIG_IGN)     # the monitor ends it (a shell's ^C reaches both)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        if os.getppid() != parent:
            return 1
        if self.nice:       # before its session's threads start: they inherit it
            why = set_niceness(self.nice)
            if why:
                log.warning("heartbeat sender: %s; it runs at normal priority", why)
        gc_pauses_logged(self.period / 4)
        try:                # the monitor's own session says what it waits for, and why it failed
            session = net.open_session(self.zenoh_config, None, self.connect, retry_s=self.retry_s, say=lambda _: None)
        except ConnectionError:
            return 1
        try:
            return self._beat(session, parent)
        finally:
            session.close()

    def _beat(self, session, parent: int | None) -> int:
        """Beat every period while the loop's mark is fresh (and, in a forked sender, the monitor
        `parent` runs); new keys from the pipe; 0 when the pipe closes, 1 when the parent is gone."""
        os.set_blocking(self._r, False)
        pubs, buf, seq, withheld, last, gap = [], b"", 0, 0, 0, 0
        late_ns, late_logs = int(2 * self.period * 1e9), 0     # an interval beyond 2 periods is logged, timed
        next_t = time.monotonic()
        while True:
            try:
                data = os.read(self._r, 65536)
                if not data:
                    return 0                             # the monitor closed the pipe: stopped
                buf += data
                *keys, buf = buf.split(b"\n")
                pubs += [net.publisher(session, k.decode(), "heartbeat") for k in keys]
            except BlockingIOError:
                pass
            if parent is not None and os.getppid() != parent:
                return 1
            ns, mark = time.monotonic_ns(), struct.unpack_from("q", self.shm, _LOOP)[0]
            if mark == 0:
                pass                                     # the loop has not started yet
            elif ns - mark > self.stall_ns or (parent is not None and process_stopped(parent)):
                withheld += 1
                struct.pack_into("q", self.shm, _WITHHELD, withheld)
                last = 0
            else:
                if last and ns - last > gap:
                    gap = ns - last
                    struct.pack_into("q", self.shm, _MAXGAP, gap)
                if last and ns - last > late_ns and late_logs < 100:    # when this process itself ran late:
                    late_logs += 1          # set beside a drive's silence fail-safe, it names the sender's side
                    log.warning("heartbeat sender: %.0f ms between two beats (period %.0f ms): this process ran late%s",
                                (ns - last) / 1e6, self.period * 1e3, " (further ones are not logged)" if late_logs == 100 else "")
                last = ns
                seq += 1
                hb = wire.heartbeat(self.sid, seq)
                for k, p in enumerate(pubs):
                    if self.shm[_FLAGS + k]:
                        p.put(hb)
            next_t = max(next_t + self.period, time.monotonic() - self.period)
            time.sleep(max(0.0, next_t - time.monotonic()))
