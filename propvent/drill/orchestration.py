"""The drill's orchestration: the processes (router, plant, monitor) with throw-away credentials, the
schedule of faults, and the attacks (what attacks.py makes, sent with the right identity); the kills,
freezes and restarts are outages.py's."""
from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from propvent.core import config, net, wire
from propvent.core.realtime import rss_mb
from propvent.demo import check_model, propvent_cmd
from propvent.drill.attacks import FORGED_SEQ, LIES, foreign_motor, forged_commands, hostile, invalid_commands, lie
from propvent.drill.outages import Outages
from propvent.drill.scoring import score
from propvent.drill.watch import Watch


class Drill(Outages):
    def __init__(self, a):
        self.a = a
        rt = config.load("runtime.toml")
        self.d = rt["drill"]
        self.prefix, self.vessel = rt["topics"]["prefix"], rt["topics"]["vessel"]
        self.names = wire.thruster_names(rt["topics"]["thruster"], a.thrusters)
        self.out = Path(a.out)
        self.out.mkdir(parents=True, exist_ok=True)
        for role in ("router", "plant", "monitor"):      # this run's logs only (each restart appends to them)
            (self.out / f"{role}.log").write_text("")
        self.work = Path(tempfile.mkdtemp(prefix="propvent-drill-"))
        # one per-monitor identity, bound to the thrusters the drill's monitor serves (issue 20 item 1)
        self.creds = net.make_credentials(self.work / "credentials", monitors=[self.names], vessel=self.vessel,
                                          prefix=self.prefix)
        self.creds["monitor"] = self.creds["monitor1"]
        self.ep = f"tcp/127.0.0.1:{net.free_port()}"
        self.model = check_model(a.model)[0]
        from propvent.chain.model_file import load_model, settings_for
        self.mode_window = float(config.load("runtime.toml")["monitor"]["mode_window"])
        self.warmup_s = settings_for(load_model(self.model)[1]).warmup_seconds   # a restarted monitor's first decision
        self.procs: dict[str, subprocess.Popen] = {}
        self.logs = {}
        self.rng = random.Random(0)
        self.t0 = time.monotonic()
        self.faults: dict[str, int] = {}
        self.failsafe_ms: list[float] = []
        self.recovery: dict[str, list[float]] = {"monitor": [], "plant": [], "router": []}
        self.monitor_ready_s: list[float] = []         # kill -9 of an incarnation to the next one's first heartbeat
        self.monitor_decision_s: list[float] = []      # that first heartbeat to its first decision past the warm-up
        self.monitor_cold_start_s: float | None = None  # the supervisor's start to the first heartbeat
        self.crashes: list[str] = []
        self.bad_sent = self.bad_counted = 0
        self.blocked_sent = self.blocked_counted = 0
        self.mon_final: list[dict] = []       # one summary per monitor incarnation
        self.sim_final: list[dict] = []
        self.outage_lost = 0
        self.memory: dict[str, list] = {"monitor": [], "plant": [], "router": []}
        self.notes: list[str] = []
        self.slow_sub_failsafes = 0
        self.loaders: list[subprocess.Popen] = []     # --load: busy loops, not restarted, killed at the end
        self.fault_failsafes = 0                      # plant fail-safes while a fault ran (the rest are spurious)
        # the insider (issue 20): one dict per round
        self.impostor_rounds: list[dict] = []
        self.lie_rounds: list[dict] = []
        self.flood_rounds: list[dict] = []

    # processes
    def _start(self, role):
        log = open(self.out / f"{role}.log", "a")
        self.logs[role] = log
        if role == "router":
            # the product's own router (a cold start of ~0.3 s of imports, not the drill's ~2 s)
            cmd = propvent_cmd("router", "--listen", self.ep, "--passwords", self.creds["dictionary"],
                               "--prefix", self.prefix, "--acl", self.creds["acl"])
        elif role == "monitor":
            # identify: the drive spends most of a ventilating run in adverse mode, so every fault strikes
            # with commands flowing and the fail-safe has a mode to fall back from (the drill judges the
            # command path, not the switching strategy)
            # --supervise: what a deployment runs (a killed incarnation is forked again from the prepared
            # supervisor, monitor/supervisor.py); the faults strike the incarnation (_monitor_pid)
            cmd = propvent_cmd("monitor", "--supervise", "--model", str(self.model), "--strategy", "identify",
                               "--thrusters", str(self.a.thrusters),
                               "--connect", self.ep, "--zenoh-config", self.creds["monitor"], "--json",
                               "--summary-json", str(self.work / "monitor.json"),
                               "--rerun", str(self.work / "rec" / "drill.rrd"))
        else:
            cmd = propvent_cmd("sim", "--condition", self.a.condition, "--thrusters", str(self.a.thrusters),
                               "--batch", str(getattr(self.a, "batch", 1)),
                               "--connect", self.ep, "--zenoh-config", self.creds["plant"],
                               "--summary-json", str(self.work / "sim.json"))
        self.procs[role] = subprocess.Popen(cmd, stdout=log, stderr=log, text=True)
        return time.monotonic()

    def _monitor_pid(self, timeout: float = 30.0) -> int:
        """The monitor incarnation's pid: the supervisor's child (the supervisor itself until it has forked)."""
        sup = self.procs["monitor"].pid
        end = time.monotonic() + timeout
        while True:
            try:
                kids = Path(f"/proc/{sup}/task/{sup}/children").read_text().split()
            except OSError:
                kids = []
            if kids or time.monotonic() > end:
                return int(kids[0]) if kids else sup
            time.sleep(0.01)

    def _alive_check(self):
        for role, p in self.procs.items():
            if p.poll() is not None:
                self.crashes.append(f"{role} exited with {p.returncode} at {time.monotonic() - self.t0:.0f} s")
                self._start(role)

    def _snapshot(self, role) -> dict:
        """The process's own statistics, fresh (SIGUSR1 makes it write its summary file)."""
        path = self.work / ("monitor.json" if role == "monitor" else "sim.json")
        before = path.stat().st_mtime_ns if path.exists() else 0
        p = self.procs[role]
        if p.poll() is None:
            p.send_signal(signal.SIGUSR1)
            deadline = time.monotonic() + 3.0
            while time.monotonic() < deadline and (not path.exists() or path.stat().st_mtime_ns == before):
                time.sleep(0.05)
        try:
            d = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            return {}
        return d.get("sim", d)

    def _kill(self, role, sig=signal.SIGKILL):
        p = self.procs[role]
        p.send_signal(sig)
        p.wait(timeout=30)
        self.faults[f"kill -9 {role}"] = self.faults.get(f"kill -9 {role}", 0) + 1

    def _sleep(self, s):
        end = time.monotonic() + s
        while time.monotonic() < end:
            time.sleep(min(0.2, max(0.0, end - time.monotonic())))
            self._alive_check()

    def _wait_states(self, since, timeout=30.0, **kw) -> float | None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.watch.states_flowing(since, **kw):
                return time.monotonic()
            time.sleep(0.01)
        return None

    def _memory(self):
        for role, p in self.procs.items():
            m = rss_mb(self._monitor_pid(0.0) if role == "monitor" else p.pid)
            if m is not None:
                self.memory[role].append((round(time.monotonic() - self.t0, 1), p.pid, round(m, 1)))

    # faults
    def flood(self):
        sent_to = self.names
        snap0 = self._snapshot("monitor")
        n = self.a.flood
        for i in range(n):
            name = sent_to[i % len(sent_to)]
            mot = self.watch.motor[name]
            sid, newest = (mot[0], mot[1]) if mot else (1, 0)
            topic, payload, cat = hostile(self.rng, sid, newest, i)
            self.pub_plant[(name, topic)].put(payload)
            self.faults[f"hostile: {cat}"] = self.faults.get(f"hostile: {cat}", 0) + 1
        # the same from an identity that may not publish samples: the router drops them
        m = n // 10
        for i in range(m):
            name = sent_to[i % len(sent_to)]
            mot = self.watch.motor[name]
            topic, payload, cat = hostile(self.rng, mot[0] if mot else 1, mot[1] if mot else 0, i)
            self.pub_obs[(name, topic)].put(payload)
        self.faults["hostile from an unauthorised client"] = self.faults.get("hostile from an unauthorised client", 0) + m
        self._sleep(3.0)
        snap1 = self._snapshot("monitor")
        if snap0.get("sid") == snap1.get("sid") and snap0:
            self.bad_sent += n
            self.bad_counted += snap1["bad"] - snap0["bad"]
            self.blocked_sent += m
        else:
            self.notes.append("a flood straddled a monitor restart: not counted")

    def forge(self):
        hb = self.watch.hb
        for name in self.names:
            mot = self.watch.motor[name]
            sid, newest = (mot[0], mot[1]) if mot else (1, 0)
            msgs = forged_commands(hb[0] if hb else 1, sid, newest, 250)
            for b in msgs:
                self.pub_obs[(name, "cmd")].put(b)
            self.faults["forged command (unauthorised client)"] = self.faults.get("forged command (unauthorised client)", 0) + len(msgs)
            bad = invalid_commands(hb[0] if hb else 1, sid, newest, 250, self.rng)
            for b in bad:
                self.pub_mon[(name, "cmd")].put(b)
            self.faults["invalid command (monitor identity)"] = self.faults.get("invalid command (monitor identity)", 0) + len(bad)
        self._sleep(1.0)

    def slow_subscriber(self):
        """An authorised observer that subscribes to everything and stops reading: the router closes
        its link (configs/runtime.toml [zenoh] router_block_close) instead of holding up the others."""
        import zenoh
        fs0 = self._snapshot("plant").get("failsafes", 0)
        s = net.open_session(self.creds["observer"], connect=self.ep)
        sub = s.declare_subscriber(f"{self.prefix}/**", zenoh.handlers.FifoChannel(1))
        self._sleep(5.0)
        sub.undeclare()
        s.close()
        self.faults["slow subscriber (never reads, 5 s)"] = self.faults.get("slow subscriber (never reads, 5 s)", 0) + 1
        self.slow_sub_failsafes += self._snapshot("plant").get("failsafes", 0) - fs0

    def _count(self, kind, n=1):
        self.faults[kind] = self.faults.get(kind, 0) + n

    def impostor(self):
        """A second monitor holding the real one's (stolen) credentials, beside it for 3 s: its own liveliness
        token, heartbeats at ~450 Hz and adverse commands answering the newest samples (seq >= FORGED_SEQ).
        The drive must fall back (an alarm) and apply none of them; timed from the token's declaration."""
        adv = self._wait_adverse(self.d["cycle"] / 10)
        p0 = self._snapshot("plant")
        key = lambda n, t: wire.key(self.prefix, self.vessel, n, t)   # noqa: E731
        s = net.open_session(self.creds["monitor"], connect=self.ep)
        isid = wire.new_id()
        hb = [net.publisher(s, key(n, "heartbeat"), "heartbeat") for n in self.names]
        cmd = {n: net.publisher(s, key(n, "cmd"), "control") for n in self.names}
        t = time.monotonic()
        toks = [s.liveliness().declare_token(f"{key(n, 'alive')}/monitor/{isid}") for n in self.names]
        sent = beats = 0
        while time.monotonic() < t + 3.0:
            beats += 1
            for p in hb:
                p.put(wire.heartbeat(isid, beats))
            if beats % 5 == 0:
                for n in self.names:
                    mot = self.watch.motor[n]
                    if mot:
                        cmd[n].put(wire.pack(wire.command(isid, FORGED_SEQ + sent, mot[0], mot[1], "adverse", 3)))
                        sent += 1
            time.sleep(0.002)
        for tok in toks:
            tok.undeclare()
        s.close()
        self._count("impostor monitor (stolen credentials, 3 s)")
        self._count("impostor commands", sent)
        fs = self._failsafe_time(t, adv, 0.5) if adv else []
        if not adv:
            self.notes.append("impostor: no thruster was adverse; its fail-safe not timed")
        self._sleep(2.5)           # alarm_hold, then the real monitor is obeyed again
        p1 = self._snapshot("plant")
        same = p0.get("sid") == p1.get("sid") and p0
        self.impostor_rounds.append({
            "commands_sent": sent, "heartbeats_sent": beats * len(self.names), "failsafe_ms": [round(x, 1) for x in fs],
            "applied": sum(1 for a in p1.get("applied", []) if a[0] == isid),
            "alarms": p1.get("alarms", 0) - p0.get("alarms", 0) if same else None})

    def lying_plant(self):
        """The plant's identity lies on the real stream ids, one lie per thruster every 50 ms (attacks.lie):
        2.5 s of field lies (a jump inside the slack, t_ns, t_sim, period), then 1.5 s of mode lies, each
        scored on its own. Each must be one suspect message and cost the real stream nothing."""
        self._lies("fields", LIES[:4], 2.5)
        self._lies("mode", LIES[4:], 1.5)

    def _lies(self, kind, cats, seconds):
        m0 = self._snapshot("monitor")
        sent, i, mode_lies = 0, 0, []
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            for n in self.names:
                mot, head = self.watch.motor[n], self.watch.head[n]
                if mot and head:
                    # a mode lie only while the monitor has wanted normal for longer than its guard's
                    # [monitor] mode_window (+1 s): else "adverse" may be what it told the drive within that
                    # window, and then it is no lie the stream can tell (with 1 s, 35 of 72 were such, loaded host)
                    calm = time.monotonic() - self.watch.wanted_adverse[n] > self.mode_window + 1.0
                    payload, cat = lie(mot[0], mot[1], head, mot[2] if calm else "adverse", cats[i % len(cats)])
                    if payload is not None:
                        self.pub_plant[(n, "motor")].put(payload)
                        sent += 1
                        self._count(f"lie: {cat}")
                        if cat == "mode_lie":
                            mode_lies.append((n, time.monotonic()))
            i += 1
            time.sleep(0.05)
        self._sleep(1.5)
        m1 = self._snapshot("monitor")
        if not (m0 and m0.get("sid") == m1.get("sid")):
            self.notes.append(f"{kind} lies straddled a monitor restart: not counted")
            return
        d = {k: m1["counts"].get(k, 0) - m0["counts"].get(k, 0)
             for k in ("suspect", "replayed", "far_jump", "foreign_stream", "lost", "contested", "stream_ends",
                       "overlapped")}
        # a mode lie that met a command to adverse on its way (sent up to mode_window after one, or just
        # before one arrived) is what the drive may truly show: no stream can tell it, so it is "plausible"
        plausible = sum(1 for n, t in mode_lies if self.watch.adverse_near(n, t, self.mode_window, 0.5))
        self.lie_rounds.append({"kind": kind, "sent": sent, **d, **({"plausible": plausible} if kind == "mode" else {})})

    def foreign_flood(self):
        """The plant's identity floods every motor key with a stream id nobody started, at [drill]
        foreign_flood_rate for 5 s: the monitor must not adopt it and keep serving the real stream."""
        m0, p0 = self._snapshot("monitor"), self._snapshot("plant")
        seen0 = self.watch.progress()
        t0 = time.monotonic()
        fsid = wire.new_id()
        msgs = [foreign_motor(fsid, j) for j in range(1000)]
        sent = 0
        per_tick = max(1, int(float(self.d["foreign_flood_rate"]) * 0.01 / len(self.names)))   # per key per 10 ms
        tick = t0
        while time.monotonic() < t0 + 5.0:
            for n in self.names:
                pub = self.pub_plant[(n, "motor")]
                for b in msgs[:per_tick]:
                    pub.put(b)
                sent += per_tick
            msgs = msgs[per_tick:] + msgs[:per_tick]
            tick += 0.01
            time.sleep(max(0.0, tick - time.monotonic()))
        t1 = time.monotonic()
        self._count("foreign-id flood messages (plant identity)", sent)
        self._sleep(2.0)
        seen1 = self.watch.progress()
        m1, p1 = self._snapshot("monitor"), self._snapshot("plant")
        if not (m0 and m0.get("sid") == m1.get("sid")):
            self.notes.append("foreign flood straddled a monitor restart: not counted")
            return
        c0, c1 = m0["counts"], m1["counts"]
        # served: what the monitor decided over the flood and 2 s after it, against what the plant sent
        # meanwhile, both read by the observer at the same two moments (the processes' own snapshots are
        # taken a moment apart: 0.98-1.07 from them, on a loaded host)
        both = [n for n in seen0 if n in seen1 and seen0[n][0] == seen1[n][0]]
        plant_sent = sum(seen1[n][1] - seen0[n][1] for n in both)
        decided = sum(seen1[n][2] - seen0[n][2] for n in both)
        self.flood_rounds.append({
            "sent": sent, "rate_per_s": round(sent / max(1e-9, t1 - t0)),
            "flooded": c1.get("flooded", 0) - c0.get("flooded", 0),
            "foreign_stream": c1.get("foreign_stream", 0) - c0.get("foreign_stream", 0),
            "streams_adopted": c1.get("streams", 0) - c0.get("streams", 0),
            "stream_ends": c1.get("stream_ends", 0) - c0.get("stream_ends", 0),
            "served": round(decided / plant_sent, 3) if plant_sent > 0 else None,
            "lost": c1["lost"] - c0["lost"],
            "plant_failsafes": p1.get("failsafes", 0) - p0.get("failsafes", 0) if p0.get("sid") == p1.get("sid") else None})

    def run(self) -> dict:
        for _ in range(int(getattr(self.a, "load", 0) or 0)):     # a defined loaded host: N busy loops
            self.loaders.append(subprocess.Popen([sys.executable, "-c", "while True: pass"],    # at normal priority
                                                 preexec_fn=lambda: os.setpriority(os.PRIO_PROCESS, 0, 0)))   # under `nice -n -10 propvent drill` too
        self._start("router")
        time.sleep(1.0)
        self.session_obs = net.open_session(self.creds["observer"], connect=self.ep)
        self.session_plant = net.open_session(self.creds["plant"], connect=self.ep)
        self.session_mon = net.open_session(self.creds["monitor"], connect=self.ep)
        self.watch = Watch(self.session_obs, self.prefix, self.vessel, self.names)
        key = lambda n, t: wire.key(self.prefix, self.vessel, n, t)   # noqa: E731
        # blocking congestion control: every hostile message is delivered (none silently dropped)
        self.pub_plant = {(n, t): net.publisher(self.session_plant, key(n, t)) for n in self.names for t in ("motor", "truth")}
        self.pub_obs = {(n, t): net.publisher(self.session_obs, key(n, t)) for n in self.names for t in ("motor", "truth", "cmd")}
        self.pub_mon = {(n, "cmd"): net.publisher(self.session_mon, key(n, "cmd"), "control") for n in self.names}
        t_cold = self._start("monitor")
        self._start("plant")
        if self._wait_states(0.0, timeout=120) is None:
            raise RuntimeError(f"the monitor's states never flowed; see {self.out}/monitor.log and sim.log")
        end = time.monotonic() + 10                # the states may flow a beat before the first heartbeat is seen
        while not self.watch.hb_first and time.monotonic() < end:
            time.sleep(0.01)
        if self.watch.hb_first:
            self.monitor_cold_start_s = min(self.watch.hb_first.values()) - t_cold
        self.t0 = time.monotonic()
        self._sleep(3.0)
        self._memory()
        cycle = min(float(self.d["cycle"]), self.a.duration)
        plan = [(0.04, self.flood), (0.10, self.impostor), (0.18, self.forge), (0.22, self.lying_plant),
                (0.28, self.foreign_flood), (0.38, self.slow_subscriber), (0.46, self.freeze_monitor),
                (0.54, self.kill_monitor), (0.68, self.kill_plant), (0.84, self.kill_router)]
        events = sorted((c * cycle + f * cycle, fn) for c in range(int(self.a.duration // cycle)) for f, fn in plan)
        next_mem = time.monotonic() + 10
        for at, fn in events:
            while time.monotonic() - self.t0 < at:
                self._sleep(0.5)
                if time.monotonic() >= next_mem:
                    self._memory()
                    next_mem += 10
            print(f"drill: {time.monotonic() - self.t0:6.0f} s  {fn.__name__}", flush=True)
            p0 = self._snapshot("plant")
            fn()
            p1 = self._snapshot("plant")
            if p0.get("sid") == p1.get("sid"):
                self.fault_failsafes += p1.get("failsafes", 0) - p0.get("failsafes", 0)
            else:                                 # the plant was restarted: its old self's last count too
                self.fault_failsafes += p1.get("failsafes", 0) + self.sim_final[-1].get("failsafes", 0) - p0.get("failsafes", 0)
            self._memory()
        while time.monotonic() - self.t0 < self.a.duration:
            self._sleep(0.5)
            if time.monotonic() >= next_mem:
                self._memory()
                next_mem += 10
        self._memory()
        return self.finish()

    def finish(self) -> dict:
        self.mon_final.append(self._snapshot("monitor"))
        self.sim_final.append(self._snapshot("plant"))
        for role in ("plant", "monitor"):
            p = self.procs[role]
            p.send_signal(signal.SIGINT)
            try:
                rc = p.wait(timeout=60)
            except subprocess.TimeoutExpired:
                p.kill()
                rc = "killed after 60 s"
            if rc != 0:
                self.crashes.append(f"{role} did not stop cleanly on SIGINT ({rc})")
        try:
            final = json.loads((self.work / "monitor.json").read_text())
            self.mon_final[-1] = final
        except (OSError, json.JSONDecodeError):
            pass
        self.watch.close()
        for s in (self.session_obs, self.session_plant, self.session_mon):
            s.close()
        self.procs["router"].send_signal(signal.SIGTERM)
        self.procs["router"].wait(timeout=30)
        segs = sorted((self.work / "rec" / "drill").glob("*.rrd"))
        cli = Path(sys.executable).parent / "rerun"
        verified = sum(subprocess.run([str(cli), "rrd", "verify", str(f)], capture_output=True).returncode == 0
                       for f in segs) if cli.exists() else None
        return score(self, segs, verified)
