"""Optuna trial store shared by every optimiser (POA, PSO, GA drive it via enqueue_trial + ask/tell;
TPE and random search use Optuna's own samplers on the same study).

One study per (optimiser, seed), named by the caller, e.g. ``study_name("ga", 3) == "ga-seed3"``.
Storage defaults to ``configs/tuning.toml [store].storage`` (``sqlite:///optuna/propvent.db``; a
relative sqlite path resolves against the repo root, not the working directory), overridable by the
``PROPVENT_OPTUNA_STORAGE`` environment variable or the ``storage`` argument. ``""`` or ``":memory:"``
gives an in-memory study. View with ``optuna-dashboard sqlite:///optuna/propvent.db``.

Shared SQLite with parallel writers has locking problems (docs/sources.md 3): one controller process
per study asks/enqueues/tells; workers (if any) only evaluate.
"""
from __future__ import annotations

import os
import warnings
from pathlib import Path

import optuna
from optuna.trial import TrialState

from ..core.config import load

# Optuna logs one INFO line per finished trial; keep warnings and errors only.
optuna.logging.set_verbosity(optuna.logging.WARNING)

DEFAULT_STORAGE = "sqlite:///optuna/propvent.db"
ENV_STORAGE = "PROPVENT_OPTUNA_STORAGE"


def _configured_storage() -> str:
    try:
        return load("tuning.toml").get("store", {}).get("storage", DEFAULT_STORAGE)
    except FileNotFoundError:
        return DEFAULT_STORAGE


def resolve_storage(storage: str | None = None) -> str | None:
    """Storage URL to pass to Optuna (None = in-memory).

    ``storage=None`` takes $PROPVENT_OPTUNA_STORAGE, else tuning.toml, else DEFAULT_STORAGE.
    For sqlite URLs a relative file path is made absolute against the current directory and the parent
    directory of the database file is created if missing (SQLite does not create directories).
    """
    if storage is None:
        storage = os.environ.get(ENV_STORAGE) or _configured_storage()
    if storage in ("", ":memory:", "memory"):
        return None
    prefix = "sqlite:///"
    if storage.startswith(prefix):
        path, sep, query = storage[len(prefix):].partition("?")
        if path and path != ":memory:":
            p = Path(path)
            if not p.is_absolute():
                p = Path.cwd() / p
            p.parent.mkdir(parents=True, exist_ok=True)
            storage = f"{prefix}{p}{sep}{query}"
    return storage


def study_name(name: str, seed: int, template: str | None = None) -> str:
    """Study name for optimiser `name` and `seed` from tuning.toml [store].study_name."""
    if template is None:
        try:
            template = load("tuning.toml").get("store", {}).get("study_name", "{name}-seed{seed}")
        except FileNotFoundError:
            template = "{name}-seed{seed}"
    return template.format(name=name, seed=seed)


# the objective's name in the study (optuna-dashboard and Optuna's logs show it), per tuning fitness kind
# (training/metrics.py fitness)
METRIC_NAMES = {"error": "validation error", "balanced": "validation 1 - balanced accuracy"}


def open_study(name: str, storage: str | None = None, sampler=None, fitness: str = "error") -> optuna.Study:
    """Create or load (load_if_exists) the minimisation study `name` in `storage`, its objective named
    after the fitness kind (METRIC_NAMES)."""
    url = resolve_storage(storage)
    if url and url.startswith("sqlite"):
        # parallel tuning runs write to one file (one study each): wait for SQLite's lock, don't fail
        url = optuna.storages.RDBStorage(url, engine_kwargs={"connect_args": {"timeout": 120}})
    study = optuna.create_study(storage=url, study_name=name, sampler=sampler,
                                direction="minimize", load_if_exists=True)
    metric = METRIC_NAMES.get(fitness, f"validation {fitness}")
    if study.metric_names != [metric]:
        with warnings.catch_warnings():      # experimental since Optuna 3.2, still in 5.1
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            study.set_metric_names([metric])
    return study


def complete_trials(study: optuna.Study) -> list[optuna.trial.FrozenTrial]:
    """COMPLETE trials in trial-number order (the evaluation order)."""
    trials = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    return sorted(trials, key=lambda t: t.number)


def fail_stale_trials(study: optuna.Study) -> int:
    """Mark trials left RUNNING or WAITING by an interrupted run as FAIL; return how many.

    A WAITING trial (enqueued, never asked) would otherwise be popped by the next ``study.ask()``
    in place of the trial we enqueue; a RUNNING one (killed mid-fit) would stay open forever.
    Assumes one controller per study (no other live process is evaluating its trials).
    """
    n = 0
    for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        study.tell(t.number, state=TrialState.FAIL)
        n += 1
    # Optuna cannot tell a WAITING trial; popping it with ask() makes it RUNNING first.
    for _ in study.get_trials(deepcopy=False, states=(TrialState.WAITING,)):
        trial = study.ask()
        trial.set_user_attr("stale", True)
        study.tell(trial, state=TrialState.FAIL)
        n += 1
    return n
