"""Loading configs/: every parameter lives there, with its unit and source (principle 3)."""
from __future__ import annotations

import hashlib
import json
import os
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CONFIG_DIR = Path(os.environ.get("PROPVENT_CONFIGS", ROOT / "configs"))


def shown(path) -> str:
    """A path as reports print it: relative to the repository when inside it (no machine's home in reports)."""
    p = Path(path)
    try:
        return str(p.resolve().relative_to(ROOT))
    except ValueError:
        return str(path)


def config_path(name: str) -> Path:
    """Path of a file in configs/, with a clear error if it is missing."""
    path = CONFIG_DIR / name
    if not path.exists():
        raise FileNotFoundError(f"config file {path} not found: run from a propvent checkout "
                                f"or set PROPVENT_CONFIGS to the folder holding {name}")
    return path


def load(name: str) -> dict:
    """Parse configs/<name> (TOML)."""
    path = config_path(name)
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{path}: invalid TOML ({e}); fix the file or restore it from git") from e


def plant_params() -> dict:
    return load("plant.toml")


def conditions():
    """The 32 Table 1 conditions as plant_sim.plant.Condition objects."""
    from plant_sim.plant import Condition
    return [Condition(**c) for c in load("conditions.toml")["condition"]]


def parse_conditions(spec: str):
    """'all', '1,5,26', or 'wind=20,period=12,hs=5.25' (any sea state, no = 0)."""
    from plant_sim.plant import Condition
    table = conditions()
    spec = spec.strip()
    if spec == "all":
        return table
    if "=" in spec:
        kv = dict(part.split("=", 1) for part in spec.split(","))
        try:
            return [Condition(no=int(kv.get("no", 0)), wind=float(kv["wind"]), period=float(kv["period"]),
                              hs=float(kv["hs"]))]
        except KeyError as e:
            raise ValueError(f"condition {spec!r} needs wind=, period= and hs= (missing {e})") from None
    by_no = {c.no: c for c in table}
    out = []
    for part in spec.split(","):
        no = int(part)
        if no not in by_no:
            raise ValueError(f"condition {no} is not in configs/conditions.toml (1..{len(table)})")
        out.append(by_no[no])
    return out


def digest(obj) -> str:
    """Stable short hash of a JSON-serialisable object (config hashes in manifests)."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]
