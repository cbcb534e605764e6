"""`propvent monitor`: the live monitor beside the plant (or a drive), over Zenoh, run as a service.

Receives motor messages in its own loop, judges each against its stream, runs each thruster's
detection loop (chain/detector.py: the features training uses, the classifier, the switching
strategy) per sample, publishes commands on .../cmd, its state on .../state and a heartbeat on
.../heartbeat, declares a liveliness token, and logs to Rerun in batches (segmented files).

Hostile input changes nothing: monitor/thruster.py (one thruster's Monitor) says how. The files of the service: monitor/chains.py (the models, `Prepared`),
monitor/inbox.py (receiving, `handle_items`), monitor/heartbeat.py, monitor/live_summary.py (status
line, summary, the recording's properties); this one runs them (`run`, `main`).

Service: the monitor outlives the plant and the router (Zenoh reconnects; a silent stream resets
its thruster, which then waits), stops only on SIGINT/SIGTERM or --duration, and then flushes its
recording. A status line every `status_every` s; a human summary at the end (--json FILE: also as JSON; --json -: one JSON line instead).

Three ways to receive (configs/runtime.toml [monitor] receive, or --receive; monitor/inbox.py):
- "poll" (the default): Zenoh's own ring queues, no Python callback; the loop drains them and sleeps
  [monitor] poll_wait when they are empty. A flood then costs the loop a peek per message, and no
  thread takes the interpreter lock from it (docs/results.md, the loaded drill).
- "block": Zenoh callbacks only queue the bytes and the loop waits on that queue; CPU in proportion
  to the load (cold caches after each sleep, docs/results.md "Real time: latency, throughput and the simulator").
- "spin": the loop polls Zenoh's FIFO channels without sleeping: the shortest latency, one busy core.
"""
from __future__ import annotations

import collections
import gc
import json
import logging
import os
import signal
import sys
import time
from pathlib import Path

from ..core import config, net, wire
from ..core.realtime import rss_mb
from ..core.series import Histogram
from .chains import Prepared, chain_text
from .heartbeat import Heartbeat
from .inbox import StateOutbox, handle_items, open_inbox
from .live_summary import human_summary, make_recorder, recording_properties, status_line, summaries_of
from .stream_guard import BAD, FloodBudget  # noqa: F401 - BAD and ring_write: imported from here by tests
from .thruster import Monitor, ring_write  # noqa: F401

log = logging.getLogger("propvent.monitor")


def run(a, prep: Prepared | None = None, report=None) -> dict:
    """The Zenoh loop. One Monitor per thruster, one incarnation id per process; stops on a signal,
    --duration or (if given) --idle-timeout, never because the plant or the router went away.
    prep: what was prepared before (a supervisor's copy); None: prepared here."""
    import zenoh
    prep = prep or Prepared(a)
    match = getattr(a, "match", None)
    names = list(prep.names)
    rt = prep.rt
    mcfg, wd = rt["monitor"], rt["watchdog"]
    capacity = prep.capacity
    # one key expression per process (one subscriber per topic: per-key subscribers cost a Python thread
    # and ~3.7 us of CPU per sample each at 40 thrusters, one wildcard ~1 us): the thruster's own key, the
    # vessel's `*` (several thrusters; the messages of others are dropped unread), or --match's
    chunk = match or (names[0] if len(names) == 1 else "*")
    stop = {"flag": False, "dump": False}
    decimate = config.load("strategy.toml")["switching"]["decimate_state"]
    auto, chains, main_chain = prep.auto, prep.chains, prep.main
    settings, model_path = main_chain.settings, main_chain.model_path
    classifier, trigger, bank = main_chain.classifier, main_chain.trigger, main_chain.bank
    sid = wire.new_id()
    hb_period, loop_stall = 1.0 / float(wd["heartbeat_rate"]), float(mcfg["loop_stall"])
    # through a router (as deployed): the heartbeat from a process of its own, forked before this one's
    # session exists; listening as a peer: from a thread (monitor/heartbeat.py says why)
    heartbeat = Heartbeat(sid, hb_period, loop_stall, capacity, zenoh_config=a.zenoh_config, connect=a.connect,
                          retry_s=rt["zenoh"]["connect_retry"], nice=int(mcfg["heartbeat_nice"]))
    own_sender = bool(a.connect and not a.listen)
    if own_sender:
        heartbeat.start()
    try:
        session = net.open_session(a.zenoh_config, a.listen, a.connect, retry_s=rt["zenoh"]["connect_retry"])
    except BaseException:
        heartbeat.stop()
        raise
    log_every = getattr(a, "rerun_decimate", None)     # None: the configured recording_decimate
    mons: list[Monitor] = []
    index: dict = {}             # motor / truth key -> (kind, thruster)
    tokens = []
    props = dict(getattr(a, "recording_property", None) or [])
    served = [f"{match} (discovered)"] if match else names     # what the recording says this process serves
    rec_name = " ".join([f"{a.vessel} {','.join(served)}:"] + [f"{k}={v}" for k, v in props.items()] + [a.strategy])
    rec = make_recorder(a, float(mcfg["recording_segment"]), [f"{a.vessel}/{n}" for n in names], rec_name)
    ignored = {"unserved": 0, "over_capacity": 0}
    flood = FloodBudget(mcfg)      # a flood of foreign stream ids is bounded before decoding (monitor/stream_guard.py)
    outbox = StateOutbox()         # the states of one pass, put back to back at its end (monitor/inbox.py)

    def add_thruster(name: str) -> int:
        """Serve one more thruster: its Monitor (row k of the bank), publishers and liveliness token."""
        k = len(mons)
        keys = {t: wire.key(a.prefix, a.vessel, name, t) for t in ("motor", "truth", "cmd", "state", "heartbeat", "alive")}
        mon = Monitor(main_chain.loaded, a.strategy, None, settings, decimate_state=decimate, classifier=classifier,
                      sid=sid, name=name, trigger=trigger, log_every=log_every, bank=bank, row=k,
                      chains=chains if auto else None)
        mon.publish_cmd = net.publisher(session, keys["cmd"], "control").put
        mon.publish_state = outbox.publisher(k, net.publisher(session, keys["state"], "telemetry").put)
        mon.flood, mon.flood_key = flood, keys["motor"]
        if rec is not None:
            if k == 0:
                for prop, values in recording_properties(a, mon, served, sid).items():
                    rec.set_property(prop, values)
            mon.attach_recorder(rec, f"{a.vessel}/{name}")
            if match:                              # a tab for it in the viewer
                from .recording import default_blueprint
                rec.send_blueprint(default_blueprint([f"{a.vessel}/{m.name}" for m in mons + [mon]]))
        mons.append(mon)
        if match:
            names.append(name)
        heartbeat.add(keys["heartbeat"])
        tokens.append(session.liveliness().declare_token(f"{keys['alive']}/monitor/{sid}"))   # the drive knows its monitor
        index[keys["motor"]], index[keys["truth"]] = (0, k), (1, k)
        if match:
            log.info("thruster %s discovered (%d of at most %d): serving it", name, k + 1, capacity)
            gc.freeze()
        return k

    def thruster_of(key: str):
        """The thruster a key belongs to; under --match a new valid name is served while there is room."""
        if key in index:
            return index[key]
        if not match:
            ignored["unserved"] += 1
            return None
        parts = key.rsplit("/", 2)
        name, topic = (parts[1], parts[2]) if len(parts) == 3 else ("", "")
        if len(mons) >= capacity or not wire.valid_thruster_name(name) or key != wire.key(a.prefix, a.vessel, name, topic):
            if ignored["over_capacity"] == 0:
                log.warning("%s: not served (%s); further ones are only counted", key,
                            f"at most {capacity} thrusters (--max-thrusters)" if len(mons) >= capacity else "bad name")
            ignored["over_capacity"] += 1
            return None
        add_thruster(name)
        return index.get(key)

    try:
        for n in list(names):
            add_thruster(n)
    except BaseException:
        heartbeat.stop()
        session.close()
        raise
    routes = [(wire.key(a.prefix, a.vessel, chunk, t), kind) for kind, t in ((0, "motor"), (1, "truth"))]
    inbox = open_inbox(a.receive, session, routes, mcfg, hb_period, flood.admit)
    subs = list(inbox.subscribers)
    plant_gone: collections.deque = collections.deque(maxlen=1000)

    def on_alive(s):             # .../<thruster>/alive/plant/<sid>: its plant came (PUT) or went (DELETE)
        parts = str(s.key_expr).rsplit("/", 4)
        plant_gone.append((parts[-4], s.kind == zenoh.SampleKind.PUT, wire.token_sid(parts[-1])))
    subs.append(session.liveliness().declare_subscriber(wire.key(a.prefix, a.vessel, chunk, "alive") + "/plant/*",
                                                        on_alive, history=True))

    def _stop(*_):
        stop["flag"] = True
    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    if hasattr(signal, "SIGUSR1"):
        signal.signal(signal.SIGUSR1, lambda *_: stop.update(dump=True))
    log.info("monitor %d: %s (%s): model %s (%s), strategy %s, receive %s, %s", sid,
             wire.key(a.prefix, a.vessel, chunk, "motor"), f"{len(mons)} thrusters" if not match else
             f"thrusters discovered, at most {capacity}", chain_text(chains) if auto else config.shown(model_path),
             classifier.backend, a.strategy,
             a.receive, a.listen or a.connect)
    t_start = time.monotonic()
    cpu0 = time.process_time()
    last_data = None
    next_sec = time.monotonic()
    if not own_sender:
        heartbeat.start(session)
    loop_stalls, last_pass = [], time.monotonic()
    next_allow = 0.0
    status_every = float(mcfg["status_every"])
    next_status, status_t, status_n = t_start + status_every, t_start, 0

    def summarize(final=False):
        wall = max(1e-9, time.monotonic() - t_start)
        summaries = [m.summary(final) for m in mons]
        if not summaries:        # --match and nothing discovered: an idle thruster's zeros
            summaries = [Monitor(main_chain.loaded, a.strategy, None, settings, classifier=classifier, bank=bank,
                                 row=0, trigger=trigger).summary(final)]
        summary = dict(summaries[0])
        summary["cpu_percent"] = 100.0 * (time.process_time() - cpu0) / wall
        summary["receive"] = a.receive
        summary["uptime_s"] = wall
        # share of the wall time spent in the pipeline stages (in "spin" mode CPU % is ~100 by design)
        summary["compute_percent"] = 100.0 * sum(sum(m.stage_ns.values()) for m in mons) / 1e9 / wall
        summary["rss_mb"] = rss_mb()
        summary["ignored_messages"] = dict(ignored)
        if len(mons) > 1 or match:
            summary["thrusters"] = {n: s for n, s in zip(names, summaries if mons else [])}
            summary["counts"] = {c: sum(s["counts"][c] for s in summaries) for c in summaries[0]["counts"]}
            summary["bad"] = sum(s["bad"] for s in summaries)
            summary["switches"] = sum(s["switches"] for s in summaries)
            every = Histogram()      # the latency of every thruster's samples, not the first one's
            for m in mons:
                every.merge(m.latency)
            if every.n:
                summary["latency_us"] = {k: v for k, v in every.summary((50, 90, 99)).items() if k != "n"}
                summary["latency_bins_us"] = every.bins()
        summary["recording"] = str(rec.target) if rec is not None and a.rerun else None
        return summary

    def write_status():
        if a.summary_json:
            tmp = f"{a.summary_json}.tmp"
            Path(tmp).write_text(json.dumps(summarize()))
            os.replace(tmp, a.summary_json)

    errors_logged = [0]

    def failed(ks, e):          # one message must never stop the monitor
        for k in ks:
            mons[k].counts["errors"] += 1
        if errors_logged[0] < 20:
            errors_logged[0] += 1
            log.exception("%s: error handling a message (counted, loop goes on): %r", names[ks[0]], e)

    gather = max(1, int(mcfg["gather_messages"]))
    # what exists now (model, filters, rings: ~1e6 objects) leaves the garbage collector's view: a full
    # collection over it stalled the loop ~60 ms every ~1.5 s at 40 thrusters (p99 80 ms -> 16 ms)
    gc.freeze()
    linger = float(mcfg["gather_wait"])

    def route(items):
        """(kind, key, payload) -> (kind, thruster, payload); messages of thrusters not served are dropped."""
        out = []
        for kind, key, payload in items:
            r = thruster_of(key)
            if r is not None and r[0] == kind:
                out.append((kind, r[1], payload))
        return out
    try:
        while not stop["flag"]:
            item = inbox.get()
            now = time.monotonic()
            if item is not None:
                last_data = now
                if linger and len(mons) > 1:
                    time.sleep(linger)           # the rest of this period's burst: one block, not one per message
                items = [item]
                while len(items) < gather and (item := inbox.get_nowait()) is not None:
                    items.append(item)
                handle_items(mons, route(items), failed, outbox)
            while plant_gone:
                name, came, psid = plant_gone.popleft()
                key = wire.key(a.prefix, a.vessel, name, "motor")
                if came:
                    thruster_of(key)             # --match: a new plant's thruster is served before its first sample
                elif key in index:
                    mons[index[key][1]].end_stream("plant liveliness token gone")
                if key in index:
                    mons[index[key][1]].guard.plant_token(came, time.monotonic_ns(), psid)
            heartbeat.loop_alive()   # the heartbeat is sent while this loop keeps coming round
            t_pass = time.monotonic()
            if t_pass - last_pass > loop_stall:   # its heartbeat was withheld meanwhile: say so
                loop_stalls.append(t_pass - last_pass)
                if len(loop_stalls) <= 20:
                    log.warning("processing loop stalled %.2f s (more than loop_stall %.2f s): heartbeat withheld "
                                "meanwhile", t_pass - last_pass, loop_stall)
            last_pass = t_pass
            if now >= next_allow:    # contested or blind: no heartbeat for that thruster, so its drive falls back
                next_allow = now + hb_period / 2
                ns = time.monotonic_ns()
                for k, m in enumerate(mons):
                    heartbeat.allow(k, not (m.guard.contested(ns) or m.guard.blind(ns)))
            if now >= next_sec:
                next_sec = now + 1.0
                if not heartbeat.alive():
                    raise RuntimeError("the heartbeat sender has exited: stopping, so that the drive falls back "
                                       "and a supervisor (--supervise) starts a whole new incarnation")
                ns = time.monotonic_ns()
                for m in mons:
                    m.tick(ns)
                    m.log_bad_counts()
                if stop["dump"]:
                    stop["dump"] = False
                    write_status()
                if now >= next_status:
                    n = sum(m.counts["samples"] for m in mons)
                    log.info(status_line(mons, now - status_t, status_n))
                    status_t, status_n, next_status = now, n, now + status_every
                    write_status()
                if a.duration and now - t_start > a.duration:
                    break
                if a.idle_timeout and last_data is not None and now - last_data > a.idle_timeout:
                    log.info("no message for %.1f s: stopping (--idle-timeout)", a.idle_timeout)
                    break
        items = []
        while (item := inbox.get_nowait()) is not None:  # drain what already arrived
            items.append(item)
        handle_items(mons, route(items), failed, outbox)
    finally:
        heartbeat.stop()
        for m in mons:
            m.flush_log()
        summary = summarize(final=True)
        summary["heartbeats_withheld"] = heartbeat.withheld
        summary["heartbeat_longest_gap_s"] = round(heartbeat.longest_gap_s, 4)
        summary["loop_stalls_s"] = [round(x, 3) for x in loop_stalls[:100]]
        if rec is not None:
            where = config.shown(rec.target) if a.rerun else None
            for m, s in zip(mons, summaries_of(summary, names)):
                m.log_final(s, where)
            rec.set_property("summary", {
                "samples": summary["counts"]["samples"], "lost": summary["counts"]["lost"], "bad": summary["bad"],
                "switches": summary["switches"], "commands": summary["counts"]["commands"],
                "ineffective_switches": sum(m.ineffective for m in mons), "uptime_s": round(summary["uptime_s"], 1),
                **{f"accuracy_{n}": s.get("accuracy_vs_truth") for n, s in zip(names, summaries_of(summary, names))}})
            rec.close()
        if a.summary_json:
            tmp = f"{a.summary_json}.tmp"
            Path(tmp).write_text(json.dumps(summary, indent=1))
            os.replace(tmp, a.summary_json)
        if report is not None:
            report(summary)
        # the run's results are out (recording closed, summaries written) before Zenoh's teardown, which
        # has hung here now and then (about one stop in four on the loaded VM); it gets a bounded time
        close_bounded(tokens + subs, session, float(mcfg["teardown_timeout"]))
    return summary


def close_bounded(entities, session, timeout: float) -> None:
    """Undeclare `entities` and close `session`; if that has not finished within `timeout` s, log every
    thread's stack (where it hangs) and end the process with status 0: nothing is left to lose, and a
    supervisor or the caller would otherwise wait for ever."""
    import faulthandler
    import threading
    done = threading.Event()

    def guard():
        if not done.wait(timeout):
            log.error("Zenoh teardown still running after %.0f s (the summary and recording are written): "
                      "exiting; every thread's stack follows", timeout)
            faulthandler.dump_traceback(file=sys.stderr, all_threads=True)
            sys.stderr.flush()
            os._exit(0)
    threading.Thread(target=guard, name="teardown-guard", daemon=True).start()
    for e in entities:
        e.undeclare()
    session.close()
    done.set()


def main(a) -> int:
    """`propvent monitor` (options in propvent/cli.py): connects to the default endpoint unless told otherwise."""
    if a.listen is None and a.connect is None:
        a.connect = config.load("runtime.toml")["zenoh"]["default_endpoint"]
    logging.basicConfig(level=logging.INFO, format="%(asctime)s monitor %(levelname)s %(message)s")
    prep = Prepared(a)

    def report(summary) -> None:          # before the Zenoh teardown (run's close_bounded)
        if a.json != "-":
            print(human_summary(summary), flush=True)
        if a.json:
            config.write_json(a.json, {"monitor": summary})
        sys.stdout.flush()

    def serve() -> int:
        run(a, prep, report)
        return 0
    if not getattr(a, "supervise", False):
        return serve()
    from .supervisor import supervise
    mcfg = prep.rt["monitor"]
    log.info("supervising: each monitor incarnation is forked from this prepared process, a dead one restarted")
    return supervise(serve, float(mcfg["restart_crash_window"]), float(mcfg["restart_max_backoff"]))
