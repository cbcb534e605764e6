"""Sea conditions: the paper's Table 1 (configs/conditions.toml) or any other sea state."""
from __future__ import annotations

from dataclasses import dataclass

from . import config


@dataclass(frozen=True)
class Condition:
    """One sea condition: a Table 1 row or any other (no = 0)."""
    no: int
    wind: float    # m/s true wind speed, head wind
    period: float  # s, wave period (regular) or peak period Tp (irregular)
    hs: float      # m, significant wave height
    application: str = "Other"


def table() -> list[Condition]:
    """The 32 Table 1 conditions."""
    return [Condition(**c) for c in config.load("conditions.toml")["condition"]]


def _number(kv: dict, key: str, spec: str) -> float:
    try:
        v = float(kv[key])
    except KeyError:
        raise ValueError(f"condition {spec!r} needs wind=, period= and hs= (missing {key}=)") from None
    except ValueError:
        raise ValueError(f"condition {spec!r}: {key}={kv[key]!r} is not a number") from None
    if not (v == v and abs(v) != float("inf")):
        raise ValueError(f"condition {spec!r}: {key} must be finite")
    return v


def parse(spec: str) -> list[Condition]:
    """'all', '1,5,26', or 'wind=20,period=12,hs=5.25' (any sea state, no = 0; several joined by ';',
    each may carry its own no=), with a clear error for anything else."""
    rows = table()
    spec = str(spec).strip()
    if spec == "all":
        return rows
    if ";" in spec:
        return [c for part in spec.split(";") if part.strip() for c in parse(part)]
    if "=" in spec:
        parts = [p.strip() for p in spec.split(",") if p.strip()]
        bad = [p for p in parts if "=" not in p]
        if bad:
            raise ValueError(f"condition {spec!r}: expected key=value pairs, got {bad[0]!r} "
                             f"(example: wind=20,period=12,hs=5.25)")
        kv = dict(p.split("=", 1) for p in parts)
        unknown = set(kv) - {"wind", "period", "hs", "no"}
        if unknown:
            raise ValueError(f"condition {spec!r}: unknown key {sorted(unknown)[0]!r} (use wind=, period=, hs=)")
        wind, period, hs = (_number(kv, k, spec) for k in ("wind", "period", "hs"))
        if wind < 0 or period <= 0 or hs <= 0:
            raise ValueError(f"condition {spec!r}: wind must be >= 0 m/s, period > 0 s and hs > 0 m")
        no = 0
        if "no" in kv:
            try:
                no = int(kv["no"])
            except ValueError:
                raise ValueError(f"condition {spec!r}: no={kv['no']!r} is not a whole number") from None
            if not 0 <= no <= 32767:
                raise ValueError(f"condition {spec!r}: no must be 0..32767")
        return [Condition(no=no, wind=wind, period=period, hs=hs)]
    by_no = {c.no: c for c in rows}
    out = []
    for part in spec.split(","):
        try:
            no = int(part)
        except ValueError:
            raise ValueError(f"condition {part.strip()!r} is not a Table 1 number (1..{len(rows)}), 'all', "
                             f"or wind=W,period=T,hs=H") from None
        if no not in by_no:
            raise ValueError(f"condition {no} is not in configs/conditions.toml (1..{len(rows)})")
        out.append(by_no[no])
    return out
