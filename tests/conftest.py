import os
import subprocess
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture
def endpoint():
    from propvent.core import net
    return f"tcp/127.0.0.1:{net.free_port()}"


def propvent_cmd(*args):
    """The real console entry point, run as its own process with this interpreter."""
    return [sys.executable, "-m", "propvent.cli", *args]


def run_propvent(*args, timeout=120, check=True, env=None):
    """env: variables set for the command on top of this process's."""
    r = subprocess.run(propvent_cmd(*args), capture_output=True, text=True, timeout=timeout, cwd=ROOT,
                       env=None if env is None else {**os.environ, **env})
    if check and r.returncode != 0:
        raise AssertionError(f"propvent {' '.join(args)} failed ({r.returncode}):\n{r.stdout}\n{r.stderr}")
    return r


@pytest.fixture(scope="session")
def small_model(tmp_path_factory):
    """A real XGBoost model trained in seconds on a short simulation of conditions 12 (full
    ventilation in regular seas) and 7 (partial only), through the real pipeline, saved with a real manifest."""
    from propvent.chain.pipeline import PipelineSettings
    from propvent.plant_sim.dataset import simulate
    from propvent.plant_sim.truth import category
    from propvent.core import conditions, config
    from propvent.training import data, model
    cfg = data.training_config()
    settings = PipelineSettings.from_config()
    parts = []
    for c, r in zip(conditions.parse("12,7"), simulate(config.plant_params(), conditions.parse("12,7"), 40.0, seed=11)):
        parts.append(data.stream_rows(r, settings, 50.0, 2.0, c.no, "regular", category(r["level"])))
    rows = data.Rows.concat(parts)
    hyper = {"max_depth": 4, "n_estimators": 30, "min_child_weight": 1.0, "alpha": 0.0, "lambda": 1.0,
             "gamma": 0.0, "subsample": 1.0, "colsample_bytree": 1.0}
    b = model.fit(rows.X, rows.y, hyper, cfg, seed=0)
    path = tmp_path_factory.mktemp("model") / "small.ubj"
    model.save_model(b, path, {"kind": "propvent-model", "pipeline": settings.as_dict(), "hyperparameters": hyper,
                               "feature_names": list(settings.feature_names)})
    assert np.mean(model.predict_state(b, rows.X) == rows.y) > 0.8
    return path
