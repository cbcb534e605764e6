"""Real-time plant: publishes motor samples and truth over Zenoh at a fixed rate, obeys switch commands.

Fixed rate without coordinated omission (REFERENCE.md section 2): sample i is scheduled at
t0 + i / rate, carries that scheduled time, is never skipped; lateness (send time minus scheduled
time) is measured and reported separately from losses. Commands are received from a channel in
this loop, never inside a Zenoh callback; malformed or stale ones are logged and not applied.
"""
from __future__ import annotations

import json
import logging
import signal
import time

import numpy as np

from plant_sim.plant import MODES, Plant
from plant_sim.truth import StateLabeler
from propvent import net, wire

log = logging.getLogger("propvent.sim")


class RealtimePlant:
    """Plant + Zenoh I/O for one thruster. `run(duration)` blocks; `stop()` ends it from a signal."""

    def __init__(self, params, condition, sea="regular", seed=0, rate=1000.0, batch=1, vessel="fantasy",
                 thruster="pod1", prefix="propvent", zenoh_config=None, listen=None, connect=None,
                 max_command_age=1.0):
        self.plant = Plant(params, [condition], sea, seed, rate)
        self.rate, self.batch, self.max_age = rate, int(batch), max_command_age
        self.keys = {t: wire.key(prefix, vessel, thruster, t) for t in ("motor", "truth", "cmd", "alive")}
        self.session = net.open_session(zenoh_config, listen, connect)
        self.pub_motor = self.session.declare_publisher(self.keys["motor"])
        self.pub_truth = self.session.declare_publisher(self.keys["truth"])
        self.sub_cmd = self.session.declare_subscriber(self.keys["cmd"])
        self.token = self.session.liveliness().declare_token(self.keys["alive"] + "/plant")
        self.labeler = StateLabeler()
        self.stats = {"samples": 0, "messages": 0, "commands_applied": 0, "commands_rejected": 0,
                      "mode_changes": 0, "late_over_period": 0}
        self.last_cmd_seq = -1
        self.lateness_us: list[float] = []
        self._stop = False

    def stop(self, *_):
        self._stop = True

    def _poll_commands(self):
        while True:
            s = self.sub_cmd.try_recv()
            if s is None:
                return
            try:
                cmd = wire.decode_command(s.payload.to_bytes(), max_age_s=self.max_age, last_seq=self.last_cmd_seq)
            except wire.WireError as e:
                self.stats["commands_rejected"] += 1
                log.warning("rejected command: %s", e)
                continue
            self.last_cmd_seq = cmd["seq"]
            if MODES[int(self.plant.target[0])] != cmd["mode"]:
                self.stats["mode_changes"] += 1
            self.plant.set_mode(cmd["mode"])
            self.stats["commands_applied"] += 1
            log.info("command seq %d: mode %s (state %d, sample %d)", cmd["seq"], cmd["mode"], cmd["state"], cmd["sample_seq"])

    def run(self, duration: float | None = None, start_delay=0.2) -> dict:
        """Publish until `duration` s of samples are out (None: until stopped)."""
        total = None if duration is None else int(round(duration * self.rate))
        period_ns = 1e9 / self.rate
        t0 = time.monotonic_ns() + int(start_delay * 1e9)
        i = 0
        while not self._stop and (total is None or i < total):
            k = self.batch if total is None else min(self.batch, total - i)
            due = t0 + int((i + k - 1) * period_ns)  # a message goes out when its last sample is due
            wait = (due - time.monotonic_ns()) / 1e9
            if wait > 0:
                time.sleep(wait)
            self._poll_commands()
            out = self.plant.step(k)
            mode = MODES[int(self.plant.target[0])]
            samples, truths = [], []
            for j in range(k):
                seq = i + j
                samples.append(wire.sample(seq, t0 + int(seq * period_ns), out["t_sim"][0, j], out["i_abc"][0, j],
                                           out["speed_rpm"][0, j], mode))
                lvl = int(out["level"][0, j])
                truths.append(wire.truth(seq, out["t_sim"][0, j], {f: out[f][0, j] for f in wire.TRUTH_FIELDS}, lvl, mode))
                for a, b, st in self.labeler.update(seq, lvl):
                    if st in (2, 4):
                        truths.append(wire.resolve(a, b, st))
            self.pub_motor.put(wire.encode_samples(samples))
            sent = time.monotonic_ns()
            self.pub_truth.put(wire.pack(truths[0]) if len(truths) == 1 else wire.pack({"v": wire.VERSION, "batch": truths}))
            late = (sent - due) / 1e3
            self.lateness_us.append(late)
            if late > period_ns / 1e3:
                self.stats["late_over_period"] += 1
            i += k
            self.stats["samples"] = i
            self.stats["messages"] += 1
        tail = [wire.resolve(a, b, st) for a, b, st in self.labeler.finish()]
        if tail:
            self.pub_truth.put(wire.pack({"v": wire.VERSION, "batch": tail}))
        lat = np.array(self.lateness_us) if self.lateness_us else np.zeros(1)
        self.stats.update({"lateness_us_p50": float(np.percentile(lat, 50)), "lateness_us_p99": float(np.percentile(lat, 99)),
                           "lateness_us_max": float(lat.max()), "final_mode": MODES[int(self.plant.target[0])]})
        return self.stats

    def close(self):
        self.token.undeclare()
        self.session.close()


def main(args, params, condition):
    """`propvent sim`: run until --duration or Ctrl-C, then print the stats as one JSON line."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s sim %(levelname)s %(message)s")
    rt = RealtimePlant(params, condition, args.sea, args.seed, args.rate, args.batch, args.vessel, args.thruster,
                       args.prefix, args.zenoh_config, args.listen, args.connect, args.max_command_age)
    signal.signal(signal.SIGINT, rt.stop)
    signal.signal(signal.SIGTERM, rt.stop)
    log.info("publishing %s at %g Hz (batch %d), condition %s, %s sea, seed %d", rt.keys["motor"], args.rate,
             args.batch, condition, args.sea, args.seed)
    try:
        stats = rt.run(args.duration)
    finally:
        rt.close()
    print(json.dumps({"sim": stats}), flush=True)
    return 0
