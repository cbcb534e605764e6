"""Optimisers, Space, driver and Optuna trial store (training/optimizers.py, search_space.py, search.py, study.py).

Known functions only (no data, no XGBoost): a shifted sphere over the Space's unit encoding.
"""
import math

import numpy as np
import optuna
import pytest

from propvent.training import study as store
from propvent.training.optimizers import NAMES, POPULATION, load_settings, make_optimizer
from propvent.training.search import minimize
from propvent.training.search_space import Space

SPACE = Space.from_config()                      # the 8-d XGBoost space of configs/tuning.toml
SMALL = Space({                                  # 2 ints + 2 floats, one of each on a log scale
    "depth": {"type": "int", "low": 2, "high": 6},
    "trees": {"type": "int", "low": 10, "high": 400, "log": True},
    "rate": {"type": "float", "low": 1e-3, "high": 1.0, "log": True},
    "frac": {"type": "float", "low": 0.5, "high": 1.0},
})


class Sphere:
    """Shifted sphere sum (u - c)^2 over the unit encoding of the params; records every call."""

    def __init__(self, space):
        self.space, self.calls = space, []
        self.c = np.linspace(0.2, 0.8, space.dim)

    def __call__(self, params):
        value = float(((self.space.encode(params) - self.c) ** 2).sum())
        self.calls.append((dict(params), value))
        return value


def test_config_and_space():
    assert SPACE.names == ["max_depth", "min_child_weight", "n_estimators", "alpha", "lambda", "gamma",
                           "subsample", "colsample_bytree"]
    lo, hi = SPACE.decode(np.zeros(8)), SPACE.decode(np.ones(8))
    assert lo == {"max_depth": 2, "min_child_weight": 0.5, "n_estimators": 20, "alpha": 0.0, "lambda": 0.1,
                  "gamma": 0.0, "subsample": 0.5, "colsample_bytree": 0.5}
    assert hi == {"max_depth": 10, "min_child_weight": 10.0, "n_estimators": 300, "alpha": 5.0, "lambda": 10.0,
                  "gamma": 2.0, "subsample": 1.0, "colsample_bytree": 1.0}
    assert math.isclose(SPACE.decode(np.full(8, 0.5))["lambda"], 1.0)        # log scale: geometric middle
    # every integer gets an equal share of [0, 1]
    depths = [SPACE.decode(np.r_[u, np.zeros(7)])["max_depth"] for u in np.linspace(0, 1, 9001)]
    counts = np.bincount(depths)[2:]
    assert len(counts) == 9 and counts.max() - counts.min() <= 2
    rng = np.random.default_rng(0)
    for u in rng.random((50, 8)):
        p = SPACE.decode(u)
        assert SPACE.contains(p) and SPACE.key(SPACE.decode(SPACE.encode(p))) == SPACE.key(p)
    assert SPACE.to_xgb(lo)["reg_alpha"] == 0.0 and "reg_lambda" in SPACE.to_xgb(lo)
    s = load_settings("pso")
    assert (s["w"], s["c1"], s["c2"], s["vmax_frac"], s["population"]) == (0.7298, 1.49618, 1.49618, 0.2, 10)
    assert load_settings("ga")["pm"] == "1/d" and load_settings("poa")["centred"] is True
    assert optuna.logging.get_verbosity() == optuna.logging.WARNING


def test_ask_tell_protocol():
    opt = make_optimizer("ga", 3, 0, {"population": 6})
    X = opt.ask()
    assert X.shape == (6, 3) and np.array_equal(opt.ask(), X)            # ask is idempotent until tell
    with pytest.raises(ValueError):
        opt.tell(X[::-1], np.zeros(6))
    opt.tell(X[:4], np.arange(4.0))                                       # truncated batch
    assert opt.best_f == 0.0 and np.array_equal(opt.best_x, X[0])
    assert opt.ask().shape == (5, 3)                                     # N - elitism children
    poa = make_optimizer("poa", 4, 0, {"population": 5, "budget": 25})
    Z = poa.ask()
    assert Z.min() >= 0 and Z.max() <= 1 and poa.cand.min() < 0          # searches [-1,1], returns [0,1]
    assert poa.T == 2


@pytest.mark.parametrize("name", NAMES)
def test_improves_on_sphere(name):
    f = Sphere(SPACE)
    r = minimize(f, SPACE, name, 60, seed=0)
    values = [v for _, v in f.calls]
    first_population = min(values[:10])
    assert r.best_value == min(values)
    if name == "random":     # i.i.d. samples: the best of 60 is in the first 10 with probability 1/6
        assert r.best_value <= first_population
    else:
        assert r.best_value < first_population
    assert f(r.best_params) == r.best_value and SPACE.key(SPACE.decode(r.best_x)) == SPACE.key(r.best_params)


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("space", [SPACE, SMALL], ids=["xgb8", "small4"])
def test_bounds_integers_and_equal_budget(name, space):
    for budget, cache in ((37, True), (23, False)):
        f = Sphere(space)
        r = minimize(f, space, name, budget, seed=1, cache=cache)
        assert len(f.calls) == budget == r.n_fits                        # exact, last batch truncated
        assert all(space.contains(p) for p, _ in f.calls)                # within bounds, ints are ints
        if cache:
            keys = [space.key(p) for p, _ in f.calls]
            assert len(set(keys)) == len(keys)                          # nothing re-fitted
        trials = r.study.get_trials(states=(optuna.trial.TrialState.COMPLETE,))
        fitted = [t for t in trials if not t.user_attrs.get("cached")]
        assert [t.params for t in fitted] == [p for p, _ in f.calls]


def test_guard_against_endless_duplicates():
    tiny = Space({"a": {"type": "int", "low": 0, "high": 2}, "b": {"type": "int", "low": 0, "high": 2}})
    for name in POPULATION:
        f = Sphere(tiny)
        with pytest.warns(RuntimeWarning, match="stopped after"):
            r = minimize(f, tiny, name, 20, seed=0)
        assert r.n_fits == len(f.calls) <= 9 and r.n_asked == 400


@pytest.mark.parametrize("name", NAMES)
def test_deterministic_by_seed(name):
    runs = [minimize(Sphere(SPACE), SPACE, name, 30, seed=s).history for s in (3, 3, 4)]
    assert runs[0] == runs[1]
    assert runs[0] != runs[2]


def _complete(study):
    return store.complete_trials(study)


@pytest.mark.parametrize("name", ["ga", "pso", "tpe"])
def test_resume(tmp_path, name):
    """Budget 20, then 40 on the same study: 40 trials, the first 20 not re-fitted. GA on a sqlite
    file reopened as a new process would; PSO and TPE on one in-memory study (sqlite costs ~50 ms a
    trial here, mostly commits)."""
    sname = store.study_name(name, 0)
    assert sname == f"{name}-seed0"
    if name == "ga":
        url = f"sqlite:///{tmp_path}/nested/dir/propvent.db"             # parent dirs do not exist yet
        reopen = lambda: store.open_study(sname, url)
    else:
        mem = store.open_study(sname, "")
        reopen = lambda: mem
    first = Sphere(SPACE)
    minimize(first, SPACE, name, 20, seed=0, study=reopen())
    if name == "ga":
        assert (tmp_path / "nested" / "dir" / "propvent.db").exists()

    second = Sphere(SPACE)
    r = minimize(second, SPACE, name, 40, seed=0, study=reopen())
    assert len(second.calls) == 20 and r.n_stored == 20 and r.n_fits == 20
    done = {SPACE.key(p) for p, _ in first.calls}
    assert not any(SPACE.key(p) in done for p, _ in second.calls)      # the first 20 are not re-fitted
    assert len(_complete(reopen())) == 40 and len(r.history) == 40
    if name in ("ga", "pso"):     # deterministic replay: identical to an uninterrupted 40-fit run
        whole = minimize(Sphere(SPACE), SPACE, name, 40, seed=0)
        assert r.history == whole.history
        assert (r.best_params, r.best_value) == (whole.best_params, whole.best_value)
    with pytest.raises(ValueError, match="made with optimizer"):
        minimize(Sphere(SPACE), SPACE, "poa", 40, seed=0, study=reopen())


def test_resume_after_crash_poa():
    """A fit that raises leaves a FAIL trial; a stale WAITING trial is failed; the resumed POA run
    (same budget, so the same schedule T) equals an uninterrupted one."""
    whole = minimize(Sphere(SPACE), SPACE, "poa", 45, seed=2)

    class Crash(Sphere):
        def __call__(self, params):
            if len(self.calls) == 25:
                raise KeyboardInterrupt
            return super().__call__(params)

    study = optuna.create_study(direction="minimize")
    with pytest.raises(KeyboardInterrupt):
        minimize(Crash(SPACE), SPACE, "poa", 45, seed=2, study=study)
    study.enqueue_trial({"max_depth": 3})                               # left WAITING, e.g. a kill
    states = [t.state for t in study.trials]
    assert states.count(optuna.trial.TrialState.COMPLETE) == 25 and states[25] == optuna.trial.TrialState.FAIL

    f = Sphere(SPACE)
    r = minimize(f, SPACE, "poa", 45, seed=2, study=study)
    assert len(f.calls) == 20 and r.history == whole.history and r.best_value == whole.best_value
    assert not study.get_trials(states=(optuna.trial.TrialState.WAITING, optuna.trial.TrialState.RUNNING))
    assert len(_complete(study)) == 45


def test_nan_is_stored_as_inf():
    f = Sphere(SMALL)
    r = minimize(lambda p: math.nan if p["depth"] == 2 else f(p), SMALL, "pso", 30, seed=0)
    assert r.n_fits == 30 and math.isfinite(r.best_value)
    bad = [t for t in _complete(r.study) if t.params["depth"] == 2]
    assert bad and all(t.value == math.inf and t.user_attrs["nan"] for t in bad)


def _tuning_file(tmp_path, runs, validation_rows=10000):
    import json
    recs = [{"optimizer": "xgboost-default", "seed": 0, "best_params": {"n_estimators": 1, "max_depth": 1},
             "best_validation": 0.0}]  # the baseline is never a candidate
    recs += [{"optimizer": o, "seed": s, "best_validation": v, "best_params": {"n_estimators": n, "max_depth": d}}
             for o, s, v, n, d in runs]
    p = tmp_path / "tuning.json"
    p.write_text(json.dumps({"runs": recs, "validation_rows": validation_rows}))
    return p


def test_shipped_configuration_one_se_cheapest(tmp_path):
    from propvent.training.tune import best_from_tuning
    # e = 0.05, n = 10000 -> SE = sqrt(0.05 * 0.95 / 10000) = 0.00218
    p = _tuning_file(tmp_path, [("ga", 0, 0.0500, 300, 10), ("pso", 1, 0.0520, 100, 4),
                                ("poa", 2, 0.0515, 50, 10), ("tpe", 3, 0.0530, 20, 2)])
    best = best_from_tuning(p, "best")
    assert (best["optimizer"], best["selection"]["rule"]) == ("ga", "best")
    pick = best_from_tuning(p, "one_se_cheapest")
    assert pick["optimizer"] == "pso"       # cost 400 < 500 (poa); tpe (cost 40) lies outside one SE
    assert abs(pick["selection"]["standard_error"] - np.sqrt(0.05 * 0.95 / 10000)) < 1e-12
    assert pick["selection"]["candidates"] == 3
    with pytest.raises(ValueError, match="selection must be"):
        best_from_tuning(p, "smallest")


def test_shipped_configuration_needs_validation_rows(tmp_path):
    from propvent.training.tune import best_from_tuning
    p = _tuning_file(tmp_path, [("ga", 0, 0.05, 300, 10)], validation_rows=None)
    with pytest.raises(ValueError, match="validation_rows"):
        best_from_tuning(p, "one_se_cheapest")
    with pytest.raises(FileNotFoundError, match="propvent tune"):
        best_from_tuning(tmp_path / "missing.json")
