"""Issue 12: the core install works without the optional extras ([onnx], [reports], [dashboard]), and
what needs one says which."""
import subprocess
import sys

import pytest

from conftest import ROOT

BLOCK = ("onnx", "onnxruntime", "onnxmltools", "skl2onnx", "sklearn", "matplotlib", "optuna_dashboard")

_WITHOUT_EXTRAS = f"""
import importlib.abc, sys
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in {BLOCK!r}:
            raise ModuleNotFoundError(f"No module named {{name!r}} (blocked: not in the core install)", name=name)
sys.meta_path.insert(0, Block())
import logging
logging.basicConfig(level=logging.INFO, format="%(message)s")
import propvent.monitor.live, propvent.chain.pipeline, propvent.training.control_eval, propvent.training.study, propvent.training.tune, propvent.cli  # noqa
from propvent.chain.classifier import Classifier, onnx_available
assert not onnx_available()
clf = Classifier("default", backend="auto")
print("BACKEND", clf.backend)
"""


def test_core_runs_without_the_optional_extras(tmp_path):
    """Imports and the classifier's auto order (compiled, onnx only if installed, xgboost) with every
    optional package hidden."""
    r = subprocess.run([sys.executable, "-c", _WITHOUT_EXTRAS], capture_output=True, text=True, timeout=300,
                       cwd=ROOT, env={**__import__("os").environ, "PROPVENT_CACHE": str(tmp_path)})
    assert r.returncode == 0, r.stderr
    assert "BACKEND compiled" in r.stdout
    assert "classifier for" in r.stderr and "compiled backend" in r.stderr      # the one log line


def test_report_figures_name_the_extra_when_matplotlib_is_missing(monkeypatch):
    from propvent.training import evaluate
    monkeypatch.setitem(sys.modules, "matplotlib", None)      # import matplotlib -> ModuleNotFoundError
    with pytest.raises(SystemExit, match=r"pip install -e '\.\[reports\]'"):
        evaluate._plt()


def test_studies_name_their_objective():
    from propvent.training import study
    s = study.open_study("t-seed0", storage=":memory:")
    assert s.metric_names == ["validation error"]
    assert study.open_study("t-seed1", storage=":memory:", fitness="balanced").metric_names == \
        ["validation 1 - balanced accuracy"]
