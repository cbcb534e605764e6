"""`propvent watch`: the observer. Connects with its own credentials (the observer user may only
subscribe, configs/acl.json5) and prints what happens on a vessel, one line each:

  alive     a plant or monitor appeared or went away (liveliness tokens)
  state     every --every seconds, per thruster: the monitor's latest state, wanted mode,
            probabilities and latency, and the share of each state since the last line (.../state)
  command   each switch command the monitor sent (.../cmd)
  plant     the mode the plant reports in its samples changed after a command
  FAIL-SAFE the plant's reported mode went to the fallback mode with no command asking for it (the
            plant lost its monitor's heartbeat or token, docs/security.md)

Zenoh callbacks only queue what arrives; the main thread decodes and prints, so a slow terminal
never blocks Zenoh.
"""
from __future__ import annotations

import os
import queue
import signal
import sys
import time

import zenoh

from propvent.core import config, net, wire
from propvent.core.constants import STATE_SHORT, WARMING

COMMAND_EXPLAINS_S = 2.0    # s, a plant mode change this soon after a command for that mode is that command's [est]


def _stamp() -> str:
    t = time.time()
    return time.strftime("%H:%M:%S", time.localtime(t)) + f".{int(t * 1000) % 1000:03d}"


class Watch:
    def __init__(self, fallback: str, every: float, out=sys.stdout):
        self.fallback, self.every, self.out = fallback, every, out
        self.latest: dict[str, dict] = {}
        self.n_states: dict[str, list] = {}     # thruster -> count of states 1..5 (5: warming up) since the last line
        self.plant_mode: dict[str, tuple] = {}  # thruster -> (sid, mode)
        self.last_cmd: dict[str, tuple] = {}    # thruster -> (mode, monotonic time)
        self.lines = 0

    def say(self, thruster: str, kind: str, text: str) -> None:
        print(f"{_stamp()} {thruster:<8} {kind:<9} {text}", file=self.out, flush=True)
        self.lines += 1

    def alive(self, thruster: str, who: str, up: bool) -> None:
        self.say(thruster, "alive", f"{who} {'appeared' if up else 'gone'}")

    def on_state(self, thruster: str, d: dict) -> None:
        counts = self.n_states.setdefault(thruster, [0] * 5)
        counts[d["state"] - 1] += 1
        self.latest[thruster] = d

    def on_command(self, thruster: str, d: dict) -> None:
        self.last_cmd[thruster] = (d["mode"], time.monotonic())
        self.say(thruster, "command", f"#{d['seq']} {d['mode']} (state {d['state']}, answering sample {d['sample_seq']})")

    def on_motor(self, thruster: str, m) -> None:
        prev = self.plant_mode.get(thruster)
        self.plant_mode[thruster] = (m.sid, m.mode)
        if prev is None or prev[0] != m.sid:
            self.say(thruster, "plant", f"samples flowing (stream {m.sid:x}), mode {m.mode}")
            return
        if prev[1] == m.mode:
            return
        cmd = self.last_cmd.get(thruster)
        if cmd and cmd[0] == m.mode and time.monotonic() - cmd[1] < COMMAND_EXPLAINS_S:
            self.say(thruster, "plant", f"mode {prev[1]} -> {m.mode} (the command)")
        elif m.mode == self.fallback:
            self.say(thruster, "FAIL-SAFE", f"plant fell back {prev[1]} -> {m.mode} with no command: it lost its "
                                            f"monitor (heartbeat or liveliness)")
        else:
            self.say(thruster, "plant", f"mode {prev[1]} -> {m.mode} (no command seen)")

    def periodic(self, dt: float) -> None:
        for t, d in sorted(self.latest.items()):
            counts = self.n_states.get(t) or [0] * 5
            n = sum(counts)
            shares = " ".join(f"{STATE_SHORT[k + 1] if k + 1 == WARMING else k + 1}:{c / n:.0%}"
                              for k, c in enumerate(counts) if c) if n else "none"
            p = " ".join(f"{x:.2f}" for x in d["p"])
            self.say(t, "state", f"state {d['state']}, wants {d['mode']}, p [{p}], latency {d['latency_us'] / 1e3:.1f} ms; "
                                 f"last {dt:.0f} s: states {shares} ({n / dt:.0f}/s)")
        self.n_states.clear()


def main(a) -> int:
    rt = config.load("runtime.toml")
    endpoint = a.connect or rt["zenoh"]["default_endpoint"]
    w = Watch(rt["watchdog"]["fallback_mode"], a.every)
    session = net.open_session(a.zenoh_config, connect=endpoint, retry_s=rt["zenoh"]["connect_retry"])
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    depth = len(a.prefix.split("/"))       # the thruster's chunk in prefix/vessel/thruster/topic

    def thruster(key: str) -> str:
        return str(key).split("/")[depth + 1]
    subs = [session.declare_subscriber(wire.key(a.prefix, a.vessel, "*", topic),
                                       lambda s, t=topic: inbox.put((t, str(s.key_expr), s.payload.to_bytes())))
            for topic in ("state", "cmd", "motor")]
    subs.append(session.liveliness().declare_subscriber(
        wire.key(a.prefix, a.vessel, "*", "alive") + "/**",      # alive/<role>/<incarnation id>
        lambda s: inbox.put(("alive", str(s.key_expr), s.kind == zenoh.SampleKind.PUT)), history=True))
    stop = {"flag": False}
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.update(flag=True))
    print(f"propvent watch: {endpoint}, vessel {a.vessel!r}; Ctrl-C stops", flush=True)
    t0 = last = time.monotonic()
    bad = 0
    decode = {"state": wire.decode_monitor_state, "cmd": wire.decode_command, "motor": wire.decode_motor}
    handle = {"state": w.on_state, "cmd": w.on_command, "motor": w.on_motor}
    try:
        while not stop["flag"] and not (a.duration and time.monotonic() - t0 > a.duration):
            try:
                kind, key, payload = inbox.get(timeout=0.2)
            except queue.Empty:
                kind = None
            if kind == "alive":
                w.alive(thruster(key), str(key).split("/")[depth + 3], payload)
            elif kind is not None:
                try:
                    handle[kind](thruster(key), decode[kind](payload))
                except wire.WireError:
                    bad += 1
            now = time.monotonic()
            if a.every and now - last >= a.every:
                w.periodic(now - last)
                last = now
    except BrokenPipeError:                 # `propvent watch | head`: the reader has what it wanted
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    finally:
        for s in subs:
            s.undeclare()
        session.close()
    print(f"propvent watch: stopped; {w.lines} lines, {bad} undecodable messages", flush=True)
    return 0
