"""The propvent wire format, version 2: msgpack maps on Zenoh key expressions (docs/wire.md).

This module is the only implementation; the plant, monitor, drill, tests and benchmarks all import
it, and `SCHEMA` below is both what the slow validation path checks and what
`python -m propvent.core.wire schema` prints as JSON Schema (docs/wire.schema.json), so a C or Rust client
can be written from the same definition.

Every message is hostile until checked: decoders bound every field (types, ranges, lengths, the
payload size) before anything is used, and raise WireError with a reason and a kind instead of
returning partial data, so callers count and skip bad messages.

v2 in one paragraph: every message names the incarnation that sent it (`sid`, a random stream id
drawn when a plant or monitor process starts); motor and truth messages are columnar (a first
`seq`, a count `n`, and the per-sample numbers as little-endian float64 bytes), so a batch decodes
into arrays with one numpy.frombuffer and one sample with one struct.unpack; commands answer a
sample the plant sent (`plant_sid`, `sample_seq`), so the plant judges their age on its own clock.
"""
from __future__ import annotations

import math
import secrets
import struct
import time

import msgpack
import numpy as np

from . import config
from .constants import MODES

VERSION = 2
ENCODING = "application/msgpack"   # the Zenoh encoding of every put

_W = config.load("runtime.toml")["wire"]
MAX_I = float(_W["max_abs_current"])          # A
MAX_RPM = float(_W["max_abs_speed_rpm"])      # rpm
MAX_SEQ = int(_W["max_seq"])                  # largest sequence number (2^53 - 1: exact in a double)
MAX_ID = MAX_SEQ                              # stream / incarnation ids are 1..MAX_ID
MAX_BATCH = int(_W["max_batch"])              # samples per motor message
MAX_TRUTH = int(_W["max_truth_batch"])        # samples per truth message
MAX_RESOLVE = int(_W["max_resolve_entries"])  # resolve entries per truth message
MAX_PAYLOAD = int(_W["max_payload_bytes"])    # bytes, any message
MAX_PERIOD_NS = int(_W["max_period_ns"])      # ns, slowest sample period a plant may announce
MAX_T_NS = 2 ** 63 - 1
NCOL = 4                                      # motor columns: i_a, i_b, i_c [A], speed_rpm [rpm]
MRU_FIELDS = ("acc_z_stern", "pitch_rate")    # optional motion columns, in order: [m/s^2, z up], [rad/s, bow up]
NMRU = len(MRU_FIELDS)
MAX_ACC = float(_W["max_abs_acceleration"])   # m/s^2, MRU vertical acceleration
MAX_RATE = float(_W["max_abs_pitch_rate"])    # rad/s, MRU pitch rate
TRUTH_FIELDS = ("h_over_R", "beta_T", "beta_Q", "Q_m", "Q_p", "T_p", "shaft_rpm", "zeta_p", "lam")
_ONE = struct.Struct("<4d")
_ONE_MRU = struct.Struct("<2d")
_INF = math.inf


class WireError(ValueError):
    """A message that is not a valid propvent v2 message; the text says why. kind: "malformed",
    "nan" when the structure is right but a number is NaN or infinite, "out_of_range" when a
    number lies outside its bounds (configs/runtime.toml [wire])."""

    def __init__(self, text: str, kind: str = "malformed"):
        super().__init__(text)
        self.kind = kind


def key(prefix: str, vessel: str, thruster: str, topic: str) -> str:
    """Key expression propvent/<vessel>/<thruster>/<topic>."""
    return f"{prefix}/{vessel}/{thruster}/{topic}"


MAX_NAME = 64      # characters of a thruster name


def valid_thruster_name(name: str) -> bool:
    """A thruster name is one key-expression chunk: 1-64 printable characters without '/', wildcards
    ('*', '$', '?', '#') or spaces (names come from the command line and, with --match, from the network)."""
    return (0 < len(name) <= MAX_NAME and name.isprintable()
            and not any(ch in name for ch in "/*$?# "))


def thruster_names(thruster: str, k: int) -> list[str]:
    """Thrusters served by one process: `thruster` alone, or <name>1..<name>K (pod1, pod2, ...)."""
    return [thruster] if k == 1 else [f"{thruster.rstrip('0123456789')}{i + 1}" for i in range(k)]


def now_ns() -> int:
    """CLOCK_MONOTONIC in ns. Only ever compared with times taken by the same process (or, for
    latency figures, by processes on the same machine); never used to judge a command."""
    return time.monotonic_ns()


def new_id() -> int:
    """A random incarnation / stream id, 1..2^53-1 (drawn once per process start)."""
    return secrets.randbelow(MAX_ID) + 1


_unpackb = msgpack.unpackb   # raw=False, strict_map_key=True are msgpack 1.x's defaults


def pack(obj: dict) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def unpack(payload) -> dict:
    """Bytes -> a v2 map (size, msgpack, map and version checked)."""
    b = payload if type(payload) is bytes else bytes(payload)
    if len(b) > MAX_PAYLOAD:
        raise WireError(f"payload of {len(b)} bytes exceeds {MAX_PAYLOAD}")
    try:
        # msgpack's own limits follow from the input's size (at most MAX_PAYLOAD, checked above)
        obj = _unpackb(b)
    except Exception as e:  # msgpack raises several types for garbage
        raise WireError(f"not msgpack: {type(e).__name__}") from None
    if type(obj) is not dict:
        raise WireError(f"expected a map, got {type(obj).__name__}")
    if obj.get("v") != VERSION:
        raise WireError(f"unsupported version {obj.get('v')!r} (expected {VERSION})")
    return obj


# --- the schema: one definition, used by the checks below and printed as JSON Schema ------------
# field: (type, minimum, maximum, meaning). Types: int (exact integer, never bool), float (int or
# float, finite), str (one of the listed values in minimum), bin (bytes; length rule in meaning).
_SEQ = ("int", 0, MAX_SEQ, "sequence number")
_SID = ("int", 1, MAX_ID, "random id of the sending incarnation")
SCHEMA = {
    "motor": {
        "v": ("int", VERSION, VERSION, "wire version"),
        "sid": (*_SID[:3], "the plant's stream id: drawn when the plant (drive) process starts"),
        "seq": (*_SEQ[:3], "sequence number of the first sample; consecutive across messages, gaps are losses"),
        "n": ("int", 1, MAX_BATCH, "samples in this message"),
        "t_ns": ("int", 0, MAX_T_NS, "scheduled time of the first sample, the plant's CLOCK_MONOTONIC, ns"),
        "period_ns": ("int", 1, MAX_PERIOD_NS, "sample period, ns: sample j is at t_ns + j * period_ns"),
        "t_sim": ("float", -_INF, _INF, "simulation (or drive) time of the first sample, s"),
        "mode": ("str", MODES, None, "the drive's control mode for these samples"),
        "x": ("bin", NCOL * 8, None, "n x 4 little-endian float64, row-major: i_a, i_b, i_c [A], speed_rpm [rpm]; "
                                   f"|i| <= {MAX_I:g} A, |speed| <= {MAX_RPM:g} rpm, all finite"),
    },
    "motor?": {   # optional motor fields: absent unless the drive has the sensor (a model says what it needs)
        "mru": ("bin", NMRU * 8, None, "n x 2 little-endian float64, row-major: the motion reference unit's vertical "
                                      "acceleration at the propeller's station [m/s^2, z up] and pitch rate [rad/s, "
                                      f"bow up]; |acc| <= {MAX_ACC:g}, |rate| <= {MAX_RATE:g}, all finite"),
    },
    "truth": {
        "v": ("int", VERSION, VERSION, "wire version"),
        "sid": (*_SID[:3], "the plant's stream id"),
        "seq": (*_SEQ[:3], "sequence number of the first sample described"),
        "n": ("int", 0, MAX_TRUTH, "samples described (0: only resolve entries)"),
        "t_sim": ("float", -_INF, _INF, "simulation time of the first sample, s"),
        "period_ns": ("int", 1, MAX_PERIOD_NS, "sample period, ns"),
        "level": ("bin", 1, None, "n uint8: ventilation level 0 none, 1 partial, 2 full"),
        "values": ("bin", len(TRUTH_FIELDS) * 8, None,
                   "n x 9 little-endian float64, row-major: " + ", ".join(TRUTH_FIELDS) + " (finite)"),
        "resolve": ("list", 0, MAX_RESOLVE, "[[seq_first, seq_last, state], ...]: partial samples whose "
                                            "state (2 or 4) became known"),
    },
    "cmd": {
        "v": ("int", VERSION, VERSION, "wire version"),
        "sid": (*_SID[:3], "the monitor's incarnation id (also in its heartbeat)"),
        "seq": ("int", 1, MAX_SEQ, "command counter within this incarnation"),
        "plant_sid": (*_SID[:3], "the plant stream this command answers"),
        "sample_seq": (*_SEQ[:3], "the sample (of that stream) whose processing caused the command"),
        "mode": ("str", MODES, None, "the commanded control mode"),
        "state": ("int", 1, 5, "the monitor's state estimate that caused it (5: warming up, no decision)"),
    },
    "heartbeat": {
        "v": ("int", VERSION, VERSION, "wire version"),
        "sid": (*_SID[:3], "the monitor's incarnation id"),
        "seq": ("int", 1, MAX_SEQ, "heartbeat counter"),
    },
    "state": {
        "v": ("int", VERSION, VERSION, "wire version"),
        "sid": (*_SID[:3], "the monitor's incarnation id"),
        "plant_sid": (*_SID[:3], "the plant stream of the sample"),
        "seq": (*_SEQ[:3], "the sample's sequence number"),
        "t_ns": ("int", 0, MAX_T_NS, "the sample's scheduled time (the plant's clock, echoed)"),
        "p": ("list", 4, 4, "class probabilities of states 1..4"),
        "state": ("int", 1, 5, "predicted state 1..4, or 5: warming up (no decision yet, mode normal)"),
        "mode": ("str", MODES, None, "the mode the monitor wants"),
        "latency_us": ("float", -_INF, _INF, "monitor's clock minus t_ns, us (meaningful on one host only)"),
    },
}


def _field(obj: dict, name: str, spec) -> object:
    typ, lo, hi, _ = spec
    v = obj.get(name)
    if typ == "int":
        if type(v) is not int:
            raise WireError(f"field {name!r} must be an integer, got {v!r}"[:200])
        if not lo <= v <= hi:
            raise WireError(f"field {name!r} = {v} outside {lo}..{hi}", "out_of_range")
    elif typ == "float":
        if type(v) not in (int, float):
            raise WireError(f"field {name!r} must be a number, got {v!r}"[:200])
        if not math.isfinite(v):
            raise WireError(f"field {name!r} must be finite, got {v!r}", "nan")
    elif typ == "str":
        if v not in lo:
            raise WireError(f"field {name!r} must be one of {lo}, got {v!r}"[:200])
    elif typ == "bin":
        if type(v) is not bytes:
            raise WireError(f"field {name!r} must be bytes, got {type(v).__name__}")
    elif typ == "list":
        if type(v) is not list or not lo <= len(v) <= hi:
            raise WireError(f"field {name!r} must be a list of {lo}..{hi} entries")
    return v


def check(obj: dict, kind: str) -> dict:
    """Validate every field of a decoded map against SCHEMA[kind] (types and bounds), and the optional
    fields of SCHEMA[kind + "?"] that are present."""
    for name, spec in SCHEMA[kind].items():
        _field(obj, name, spec)
    for name, spec in SCHEMA.get(kind + "?", {}).items():
        if name in obj:
            _field(obj, name, spec)
    return obj


def schema_json() -> dict:
    """SCHEMA as JSON Schema (draft 2020-12) for other-language clients."""
    out = {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": f"propvent wire v{VERSION}",
           "description": "msgpack maps; bin fields are msgpack bin (bytes). See docs/wire.md.", "$defs": {}}
    for kind, fields in SCHEMA.items():
        if kind.endswith("?"):
            continue
        fields = {**fields, **SCHEMA.get(kind + "?", {})}
        props = {}
        for name, (typ, lo, hi, meaning) in fields.items():
            p = {"description": meaning}
            if typ == "int":
                p.update(type="integer", minimum=lo, maximum=hi)
            elif typ == "float":
                p.update(type="number")
            elif typ == "str":
                p.update(type="string", enum=list(lo))
            elif typ == "bin":
                p.update(type="string", contentEncoding="msgpack-bin")
            else:
                p.update(type="array", minItems=lo, maxItems=hi)
            props[name] = p
        out["$defs"][kind] = {"type": "object", "required": list(SCHEMA[kind]), "properties": props}
    return out


# --- motor samples --------------------------------------------------------------------------

class Motor:
    """A decoded, validated motor message. rows: n rows (i_a, i_b, i_c, speed_rpm) (tuples or lists);
    array(): the same as an (n, 4) float64 array (the block path); mru: None, or n rows (acc_z_stern,
    pitch_rate)."""

    __slots__ = ("sid", "seq", "n", "t_ns", "period_ns", "t_sim", "mode", "rows", "_x", "mru")

    def __init__(self, sid, seq, n, t_ns, period_ns, t_sim, mode, rows, x, mru=None):
        self.sid, self.seq, self.n, self.t_ns, self.period_ns = sid, seq, n, t_ns, period_ns
        self.t_sim, self.mode, self.rows, self._x, self.mru = t_sim, mode, rows, x, mru

    def array(self) -> np.ndarray:
        return np.frombuffer(self._x, "<f8").reshape(self.n, NCOL)

    def tail(self, k: int) -> "Motor":
        """The same message without its first k samples (0 < k < n): its seq, t_ns and t_sim move on k
        periods (the monitor keeps the rest of a message whose first samples another already held)."""
        p = self.period_ns
        return Motor(self.sid, self.seq + k, self.n - k, self.t_ns + k * p, p, self.t_sim + k * p * 1e-9, self.mode,
                     self.rows[k:], self._x[k * NCOL * 8:], None if self.mru is None else self.mru[k:])


def encode_motor(sid: int, seq: int, t_ns: int, period_ns: int, t_sim: float, mode: str, x, mru=None) -> bytes:
    """x: (n, 4) array of i_a, i_b, i_c [A], speed_rpm [rpm] (or its float64 bytes); mru: optional
    (n, 2) array of acc_z_stern [m/s^2], pitch_rate [rad/s]."""
    if isinstance(x, np.ndarray):
        n = x.shape[0]
        x = np.ascontiguousarray(x, "<f8").tobytes()
    else:
        n = len(x) // (8 * NCOL)
    obj = {"v": VERSION, "sid": sid, "seq": seq, "n": n, "t_ns": t_ns, "period_ns": period_ns,
           "t_sim": t_sim, "mode": mode, "x": x}
    if mru is not None:
        obj["mru"] = np.ascontiguousarray(mru, "<f8").tobytes() if isinstance(mru, np.ndarray) else mru
    return msgpack.packb(obj, use_bin_type=True)


def _decode_mru(obj: dict, n: int):
    """The optional motion columns -> None or n rows [acc_z_stern, pitch_rate], bounded."""
    m = obj.get("mru")
    if m is None:
        return None
    if type(m) is not bytes or len(m) != n * NMRU * 8:
        raise WireError(f"field 'mru' must be n * 16 = {n * NMRU * 8} bytes")
    if n == 1:                                        # the short path, as the sample's
        acc, rate = r = _ONE_MRU.unpack(m)
        if not (-MAX_ACC <= acc <= MAX_ACC and -MAX_RATE <= rate <= MAX_RATE):
            if not all(math.isfinite(v) for v in r):
                raise WireError("non-finite MRU value", "nan")
            raise WireError(f"MRU value beyond +-{MAX_ACC:g} m/s^2 / +-{MAX_RATE:g} rad/s", "out_of_range")
        return [list(r)]
    arr = np.frombuffer(m, "<f8").reshape(n, NMRU)
    acc, rate = np.abs(arr).max(axis=0).tolist()      # one pass; NaN propagates and fails both comparisons
    if not (acc <= MAX_ACC and rate <= MAX_RATE):
        if not np.isfinite(arr).all():
            raise WireError("non-finite MRU value", "nan")
        raise WireError(f"MRU value beyond +-{MAX_ACC:g} m/s^2 / +-{MAX_RATE:g} rad/s", "out_of_range")
    return arr.tolist()


def decode_motor(payload) -> Motor:
    """Motor message -> Motor, every field bounded. One sample takes a short path (struct.unpack
    and plain comparisons); a batch is checked with numpy over the whole block."""
    obj = unpack(payload)
    g = obj.get
    sid, seq, n, t_ns, per, t_sim, mode, x = (g("sid"), g("seq"), g("n"), g("t_ns"), g("period_ns"), g("t_sim"),
                                              g("mode"), g("x"))
    if not (type(sid) is int and type(seq) is int and type(n) is int and type(t_ns) is int and type(per) is int
            and type(t_sim) is float and type(x) is bytes and mode in MODES and 0 < sid <= MAX_ID
            and 0 <= seq and seq + n - 1 <= MAX_SEQ and 0 < n <= MAX_BATCH and 0 <= t_ns <= MAX_T_NS
            and 0 < per <= MAX_PERIOD_NS and -_INF < t_sim < _INF):
        check(obj, "motor")                       # names the first bad field
        if obj["seq"] + obj["n"] - 1 > MAX_SEQ:
            raise WireError(f"seq {obj['seq']} + n {obj['n']} passes {MAX_SEQ}", "out_of_range")
        t_sim = float(obj["t_sim"])
    if len(x) != n * NCOL * 8:
        raise WireError(f"field 'x' has {len(x)} bytes, expected n * 32 = {n * NCOL * 8}")
    if n == 1:
        r = _ONE.unpack(x)
        a, b, c, w = r
        if not (-MAX_I <= a <= MAX_I and -MAX_I <= b <= MAX_I and -MAX_I <= c <= MAX_I and -MAX_RPM <= w <= MAX_RPM):
            if not all(math.isfinite(v) for v in r):
                raise WireError(f"non-finite sample value {r}", "nan")
            raise WireError(f"sample beyond +-{MAX_I:g} A / +-{MAX_RPM:g} rpm: {r}", "out_of_range")
        return Motor(sid, seq, 1, t_ns, per, t_sim, mode, (r,), x, _decode_mru(obj, 1) if "mru" in obj else None)
    arr = np.frombuffer(x, "<f8").reshape(n, NCOL)
    a, b, c, w = np.abs(arr).max(axis=0).tolist()     # one pass; NaN propagates and fails every comparison
    if not (a <= MAX_I and b <= MAX_I and c <= MAX_I and w <= MAX_RPM):
        if not np.isfinite(arr).all():
            raise WireError("non-finite sample value in the batch", "nan")
        raise WireError(f"batch value beyond +-{MAX_I:g} A / +-{MAX_RPM:g} rpm", "out_of_range")
    return Motor(sid, seq, n, t_ns, per, t_sim, mode, arr.tolist(), x, _decode_mru(obj, n) if "mru" in obj else None)


# --- truth (simulation only) ----------------------------------------------------------------

class Truth:
    """A decoded truth message: level (n uint8 array), values (n x 9 float64), resolve entries."""

    __slots__ = ("sid", "seq", "n", "t_sim", "period_ns", "level", "values", "resolve")

    def __init__(self, sid, seq, n, t_sim, period_ns, level, values, resolve):
        self.sid, self.seq, self.n, self.t_sim, self.period_ns = sid, seq, n, t_sim, period_ns
        self.level, self.values, self.resolve = level, values, resolve


def encode_truth(sid: int, seq: int, t_sim: float, period_ns: int, level, values, resolve=()) -> bytes:
    """level: n ints 0..2; values: (n, 9) array in TRUTH_FIELDS order; resolve: (first, last, state)."""
    level = np.asarray(level, np.uint8)
    return msgpack.packb({"v": VERSION, "sid": sid, "seq": seq, "n": int(level.size), "t_sim": float(t_sim),
                          "period_ns": period_ns, "level": level.tobytes(),
                          "values": np.ascontiguousarray(values, "<f8").tobytes(),
                          "resolve": [[int(a), int(b), int(s)] for a, b, s in resolve]}, use_bin_type=True)


def decode_truth(payload) -> Truth:
    obj = check(unpack(payload), "truth")
    n, seq = obj["n"], obj["seq"]
    if n and seq + n - 1 > MAX_SEQ:
        raise WireError(f"seq {seq} + n {n} passes {MAX_SEQ}", "out_of_range")
    if len(obj["level"]) != n or len(obj["values"]) != n * len(TRUTH_FIELDS) * 8:
        raise WireError(f"truth columns do not hold n = {n} samples")
    level = np.frombuffer(obj["level"], np.uint8)
    if n and level.max() > 2:
        raise WireError("truth level outside 0..2", "out_of_range")
    values = np.frombuffer(obj["values"], "<f8").reshape(n, len(TRUTH_FIELDS))
    if not np.isfinite(values).all():
        raise WireError("non-finite truth value", "nan")
    res = []
    for e in obj["resolve"]:
        if not (type(e) is list and len(e) == 3 and all(type(v) is int for v in e)):
            raise WireError("resolve entry must be [seq_first, seq_last, state] integers")
        a, b, st = e
        if not (0 <= a <= b <= MAX_SEQ and st in (2, 4)):
            raise WireError(f"resolve entry {e} out of range", "out_of_range")
        res.append((a, b, st))
    return Truth(obj["sid"], seq, n, float(obj["t_sim"]), obj["period_ns"], level, values, res)


# --- commands, heartbeats, monitor state ------------------------------------------------------

def command(sid: int, seq: int, plant_sid: int, sample_seq: int, mode: str, state: int) -> dict:
    """Switch command from monitor incarnation `sid`, answering sample `sample_seq` of plant stream
    `plant_sid`."""
    return {"v": VERSION, "sid": int(sid), "seq": int(seq), "plant_sid": int(plant_sid),
            "sample_seq": int(sample_seq), "mode": mode, "state": int(state)}


def decode_command(payload) -> dict:
    """Structure and bounds only; freshness and authority are the plant's judgement (it alone knows
    when it sent sample_seq and which monitor is alive)."""
    return check(unpack(payload), "cmd")


def heartbeat(sid: int, seq: int) -> bytes:
    return pack({"v": VERSION, "sid": int(sid), "seq": int(seq)})


def decode_heartbeat(payload) -> dict:
    return check(unpack(payload), "heartbeat")


def token_sid(key: str) -> int | None:
    """The incarnation id in a liveliness token key `.../alive/<role>/<sid>` (None if it is not a valid
    id): the drive and the monitor read each other's incarnation from it."""
    last = str(key).rsplit("/", 1)[-1]
    if not last.isdigit() or len(last) > 16:
        return None
    v = int(last)
    return v if 1 <= v <= MAX_ID else None


def monitor_state(sid, plant_sid, sample_seq, t_ns, probs, state, mode, latency_us) -> dict:
    """Monitor output for one sample: class probabilities p (states 1..4), predicted state, mode."""
    return {"v": VERSION, "sid": int(sid), "plant_sid": int(plant_sid), "seq": int(sample_seq), "t_ns": int(t_ns),
            "p": [float(x) for x in probs], "state": int(state), "mode": mode, "latency_us": float(latency_us)}


def decode_monitor_state(payload) -> dict:
    return check(unpack(payload), "state")


# --- examples (docs/wire.md shows them in hex) -------------------------------------------------

def examples() -> dict:
    """One message of each kind with fixed ids, as bytes."""
    x = np.array([[812.5, -402.25, -410.0, 61.5]])
    return {
        "motor": encode_motor(12345, 7, 1_000_000_000, 1_000_000, 0.007, "normal", x),
        "truth": encode_truth(12345, 0, 0.0, 1_000_000, [1], np.zeros((1, len(TRUTH_FIELDS))), [(0, 0, 4)]),
        "cmd": pack(command(678, 1, 12345, 7, "adverse", 2)),
        "heartbeat": heartbeat(678, 1),
    }


if __name__ == "__main__":  # python -m propvent.core.wire schema | examples
    import json
    import sys
    if sys.argv[1:] == ["schema"]:
        print(json.dumps(schema_json(), indent=1))
    else:
        for k, b in examples().items():
            print(f"{k} ({len(b)} bytes): {b.hex(' ')}")
