"""How one monitor process receives: the Zenoh inboxes (`CallbackInbox` for receive = "block",
`ChannelInbox` for "poll" and "spin", `open_inbox` by name) and what one wake-up brought (`handle_items`): the
motor messages of all its thrusters checked in arrival order, their samples through the detectors
as one block per bank and model chain (`features_of`), then the truth messages."""
from __future__ import annotations

import queue
import time

import numpy as np

from ..core import wire
from ..chain.detector import features_block
from ..chain.pipeline import NO_MRU


def features_of(mons: list, msgs: list) -> list:
    """(features, raw RMS, class probabilities) per sample, as lists, for accepted messages of distinct
    thrusters: of each thruster's detector, and of its backup (the drive-only model beside the MRU one,
    Monitor.backup) if it has one. Messages of the same length go through a bank as one block (rows:
    their thrusters) and its classifier as one matrix; a lone one-sample message takes the per-sample
    path. -> per message [primary (FS, RMS, PS), backup's or None], in order. A block's time is shared out
    equally among its detectors."""
    if len(msgs) == 1 and msgs[0].n == 1 and mons[0].backup is None:     # the latency-critical case, directly
        return [[one_sample(mons[0].det, msgs[0]), None]]
    jobs = [(i, 0, mon.det) for i, mon in enumerate(mons)]
    jobs += [(i, 1, mon.backup) for i, mon in enumerate(mons) if mon.backup is not None]
    out = [[None, None] for _ in msgs]
    groups: dict = {}
    for j, (i, _, det) in enumerate(jobs):
        m = msgs[i]
        groups.setdefault((m.n, m.mru is not None, id(det.bank)), []).append(j)   # one block per bank (chain)
    for (n, mru, _), js in groups.items():
        if n == 1 and len(js) == 1:
            i, w, det = jobs[js[0]]
            out[i][w] = one_sample(det, msgs[i])
            continue
        idx = [jobs[j][0] for j in js]
        X = np.frombuffer(b"".join([msgs[i]._x for i in idx]), "<f8").reshape(len(idx), n, wire.NCOL)   # (g, n, 4)
        mode = np.array([[1.0 if msgs[i].mode == "adverse" else 0.0] for i in idx]).repeat(n, axis=1)
        mr = np.array([msgs[i].mru for i in idx]) if mru else None          # (g, n, 2)
        F, P = features_block([jobs[j][2] for j in js], X[:, :, :3], X[:, :, 3], mode, mr, extra=("i_rms_raw",))
        FS, RMS, PS = F[:, :, :-1].tolist(), F[:, :, -1].tolist(), P.tolist()
        for q, j in enumerate(js):
            out[jobs[j][0]][jobs[j][1]] = (FS[q], RMS[q], PS[q])
    return out


def one_sample(det, m: wire.Motor):
    """`features_of` of a one-sample message on the per-sample path: plain floats, no numpy (bit-for-bit
    the block path's numbers, chain/pipeline.py)."""
    a, b, c, w = m.rows[0]
    return det.one((a, b, c), w, m.mode, m.mru[0] if m.mru is not None else NO_MRU)


class StateOutbox:
    """The monitor's state puts of one wake-up, sent back to back at its end (`handle_items`). The first
    put after the sender has been idle takes ~180 us of wall time on this VM, the 39 after it ~2 us each
    (p50s; 40 telemetry puts every 10 ms to a subscriber process: `python -m propvent.bench_put`,
    reports/bench_put.txt), while one put per thruster message between the blocks' arithmetic could pay
    the first put's cost each time. At 40 x 10 it gave a p99 of 32 / 39 ms (block / poll, median of 5
    runs) against 54 / 42 without. Commands are not deferred (monitor/thruster.py sends them at once)."""

    def __init__(self):
        self.pending: list = []

    def publisher(self, k: int, put):
        """publish_state of thruster k (its Monitor): the payload waits for `flush`."""
        pending = self.pending
        return lambda payload: pending.append((k, put, payload))

    def flush(self, mons: list, failed) -> None:
        """Every waiting put, in order; its time to its thruster's "publish" stage."""
        perf = time.perf_counter_ns
        for k, put, payload in self.pending:
            t = perf()
            try:
                put(payload)
            except Exception as e:
                failed([k], e)
            mons[k].stage_ns["publish"] += perf() - t
        self.pending.clear()


def handle_items(mons: list, items, failed, outbox: StateOutbox | None = None) -> None:
    """What one wake-up brought, every thruster's, as (kind 0 motor / 1 truth, thruster, payload):
    motor messages checked in arrival order and their samples run as one block per pass (a thruster's
    next message starts the next pass: its filters must see its messages in order), then the truth
    messages, then the states the pass made (outbox). failed(thrusters, exception) counts and logs what
    raised; the others go on."""
    batch: dict = {}        # thruster -> accepted Motor of this pass
    truths = []

    def flush():
        ks, msgs = list(batch), list(batch.values())
        batch.clear()
        try:
            results = features_of([mons[k] for k in ks], msgs)
        except Exception as e:
            return failed(ks, e)
        for k, m, r in zip(ks, msgs, results):
            try:
                mons[k].decide(m, *r[0], backup=r[1])
            except Exception as e:
                failed([k], e)
    for kind, k, payload in items:
        if kind != 0:
            truths.append((k, payload))
            continue
        if k in batch:
            flush()
        try:
            m = mons[k].accept(payload)
        except Exception as e:
            failed([k], e)
            continue
        if m is not None:
            batch[k] = m
    if batch:
        flush()
    for k, payload in truths:
        try:
            mons[k].on_truth(payload)
        except Exception as e:
            failed([k], e)
    if outbox is not None:
        outbox.flush(mons, failed)


class CallbackInbox:
    """receive = "block": Zenoh callbacks only queue (kind, key, bytes); `get` waits up to `wait` s.
    routes: (key expression, kind) per subscriber."""

    def __init__(self, session, routes, wait=0.02, admit=None):
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self.wait = wait
        self.admit = admit          # admit(key, payload, now_ns) -> bool for motor messages (FloodBudget)
        self.subscribers = [session.declare_subscriber(key, lambda s, kind=kind: self._put(kind, s)) for key, kind in routes]

    def _put(self, kind, s):
        key, b = str(s.key_expr), s.payload.to_bytes()
        if kind == 0 and self.admit is not None and not self.admit(key, b, time.monotonic_ns()):
            return
        self._q.put((kind, key, b))

    def get(self):
        try:
            return self._q.get(timeout=self.wait)
        except queue.Empty:
            return None

    def get_nowait(self):
        try:
            return self._q.get_nowait()
        except queue.Empty:
            return None


class ChannelInbox:
    """receive = "poll" and "spin": one Zenoh channel per key, filled by Zenoh's own threads with no Python
    callback, drained round-robin by the loop. A flood then costs the loop's thread a peek per message
    instead of costing every thread the interpreter lock 20,000 times a second (a callback per message:
    the loop stalled 0.7 s on the loaded drill).
    poll (`wait` s): ring channels, and `get` sleeps `wait` when every one is empty and looks once more; a
    full ring drops its oldest message (counted as lost by the sequence numbers). spin (`wait` None): FIFO
    channels, and `get` never sleeps (one busy core, the lowest latency)."""

    def __init__(self, session, routes, capacity, wait=None, admit=None, drain=4096):
        import zenoh
        self.admit, self.wait, self.drain = admit, wait, drain
        handler = zenoh.handlers.FifoChannel if wait is None else zenoh.handlers.RingChannel
        self.subscribers = [session.declare_subscriber(key, handler(capacity)) for key, _ in routes]
        self._polls = [(kind, sub.try_recv) for (_, kind), sub in zip(routes, self.subscribers)]
        self._next = 0

    def get_nowait(self):
        """The next admitted message of any key (round-robin), or None; at most `drain` flooded ones are
        dropped per call, so the loop keeps coming round during a flood."""
        n, dropped = len(self._polls), 0
        j = 0
        while j < n:
            i = (self._next + j) % n
            kind, try_recv = self._polls[i]
            s = try_recv()
            if s is None:
                j += 1
                continue
            key, b = str(s.key_expr), s.payload.to_bytes()
            if kind == 0 and self.admit is not None and not self.admit(key, b, time.monotonic_ns()):
                dropped += 1
                if dropped >= self.drain:
                    return None
                continue
            self._next = (i + 1) % n
            return kind, key, b
        return None

    def get(self):
        item = self.get_nowait()
        if item is None and self.wait is not None:
            time.sleep(self.wait)
            item = self.get_nowait()
        return item


RECEIVE = ("block", "poll", "spin")


def open_inbox(receive: str, session, routes, mcfg: dict, hb_period: float, admit=None):
    """The inbox of a receive mode (RECEIVE), with configs/runtime.toml [monitor]'s queue settings."""
    if receive == "block":
        return CallbackInbox(session, routes, wait=min(0.02, hb_period / 2), admit=admit)
    if receive not in RECEIVE:
        raise ValueError(f"receive mode {receive!r}: one of {', '.join(RECEIVE)}")
    return ChannelInbox(session, routes, int(mcfg["poll_capacity"]),
                        float(mcfg["poll_wait"]) if receive == "poll" else None, admit)

