"""configs/ and models/: where every parameter and the shipped model are found (principle 3).

One resolver for both. configs/ and models/ ship inside the package (package data `propvent.core.configs`
and `propvent.core.models`, mapped from the repository's top-level folders in pyproject.toml), so an
installed wheel finds them with no checkout. Overrides:
- PROPVENT_CONFIGS=DIR: a file of that name in DIR is used instead of the packaged one (a folder
  may hold only the files you change); a TOML file there may hold only the keys you change: it is
  merged key by key over the packaged file (`load`). `propvent --configs DIR` sets it.
- PROPVENT_MODELS=DIR: bare model names (`--model NAME`) are looked up as DIR/NAME.ubj, and
  `propvent train` writes there, instead of the packaged models/.
Outputs (reports/, runs/, data/, optuna/) are relative to the current directory.
"""
from __future__ import annotations

import hashlib
import importlib.resources
import json
import os
import tomllib
from pathlib import Path

CONFIGS_ENV, MODELS_ENV = "PROPVENT_CONFIGS", "PROPVENT_MODELS"


def packaged_configs_dir() -> Path:
    """The configs/ shipped with the package (the checkout's configs/ in an editable install)."""
    return Path(str(importlib.resources.files("propvent.core.configs")))


def packaged_models_dir() -> Path:
    """The models/ shipped with the package (the checkout's models/ in an editable install)."""
    return Path(str(importlib.resources.files("propvent.core.models")))


def config_path(name: str) -> Path:
    """Path of a config file: $PROPVENT_CONFIGS/<name> if that exists, else the packaged one."""
    override = os.environ.get(CONFIGS_ENV)
    if override and (Path(override) / name).is_file():
        return Path(override) / name
    path = packaged_configs_dir() / name
    if not path.is_file():
        where = f" or in {CONFIGS_ENV}={override}" if override else ""
        raise FileNotFoundError(f"config file {name} not found in {path.parent}{where}: reinstall propvent "
                                f"(pip install .) or point {CONFIGS_ENV} at a folder holding {name}")
    return path


def _parse(path: Path) -> dict:
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{path}: invalid TOML ({e}); fix the file or restore it from git") from e


def merged(base: dict, override: dict) -> dict:
    """`override` laid over `base` key by key: tables merge recursively, any other value replaces."""
    out = dict(base)
    for k, v in override.items():
        out[k] = merged(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def load(name: str) -> dict:
    """Parse configs/<name> (TOML); an override in $PROPVENT_CONFIGS is merged key by key over the
    packaged file, so it may hold only the keys it changes."""
    path = config_path(name)
    packaged = packaged_configs_dir() / name
    if path == packaged or not packaged.is_file():
        return _parse(path)
    return merged(_parse(packaged), _parse(path))


def check_configs_dir(folder) -> None:
    """`--configs DIR` / PROPVENT_CONFIGS must be a folder (a typo would silently use the packaged configs)."""
    if not Path(folder).is_dir():
        raise FileNotFoundError(f"config folder {folder} (--configs / {CONFIGS_ENV}) does not exist or is not a "
                                f"folder: give a folder holding the config files you change, e.g. runtime.toml")


def plant_params() -> dict:
    return load("plant.toml")


def models_dir() -> Path:
    """Where bare model names live: $PROPVENT_MODELS, else the packaged models/."""
    env = os.environ.get(MODELS_ENV)
    return Path(env) if env else packaged_models_dir()


def default_model_name(mru: bool = False) -> str:
    """The model every command uses by default (configs/training.toml [default_model] name); mru: the one
    the live monitor runs without --model on a stream that carries the MRU channel ([default_model] with_mru)."""
    return load("training.toml")["default_model"]["with_mru" if mru else "name"]


def model_path(name_or_path: str | os.PathLike | None = None) -> Path:
    """The one model resolver. None: the default model. A bare name (no folder, no suffix):
    models_dir()/NAME.ubj. Anything else is a path (relative to the current directory); a path
    without a suffix gets .ubj. The file need not exist (callers say what to do if it does not)."""
    if name_or_path is None:
        name_or_path = default_model_name()
    p = Path(name_or_path)
    if p.suffix == "" and len(p.parts) == 1:
        return models_dir() / f"{p.name}.ubj"
    return p if p.suffix else p.with_suffix(".ubj")


def shown(path) -> str:
    """A path as reports and recordings print it: relative to the current directory when inside it,
    "<packaged>/models/NAME" for a shipped file (no machine's home folder or site-packages in them),
    else as given."""
    p = Path(path)
    try:
        return str(p.resolve().relative_to(Path.cwd().resolve()))
    except (ValueError, OSError):
        pass
    for kind, where in (("models", packaged_models_dir), ("configs", packaged_configs_dir)):
        try:
            return f"<packaged>/{kind}/{p.resolve().relative_to(where().resolve())}"
        except (ValueError, OSError):
            continue
    return str(path)


def file_digest(path) -> str:
    """sha256 of a file's bytes, 16 hex digits (which model a recording or report used)."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


def digest(obj) -> str:
    """Stable short hash of a JSON-serialisable object (config hashes in manifests)."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def write_json(target, obj, indent: int | None = 1) -> None:
    """Every `--json` of the CLI: a path (folders created), or "-" for one JSON line on stdout."""
    text = json.dumps(obj, indent=None if target == "-" else indent, default=str)
    if str(target) == "-":
        print(text, flush=True)
        return
    p = Path(target)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(text + "\n")
