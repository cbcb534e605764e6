"""The drill's outages: the monitor frozen (SIGSTOP) and killed (-9), the plant and the router killed
and restarted, each timed through watch.py's observer (the fail-safe from the plant's motor stream, the
recovery from the states). A part of `Drill` (orchestration.py), which starts the processes."""
from __future__ import annotations

import math
import os
import signal
import time


class Outages:
    """The outage rounds of `Drill`; they use its processes (`_start`, `_kill`, `_monitor_pid`,
    `_snapshot`), its observer (`watch`) and its tallies."""

    def _wait_adverse(self, timeout):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            adv = self._still_adverse(self.names)
            if adv:
                return adv
            time.sleep(0.01)
        return []

    def _still_adverse(self, names):
        """Of `names`, those the drive still shows adverse now: one the monitor switched to normal since
        `_wait_adverse` has no fail-safe to time (run 10 of the loaded drill timed one such as inf)."""
        return [n for n in names if self.watch.motor[n] and self.watch.motor[n][2] == "adverse"]

    def _failsafe_time(self, t_loss, names, timeout=5.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            with self.watch.lock:
                done = {n: t for t, n, mode in self.watch.mode_changes if t >= t_loss and mode == "normal" and n in names}
            if len(done) == len(names):
                return [1e3 * (t - t_loss) for t in done.values()]
            time.sleep(0.005)
        return [math.inf]

    def freeze_monitor(self):
        adv = self._wait_adverse(self.d["cycle"] / 10)
        pid = self._monitor_pid()
        adv = self._still_adverse(adv)
        t = time.monotonic()
        os.kill(pid, signal.SIGSTOP)
        self.faults["freeze monitor (SIGSTOP 1 s)"] = self.faults.get("freeze monitor (SIGSTOP 1 s)", 0) + 1
        if adv:
            self.failsafe_ms += self._failsafe_time(t, adv, 1.0)
        else:
            self.notes.append("freeze: no thruster was adverse; fail-safe not timed")
        time.sleep(max(0.0, t + 1.0 - time.monotonic()))
        os.kill(pid, signal.SIGCONT)
        self._sleep(2.0)

    def kill_monitor(self):
        """kill -9 the monitor incarnation; its supervisor forks the next. Timed: the fail-safe, the new
        incarnation's first heartbeat after the kill (the drive obeys again), states flowing after that,
        and its first decision past the warm-up its windows need."""
        adv = self._wait_adverse(self.d["cycle"] / 10)
        self.mon_final.append(self._snapshot("monitor"))
        old = self.watch.hb[0] if self.watch.hb else None
        pid = self._monitor_pid()
        adv = self._still_adverse(adv)       # the snapshot took a while: the monitor may have switched
        t = time.monotonic()
        os.kill(pid, signal.SIGKILL)
        self.faults["kill -9 monitor"] = self.faults.get("kill -9 monitor", 0) + 1
        if adv:
            self.failsafe_ms += self._failsafe_time(t, adv)
        else:
            self.notes.append("monitor kill: no thruster was adverse; fail-safe not timed")
        new = lambda: next((s for s, t0 in list(self.watch.hb_first.items()) if s != old and t0 > t), None)  # noqa: E731
        while time.monotonic() < t + 60 and new() is None:
            time.sleep(0.01)
        sid = new()
        if sid is None:
            self.recovery["monitor"].append(math.inf)
            self.monitor_ready_s.append(math.inf)
            return
        ready = self.watch.hb_first[sid]
        self.monitor_ready_s.append(ready - t)
        done = self._wait_states(ready, monitor_sid=sid)
        self.recovery["monitor"].append(math.inf if done is None else done - ready)
        end = time.monotonic() + 60
        while time.monotonic() < end and self.watch.first_decision(sid) is None:
            time.sleep(0.05)
        first = self.watch.first_decision(sid)
        self.monitor_decision_s.append(math.inf if first is None else first - ready)
        self._sleep(2.0)

    def kill_plant(self):
        self.sim_final.append(self._snapshot("plant"))
        self._kill("plant")
        t_start = self._start("plant")
        old = {n: (self.watch.motor[n] or (None,))[0] for n in self.names}
        end = time.monotonic() + 60
        while time.monotonic() < end and not all(self.watch.motor[n] and self.watch.motor[n][0] != old[n] for n in self.names):
            time.sleep(0.01)
        first = max((self.watch.motor[n] or (0, 0, 0, math.inf))[3] for n in self.names)
        sids = {n: self.watch.motor[n][0] for n in self.names if self.watch.motor[n]}
        done = self._wait_states(first, plant_sids=sids)
        self.recovery["plant"].append(math.inf if done is None else done - first)
        self.notes.append(f"plant restart: {first - t_start:.1f} s from start to its first samples")
        self._sleep(2.0)

    def kill_router(self):
        s0 = self._snapshot("monitor")
        self._kill("router")
        t = self._start("router")
        time.sleep(0.3)
        done = self._wait_states(t + 0.3)
        self.recovery["router"].append(math.inf if done is None else done - t)
        self._sleep(2.0)
        s1 = self._snapshot("monitor")
        if s0.get("sid") == s1.get("sid") and s0:
            self.outage_lost += s1["counts"]["lost"] - s0["counts"]["lost"]
