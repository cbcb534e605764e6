"""Issue 17: the shipped models load on any machine. A model is refused when a setting differs in
substance, never for floating-point noise: the last bits of a derived constant differ between CPUs'
maths kernels (np.polyfit through OpenBLAS gave other 15th digits with OPENBLAS_CORETYPE=Prescott).

Kinds of comparison here: the manifests were written on another machine (cross-machine: rules, not
bits); fit_open_water against LAPACK is a second method (tolerance); the perturbed-manifest demo runs
real processes."""
import json
import math
import shutil

import numpy as np
import pytest

from conftest import run_propvent
from propvent.chain import drive, model_file
from propvent.core import config, net
from propvent.chain.pipeline_settings import SETTING_RULES, PipelineSettings, differences

SHIPPED = ("default", "motion", "horizon", "horizon-motion")


def _manifest(name):
    return json.loads(config.model_path(name).with_suffix(".json").read_text())


def _nudge(x: float, ulps: int) -> float:
    for _ in range(abs(ulps)):
        x = math.nextafter(x, math.inf if ulps > 0 else -math.inf)
    return x


def _perturb_derived(pipeline: dict, ulps: int = 3) -> dict:
    """A copy of a manifest's pipeline section with every derived float moved by a few ulps, as
    another CPU's kernels would leave it."""
    out = json.loads(json.dumps(pipeline))
    dm = out.get("drive_model")
    assert dm, "the shipped models carry a drive model"
    for key in drive.DERIVED:
        v = dm[key]
        dm[key] = [_nudge(c, ulps) for c in v] if isinstance(v, list) else _nudge(v, ulps)
    return out


def test_open_water_fit_is_exact_and_agrees_with_lapack():
    """Second method: numpy.polyfit (LAPACK least squares) gives the same cubic to its own rounding;
    ours is the exact rational solution, so the normal equations' residual is zero to the last bit."""
    P = config.plant_params()["propeller"]
    for table in ("KT_table", "KQ_table"):
        ours = np.array(drive.fit_open_water(P["J_table"], P[table]))
        np.testing.assert_allclose(ours, np.polyfit(P["J_table"], P[table], 3), rtol=1e-11, atol=0)
        J, K = np.array(P["J_table"]), np.array(P[table])
        resid = drive.open_water_coefficient(ours, J) - K
        assert np.abs(np.vander(J, 4).T @ resid).max() < 1e-15       # A^T r = 0: the least-squares optimum
    with pytest.raises(ValueError, match="degree-3"):
        drive.fit_open_water([0.0, 0.1], [0.4, 0.3])


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_manifest_with_derived_floats_off_by_ulps_loads(name):
    man = _manifest(name)
    settings = model_file.settings_for(man)
    assert settings.mismatch(man["pipeline"]) == []
    for ulps in (-4, 1, 4):
        assert settings.mismatch(_perturb_derived(man["pipeline"], ulps)) == []


@pytest.mark.parametrize("change, key", [
    (lambda p: p.update(rms_window=0.025), "rms_window"),                          # a window 20 -> 25 ms
    (lambda p: p.update(feature_names=p["feature_names"][:-1]), "feature_names"),    # another feature set
    (lambda p: p.update(variant="paper"), "variant"),
    (lambda p: p["lags"]["seconds"].append(2.0), "lags.seconds"),                   # one lag more
    (lambda p: p["lags"]["seconds"].__setitem__(0, 0.3), "lags.seconds[0]"),
    (lambda p: p["drive_model"].update(k_t=p["drive_model"]["k_t"] * (1 + 1e-6)), "drive_model.k_t"),
    (lambda p: p["drive_model"]["kq_coeffs"].__setitem__(3, 0.0676), "drive_model.kq_coeffs[3]"),
    (lambda p: p["drive_model"].update(h0=_nudge(5.0, 1)), "drive_model.h0"),       # copied from a config: exact
    (lambda p: p.update(speed_q=_nudge(4.0, 1)), "speed_q"),
    (lambda p: p["episode"].pop("off"), "episode.off"),
])
def test_real_changes_are_refused_with_the_key_named(change, key):
    man = _manifest("default")
    settings = model_file.settings_for(man)
    p = json.loads(json.dumps(man["pipeline"]))
    change(p)
    diff = settings.mismatch(p)
    assert diff and any(d.startswith(key + ":") or d.startswith(key + "[") for d in diff), diff
    with pytest.raises(ValueError, match="other pipeline settings") as e:
        model_file.check_pipeline({"pipeline": p}, settings, "m.json")
    assert key.split("[")[0] in str(e.value)


def test_every_leaf_kind_has_its_own_rule():
    assert differences({"n": 20}, {"n": 20}) == [] and differences({"n": 20}, {"n": 21})
    assert differences({"w": 0.02}, {"w": _nudge(0.02, 1)})                  # a copied float: exact
    assert differences({"s": "drive"}, {"s": "motion"}) and differences({"b": True}, {"b": 1})
    assert differences({"x": None}, {"x": 0.0}) and differences({"l": [1, 2]}, {"l": [1, 2, 3]})
    d = "drive_model.k_t"
    assert d in SETTING_RULES
    assert differences({"drive_model": {"k_t": 367.28}}, {"drive_model": {"k_t": _nudge(367.28, 5)}}) == []
    assert differences({"drive_model": {"k_t": 367.28}}, {"drive_model": {"k_t": 367.28 * (1 + 1e-8)}})
    assert differences({"drive_model": {"k_t": 367.28}}, {"drive_model": {"k_t": math.nan}})


def _model_copy(tmp_path, pipeline_change):
    """models/default.{ubj,json} copied to tmp_path with its manifest's pipeline changed."""
    src = config.model_path("default")
    shutil.copy(src, tmp_path / "default.ubj")
    man = _manifest("default")
    man["pipeline"] = pipeline_change(man["pipeline"])
    (tmp_path / "default.json").write_text(json.dumps(man))
    return tmp_path / "default.ubj"


def test_a_demo_runs_the_shipped_model_with_its_derived_floats_off_by_ulps(tmp_path):
    model = _model_copy(tmp_path, lambda p: _perturb_derived(p, 3))
    r = run_propvent("demo", "--duration", "3", "--model", str(model), "--listen",
                     f"tcp/127.0.0.1:{net.free_port()}", "--rerun", str(tmp_path / "rec"), timeout=120)
    assert "propvent demo summary" in r.stdout and "3000 received" in r.stdout


def test_a_demo_refuses_a_model_with_another_rms_window_naming_it(tmp_path):
    model = _model_copy(tmp_path, lambda p: dict(p, rms_window=0.025))
    r = run_propvent("demo", "--duration", "3", "--model", str(model), "--listen",
                     f"tcp/127.0.0.1:{net.free_port()}", "--rerun", str(tmp_path / "rec"), timeout=60, check=False)
    assert r.returncode != 0
    assert "rms_window: model 0.025 vs monitor 0.02" in r.stderr and "propvent train" in r.stderr


def test_settings_of_this_machine_match_what_a_fresh_derivation_gives():
    """Within one process the derivation is deterministic: two derivations agree bit for bit (same
    machine, same code)."""
    assert PipelineSettings.from_config().as_dict() == PipelineSettings.from_config().as_dict()


@pytest.mark.skipif(bool(__import__("os").environ.get("PROPVENT_UNPINNED")), reason="make test-unpinned: floats on purpose")
def test_the_installed_packages_are_the_pinned_set():
    """`make install` installs constraints.txt's versions: the suite runs on the set it passed with."""
    from importlib import metadata
    from pathlib import Path
    lock = Path(__file__).resolve().parent.parent / "constraints.txt"
    pins = {}
    for line in lock.read_text().splitlines():
        line = line.split("#")[0].strip()
        if line:
            name, _, version = line.partition("==")
            assert version, f"{lock}: {line!r} is not a name==version pin (regenerate with `make lock`)"
            pins[name.lower()] = version
    assert {"numpy", "scipy", "xgboost-cpu", "eclipse-zenoh", "rerun-sdk"} <= set(pins)
    wrong = {n: (v, metadata.version(n)) for n, v in pins.items()
             if n in {d.metadata["Name"].lower() for d in metadata.distributions()} and metadata.version(n) != v}
    assert not wrong, f"installed versions differ from {lock} (pinned, installed): {wrong}; run `make install`"
