"""The drill's hostile input: malformed or lying messages on the plant's keys, and forged or invalid
commands. Pure functions of the live ids they copy (no I/O): orchestration.py sends them."""
from __future__ import annotations

import math
import random
import struct

import msgpack
import numpy as np

from propvent.core import wire

FORGED_SEQ = 10 ** 9   # every forged command's seq is at least this (the real monitor never gets there)


def hostile(rng: random.Random, sid: int, newest: int, i: int) -> tuple[str, bytes, str]:
    """One hostile message of category i % N: (topic, payload, category). Each is one bad message
    for the monitor, whatever its state, as long as stream `sid` is live with newest seq `newest`."""
    x1 = struct.pack("<4d", 100.0, -50.0, -50.0, 60.0)
    good = {"v": 2, "sid": sid, "seq": newest + 1, "n": 1, "t_ns": 1, "period_ns": 1_000_000, "t_sim": 1.0,
            "mode": "normal", "x": x1}
    cats = [
        ("garbage", lambda: bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 64)))),
        ("not_a_map", lambda: msgpack.packb([1, 2, 3])),
        ("wrong_version", lambda: wire.pack({**good, "v": 1})),
        ("missing_field", lambda: wire.pack({k: v for k, v in good.items() if k != "x"})),
        ("bool_seq", lambda: wire.pack({**good, "seq": True})),
        ("nan", lambda: wire.pack({**good, "x": struct.pack("<4d", math.nan, 0.0, 0.0, 60.0)})),
        ("inf", lambda: wire.pack({**good, "x": struct.pack("<4d", 0.0, math.inf, 0.0, 60.0)})),
        ("huge_current", lambda: wire.pack({**good, "x": struct.pack("<4d", 1e200, 0.0, 0.0, 60.0)})),
        ("seq_2^63", lambda: wire.pack({**good, "seq": 2 ** 63})),
        ("seq_negative", lambda: wire.pack({**good, "seq": -2 ** 62})),
        ("replay", lambda: wire.pack({**good, "seq": max(0, newest - rng.randint(0, 5000))})),
        ("far_jump", lambda: wire.pack({**good, "seq": newest + 10 ** 8})),
        ("foreign_stream", lambda: wire.pack({**good, "sid": wire.new_id()})),
        ("batch_too_long", lambda: wire.pack({**good, "n": 10 ** 6})),
        ("length_mismatch", lambda: wire.pack({**good, "n": 3})),
        ("oversize", lambda: b"\xc6" + struct.pack(">I", wire.MAX_PAYLOAD) + b"\0" * wire.MAX_PAYLOAD),
        ("truth_missing_level", lambda: wire.pack({"v": 2, "kind": "truth", "seq": 1, "state": 1})),
        ("truth_huge_resolve", lambda: wire.encode_truth(sid, 0, 0.0, 1_000_000, [], np.zeros((0, 9)), [(0, newest + 3_000_000, 2)])),
        ("truth_foreign", lambda: wire.encode_truth(wire.new_id(), 0, 0.0, 1_000_000, [0], np.zeros((1, 9)))),
    ]
    name, make = cats[i % len(cats)]
    if name == "oversize" and (i // len(cats)) % 50:
        name, make = cats[0]   # a 1 MB message now and then, not 1 in 19
    return ("truth" if name.startswith("truth") else "motor"), make(), name


def forged_commands(sid_monitor, plant_sid, newest, n) -> list[bytes]:
    """Valid-looking commands copying the live ids (an outsider who watched the stream)."""
    return [wire.pack(wire.command(sid_monitor or 1, FORGED_SEQ + i, plant_sid or 1, max(0, newest - i % 50), "adverse", 3))
            for i in range(n)]


def invalid_commands(sid_monitor, plant_sid, newest, n, rng) -> list[bytes]:
    """Commands the plant must reject even from the monitor's identity."""
    base = wire.command(sid_monitor or 1, FORGED_SEQ, plant_sid or 1, max(0, newest), "adverse", 3)
    kinds = [
        lambda i: {**base, "seq": FORGED_SEQ + i, "sample_seq": max(0, newest - 60_000)},   # stale (a minute old)
        lambda i: {**base, "seq": FORGED_SEQ + i, "sample_seq": newest + 10 ** 6},            # not yet sent
        lambda i: {**base, "seq": FORGED_SEQ + i, "plant_sid": wire.new_id()},                # another stream
        lambda i: {**base, "seq": 2 ** 63 - 1},                                                # out of range
        lambda i: {**base, "seq": FORGED_SEQ + i, "sid": wire.new_id()},                      # not the live monitor
        lambda i: {**base, "seq": FORGED_SEQ + i, "mode": "reverse"},                          # unknown mode
        lambda i: {**base, "seq": FORGED_SEQ + i, "state": 9},
    ]
    out = [wire.pack(kinds[i % len(kinds)](i)) for i in range(n - n // 8)]
    out += [bytes(rng.getrandbits(8) for _ in range(16)) for _ in range(n // 8)]
    return out


# --- the insider (issue 20): a lying plant identity, a foreign-id flood, an impostor monitor -----------

LIES = ("jump_in_slack", "far_future_t_ns", "huge_t_sim", "period_lie", "mode_lie")


def lie(sid: int, newest: int, head: tuple, mode: str, cat: str) -> tuple[bytes | None, str]:
    """One well-formed lie of category `cat` (LIES) on the live stream `sid` (newest seq `newest`, head = its
    (t_ns, t_sim, period_ns)): a jump of 1,990 samples inside jump_slack with times that agree with it;
    t_ns 2^63-1, t_sim 1e300 or period_ns 1e10, 20 samples ahead; the drive's mode lied (adverse while it
    reports normal and the monitor wants normal: pass mode "adverse" otherwise). None when the lie does
    not apply now (mode_lie while the drive is, or may be told to be, adverse)."""
    t_ns, t_sim, per = head
    x = struct.pack("<4d", 100.0, -50.0, -50.0, 60.0)

    def at(d, **over):
        m = {"v": 2, "sid": sid, "seq": newest + d, "n": 1, "t_ns": t_ns + d * per, "period_ns": per,
             "t_sim": t_sim + d * per * 1e-9, "mode": mode, "x": x}
        m.update(over)
        return wire.pack(m)
    if cat == "jump_in_slack":
        return at(1990), cat
    if cat == "far_future_t_ns":
        return at(20, t_ns=2 ** 63 - 1), cat
    if cat == "huge_t_sim":
        return at(20, t_sim=1e300), cat
    if cat == "period_lie":
        return at(20, period_ns=10 ** 10), cat
    return (at(1, mode="adverse"), cat) if mode == "normal" else (None, cat)


def foreign_motor(fsid: int, seq: int) -> bytes:
    """A valid-looking motor message of a stream id nobody started (the flood's)."""
    return wire.encode_motor(fsid, seq, seq * 1_000_000, 1_000_000, seq / 1e3, "adverse",
                             np.array([[100.0, -50.0, -50.0, 60.0]]))
