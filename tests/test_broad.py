"""Issue 19: the broad training distribution, the h/R forecaster and the forecaster's place in the
model files (fast checks; the trained models themselves are judged in runs/broad, docs/results.md)."""
import dataclasses
import json

import numpy as np
import pytest

from propvent.chain import model_file
from propvent.chain.features import Forecast, forecast_inputs, forecast_lag_sets
from propvent.chain.pipeline import PipelineSettings, build_stages
from propvent.training import broad


def test_sea_state_draws_are_seeded_apart_and_inside_their_ranges():
    cfg = broad.broad_config()
    draws = {s: broad.draw_sea_states(s) for s in broad.SPLITS}
    assert draws["train"] == broad.draw_sea_states("train")                      # seeded
    nos = [c.no for d in draws.values() for c in d]
    assert len(nos) == len(set(nos))                                            # streams never share an id
    for d in draws.values():
        for c in d:
            assert cfg["wind"][0] <= c.wind <= cfg["wind"][1] and cfg["period"][0] <= c.period <= cfg["period"][1]
            assert cfg["hs"][0] <= c.hs <= cfg["hs"][1]
    pairs = {(c.wind, c.period, c.hs) for c in draws["train"]}
    assert not pairs & {(c.wind, c.period, c.hs) for c in draws["test"]}       # held-out sea states


def test_ridge_recovers_a_linear_law_and_r2_of_a_perfect_forecast_is_one():
    """Second method: data made from a known linear law; the fit returns its coefficients."""
    rng = np.random.default_rng(0)
    X = rng.normal(size=(5000, 3)) * [1.0, 100.0, 0.01] + [0.0, 50.0, 3.0]
    W = np.array([[0.5, -0.02, 30.0], [1.0, 0.0, -10.0]])
    Y = X @ W.T + [1.5, -2.0]
    f = broad.fit_ridge(X, Y, 1e-9)
    np.testing.assert_allclose(f["weights"], W, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(f["bias"], [1.5, -2.0], atol=1e-4)
    assert broad.r2(Y[:, 0], Y[:, 0]) == 1.0 and broad.r2(Y[:, 0], np.full(len(Y), Y[:, 0].mean())) == 0.0


@pytest.mark.parametrize("variant", ["forecast", "motion_forecast"])
def test_forecast_stage_is_the_weighted_sum_of_its_inputs(variant):
    """h = b + w . x, with x built here by plain index arithmetic from the signals fed in (each now, then
    each lagged by round(lag x rate) samples, the first value before the stream has lasted that long):
    the stage's own history (its Lags) reads the causal past, 0.2 .. 4 s for the drive's signals, in
    the order of forecast_inputs; its block form and `inputs_block` agree with its steps."""
    st = PipelineSettings.from_config(variant=variant)
    names = forecast_inputs(st.forecast)
    sets = forecast_lag_sets(st.forecast)
    assert sets[0][1][0] == pytest.approx(0.2) and sets[0][1][-1] == pytest.approx(4.0)
    assert len(sets) == (2 if variant == "motion_forecast" else 1)
    n, rate = len(names), st.sample_rate
    N = int(max(lags for _, ls in sets for lags in ls) * rate) + 1500     # past the longest lag
    rng = np.random.default_rng(4)
    w = rng.normal(size=(2, n))
    fitted = {"weights": w.tolist(), "bias": [0.5, -0.5]}
    stage = Forecast(1, sets, [0.0, 1.0], fitted, rate)
    assert stage.input_names == names and stage.inputs == tuple(s for sig, _ in sets for s in sig)
    sig = rng.normal(size=(len(stage.inputs), N))
    got = np.array([stage.step(0, *sig[:, t].tolist()) for t in range(N)])
    i = 0
    cols = []
    for signals, lags in sets:
        x = sig[i:i + len(signals)]
        i += len(signals)
        cols += list(x)
        for row in x:
            for lag in lags:
                s = int(round(lag * rate))
                cols.append(np.concatenate([np.full(min(s, N), row[0]), row[:max(N - s, 0)]]))
    X = np.array(cols)                                   # (inputs, N), forecast_inputs order
    np.testing.assert_allclose(got, (w @ X).T + [0.5, -0.5], rtol=1e-12, atol=1e-12)
    again = Forecast(1, sets, [0.0, 1.0], fitted, rate)
    assert np.array_equal(np.array(again.block(np.zeros(1, np.int64), *sig[:, None, :]))[:, 0].T, got)
    fresh = Forecast(1, sets, [0.0, 1.0], None, rate)
    np.testing.assert_array_equal(np.array(fresh.inputs_block(np.zeros(1, np.int64), *sig[:, None, :]))[:, 0], X)
    with pytest.raises(ValueError, match="retrain"):
        Forecast(1, sets, [0.0, 1.0], {"weights": [w[0].tolist()], "bias": [0.5]}, rate)
    assert "Forecast" in [type(s).__name__ for s in build_stages(st, 1)]


def _forecast_manifest(weights_scale=1.0):
    st = PipelineSettings.from_config(variant="forecast")
    n_in, n_h = len(forecast_inputs(st.forecast)), len(st.forecast["horizons"])
    fitted = {"weights": (np.ones((n_h, n_in)) * 1e-3 * weights_scale).tolist(), "bias": [1.0] * n_h}
    return {"pipeline": dataclasses.replace(st, forecaster=fitted).as_dict()}


def test_the_forecaster_travels_in_the_manifest_and_must_match_between_models():
    man = _forecast_manifest()
    st = model_file.settings_for(man)
    assert st.forecaster == man["pipeline"]["forecaster"]
    model_file.check_pipeline(man, st, "states.json")                  # the settings are compared, not the weights
    with pytest.raises(ValueError, match="another forecaster"):
        model_file.check_pipeline(_forecast_manifest(2.0), st, "trigger.json")
    bare = json.loads(json.dumps(man))
    bare["pipeline"]["forecaster"] = None
    with pytest.raises(ValueError, match="no fitted forecaster"):
        model_file.settings_for(bare)


def test_older_manifests_without_the_new_settings_still_load():
    """A key an older manifest lacks and the monitor has as None (forecast, forecaster) is no difference."""
    man = model_file.load_manifest("default")[1]
    assert "forecast" not in man["pipeline"]
    assert model_file.settings_for(man).mismatch(man["pipeline"]) == []


def test_a_split_prints_as_one_conditions_spec(capsys):
    from propvent.core import conditions
    assert broad.main(["conditions", "--splits", "test"]) == 0
    spec = capsys.readouterr().out.strip()
    assert conditions.parse(spec) == [dataclasses.replace(c, application="Other") for c in broad.draw_sea_states("test")]
    with pytest.raises(ValueError, match="whole number"):
        conditions.parse("wind=20,period=12,hs=5,no=x")


def test_the_tradeoff_curve_counts_missed_events_and_ineffective_switches():
    """training/broad.py tradeoff_curve (the one implementation behind the choice and `propvent evaluate
    --tradeoff`) on a hand-made stream: two full events, one warned 1 s ahead, one unwarned, and one
    warning in clean water (an ineffective switch)."""
    from propvent.training import broad
    t = np.arange(200) * 0.1
    y = np.ones(200, int)
    y[50:60] = 3        # full event 1 at 5.0 s
    y[150:160] = 3      # full event 2 at 15.0 s
    p = np.zeros(200)
    p[40:60] = 0.8      # warns event 1 from 4.0 s: lead 1 s
    p[100:105] = 0.4    # clean water: a false alarm at thresholds <= 0.4
    pts = {q["threshold"]: q for q in broad.tradeoff_curve(y, p, t, None, [0.3, 0.5, 0.9])}
    assert pts[0.3]["full_events"] == 2 and pts[0.3]["missed"] == 0.5 and pts[0.3]["ineffective_per_full_event"] == 0.5
    assert pts[0.5]["ineffective_per_full_event"] == 0.0 and abs(pts[0.5]["median_lead_warned_s"] - 1.0) < 1e-9
    assert pts[0.5]["warned_0_5s"] == 0.5 and pts[0.9]["missed"] == 1.0 and pts[0.9]["median_lead_warned_s"] is None


def test_the_targets_are_in_one_place():
    """Issue 19: its targets replace issue 9's in the code; configs/targets.toml holds them, the Table 1
    trigger's false-alarm budget is read from there (the same 0.1 / min), and evaluate.py keeps no table."""
    from propvent.core import config
    from propvent.training import evaluate, targets
    T = targets.load()
    assert T["calm"]["false_alarms_per_min"] == 0.1 and T["warning"]["false_alarms_per_min"] == 1.0
    assert (T["warning"]["warned_mru"], T["warning"]["warned_drive"]) == (0.70, 0.30)
    assert T["closed_loop"]["missed_max"] == 0.05 and T["forecaster"]["r2_1s_mru"] == 0.87
    assert "false_alarms_per_min" not in config.load("training.toml")["horizon"]
    assert not hasattr(evaluate, "TARGETS") and targets.calm_false_alarm_budget() == 0.1
    w = targets.warned_at_ceiling({"warned_0_5s": 0.75, "false_alarms_per_min": 0.9}, mru=True)
    assert w["met"] == "yes" and targets.warned_at_ceiling({"warned_0_5s": 0.75, "false_alarms_per_min": 1.2}, True)["met"] == "no"
