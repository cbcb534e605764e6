"""`minimize`: asks, evaluates and tells until exactly ``budget`` objective calls (fits) have been
spent, for POA/PSO/GA (training/optimizers.py) and for Optuna's TPE and random samplers over the same
Space (training/search_space.py). Every fit is a trial of an Optuna study (training/study.py); a study
that already holds trials is resumed."""
from __future__ import annotations

import math
import warnings
from collections import defaultdict, deque
from dataclasses import dataclass, field

import numpy as np
import optuna
from optuna.trial import TrialState

from . import study as store
from .optimizers import NAMES, POPULATION, load_settings, make_optimizer
from .search_space import Space


@dataclass
class Result:
    best_params: dict | None
    best_value: float
    best_x: np.ndarray | None          # unit-box point of the best params
    n_fits: int                        # objective calls made by this call
    n_stored: int                      # COMPLETE trials already in the study (counted against budget)
    n_replayed: int                    # asks answered from those stored trials (resume replay)
    n_cached: int                      # asks answered from the cache (no fit, no budget)
    n_asked: int                       # points asked of the optimiser / sampler by this call
    history: list = field(repr=False)  # (params, value) of every fit, stored ones first, in trial order
    study: optuna.Study | None = field(default=None, repr=False)


def _check_study(study, name, seed, space):
    """Tag the study with optimiser, seed and space; refuse to resume a study of another run."""
    want = {"optimizer": name, "seed": int(seed), "space": space.specs}
    have = study.user_attrs
    for k, v in want.items():
        if k in have and have[k] != v:
            raise ValueError(f"study {study.study_name!r} was made with {k} = {have[k]!r}, not {v!r}; "
                             f"use another study name or storage")
        if k not in have:
            study.set_user_attr(k, v)


def _make_sampler(name, seed, settings):
    if name == "random":
        return optuna.samplers.RandomSampler(seed=seed)
    kw = {"n_startup_trials": int(settings.get("n_startup_trials", settings.get("population", 10)))}
    if settings.get("multivariate", False):
        kw["multivariate"] = True
    return optuna.samplers.TPESampler(seed=seed, **kw)


def minimize(objective, space: Space | None, name: str, budget: int, seed: int, settings: dict | None = None,
             study: optuna.Study | None = None, cache: bool = True, progress: bool = False) -> Result:
    """Minimise ``objective(params) -> float`` over `space` with optimiser `name`, spending exactly
    `budget` objective calls (fits), and record every fit as a COMPLETE trial of `study`.

    name: "poa" | "pso" | "ga" (ask/tell, trials enqueued with their params) or "tpe" | "random"
    (Optuna samplers seeded with `seed`; the study's sampler is replaced). settings: the optimiser's
    table (tuning.toml via load_settings when None); settings["budget"] is set to `budget`.
    study: an Optuna study (propvent.training.study.open_study); None = a fresh in-memory study.
    cache: a configuration already evaluated (same Space.key, i.e. after integer rounding) is answered
    from memory: no fit, no budget, no trial (for tpe/random the sampler's trial is kept, with its
    cached value and user attribute cached = True, and is not counted). At most 20 x budget points
    are asked, so a converged population cannot loop forever (a warning says if it stopped early).
    The last batch is truncated so every optimiser gets the same number of fits.

    Resume: COMPLETE trials already in the study count against the budget and preload the cache; for
    POA/PSO/GA the optimiser is rebuilt from `seed` and re-run from the start, each asked point found
    in the stored history is answered with its stored value (replay, no fit), so its state is exactly
    that of the interrupted run, and then it continues. Exact for a deterministic objective and the
    same settings; POA's schedule T depends on `budget`, so POA replays exactly only if the budget is
    unchanged (stored trials it does not re-ask still count). Trials left RUNNING/WAITING by a crash
    are marked FAIL. An objective that raises marks its trial FAIL and re-raises; NaN is stored as inf.
    """
    if name not in NAMES:
        raise ValueError(f"unknown optimiser {name!r}; choose from {list(NAMES)}")
    space = space if space is not None else Space.from_config()
    settings = dict(load_settings(name) if settings is None else settings)
    settings["budget"] = int(budget)
    if study is None:
        study = optuna.create_study(direction="minimize", sampler=optuna.samplers.RandomSampler(seed=seed))
    _check_study(study, name, seed, space)
    store.fail_stale_trials(study)

    history = [(dict(t.params), float(t.value)) for t in store.complete_trials(study)
               if not t.user_attrs.get("cached")]
    n_stored = spent = len(history)
    memo = {space.key(p): v for p, v in history} if cache else {}
    stored = defaultdict(deque)                   # key -> stored values not yet replayed, in order
    for p, v in history:
        stored[space.key(p)].append(v)
    counts = {"replayed": 0, "cached": 0, "asked": 0, "fits": 0}
    dists = space.distributions()
    max_asked = 20 * int(budget)

    def lookup(key):
        """Value known without a fit (stored trial being replayed, or cache), else None."""
        if stored.get(key):
            counts["replayed"] += 1
            return stored[key].popleft()
        if cache and key in memo:
            counts["cached"] += 1
            return memo[key]
        return None

    def fit(trial, params, key):
        nonlocal spent
        try:
            value = float(objective(params))
        except BaseException:
            study.tell(trial, state=TrialState.FAIL)
            raise
        if math.isnan(value):
            trial.set_user_attr("nan", True)
            value = math.inf
        study.tell(trial, value)
        spent += 1
        counts["fits"] += 1
        history.append((params, value))
        if cache:
            memo[key] = value
        bar.update(1)
        return value

    from tqdm import tqdm
    bar = tqdm(total=int(budget), initial=min(spent, int(budget)), disable=not progress, desc=f"{name} seed {seed}")
    opt = None
    try:
        if name in POPULATION:
            opt = make_optimizer(name, space.dim, seed, settings)
            while spent < budget and counts["asked"] < max_asked:
                X = opt.ask()
                f = []
                for x in X:
                    if spent >= budget or counts["asked"] >= max_asked:
                        break
                    counts["asked"] += 1
                    params = space.decode(x)
                    key = space.key(params)
                    value = lookup(key)
                    if value is None:
                        study.enqueue_trial(params, user_attrs={"x_unit": x.tolist()})
                        trial = study.ask(dists)
                        if trial.params != params:
                            study.tell(trial, state=TrialState.FAIL)
                            raise RuntimeError(f"Optuna did not take the enqueued params: {trial.params} != {params}")
                        value = fit(trial, params, key)
                    f.append(value)
                opt.tell(X[:len(f)], f)
        else:
            study.sampler = _make_sampler(name, seed, settings)
            while spent < budget and counts["asked"] < max_asked:
                counts["asked"] += 1
                trial = study.ask(dists)
                params = dict(trial.params)
                key = space.key(params)
                value = lookup(key)
                if value is None:
                    fit(trial, params, key)
                else:                      # the sampler's trial must be closed; not counted on resume
                    trial.set_user_attr("cached", True)
                    study.tell(trial, value)
    finally:
        bar.close()

    if spent < budget:
        warnings.warn(f"{name} seed {seed}: stopped after {counts['asked']} asks with {spent}/{budget} fits "
                      f"(the optimiser keeps proposing evaluated configurations)", RuntimeWarning, stacklevel=2)
    if history:
        i = int(np.argmin([v for _, v in history]))
        best_params, best_value = history[i]
        best_x = (opt.best_x if opt is not None and opt.best_x is not None
                  and space.key(space.decode(opt.best_x)) == space.key(best_params) else space.encode(best_params))
    else:
        best_params, best_value, best_x = None, math.inf, None
    return Result(best_params, best_value, best_x, counts["fits"], n_stored, counts["replayed"], counts["cached"],
                  counts["asked"], history, study)
