"""propvent.training.evaluate: the episode bootstrap on hand-made series, and both CLI modes end to end on a tiny
real dataset (5 conditions x 20 s, both seas) with a tiny real XGBoost model and a hand-written
tuning file in the format of reports/tuning.json."""
import json

import numpy as np
import pytest

from conftest import run_propvent
from propvent.training import evaluate as ev

CONDS = "1,7,12,24,28"  # regular categories 3, 2, 1, 2, 1: verification 1, 24, 28; training 7, 12
TINY = {"max_depth": 3, "min_child_weight": 1.0, "n_estimators": 10, "alpha": 0.0, "lambda": 1.0,
        "gamma": 0.0, "subsample": 1.0, "colsample_bytree": 1.0}


# --- bootstrap ----------------------------------------------------------------------------------

def _series(n_ep=12, seed=0):
    """Episodes of 10 rows of state 4 separated by 5 rows of state 1; alternate episodes have 6 and
    10 correct rows, so the pooled accuracy over states 2-4 is exactly 0.8."""
    y, p, g = [], [], []
    for e in range(n_ep):
        y += [1] * 5 + [4] * 10
        k = 6 if e % 2 else 10
        p += [1] * 5 + [4] * k + [1] * (10 - k)
        g += [e // 6] * 15   # two streams
    return np.array(y), np.array(p), np.array(g)


def test_episodes_split_on_state1_and_stream():
    y = np.array([1, 2, 3, 1, 4, 4, 4, 1, 1, 3])
    g = np.array([0, 0, 0, 0, 0, 1, 1, 1, 1, 1])
    assert ev.episodes(y) == [(1, 3), (4, 7), (9, 10)]
    assert ev.episodes(y, g) == [(1, 3), (4, 5), (5, 7), (9, 10)]
    assert ev.episodes(np.ones(4, int)) == []


def test_episode_bootstrap_known_mean():
    y, p, g = _series()
    r = ev.episode_bootstrap(y, p, group=g, B=1000, seed=3)
    assert r["n_episodes"] == 12 and r["n_rows"] == 120
    assert r["point"] == pytest.approx(0.8) and r["point_per_state_mean"] == pytest.approx(0.8)
    assert r["mean"] == pytest.approx(0.8, abs=0.01)
    assert r["sd"] > 0
    for lv in ("90", "95", "99"):
        lo, hi = r["ci"][lv]
        assert lo < 0.8 < hi
    assert r["ci"]["90"][0] >= r["ci"]["99"][0] and r["ci"]["90"][1] <= r["ci"]["99"][1]
    # seeded: same numbers again
    assert ev.episode_bootstrap(y, p, group=g, B=1000, seed=3)["ci"] == r["ci"]
    # no ventilation at all: nothing to resample, no crash
    e = ev.episode_bootstrap(np.ones(5, int), np.ones(5, int))
    assert e["n_episodes"] == 0 and e["mean"] is None


# --- CLI ----------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("evaldata")
    for sea in ("regular", "irregular"):
        run_propvent("dataset", "--conditions", CONDS, "--duration", "20", "--out", str(root / sea), "--sea", sea)
    from propvent.chain.pipeline import PipelineSettings
    from propvent.training import data, model
    cfg = data.training_config()
    rows, info = data.load_rows(("regular", "irregular"), cfg=cfg, data_root=str(root))
    verif = data.verification_conditions(info["categories"]["regular"], cfg)
    assert verif == [1, 24, 28]
    train = rows.take(~np.isin(rows.cond, verif))
    b = model.fit(train.X, train.y, TINY, cfg, seed=0, nthread=1)
    mpath = root / "tiny.ubj"
    settings = PipelineSettings.from_config()
    model.save_model(b, mpath, {"kind": "propvent-model", "pipeline": settings.as_dict(), "hyperparameters": TINY,
                                "hyperparameter_source": "test", "seed": 0, "verification_conditions_excluded": verif})
    runs = []
    for opt, shift in (("xgboost-default", 0.0), ("poa", 0.01), ("pso", 0.02), ("ga", 0.0), ("tpe", 0.03), ("random", 0.04)):
        for seed in (0, 1, 2):
            params = dict(TINY, max_depth=2 + seed) if opt != "xgboost-default" else TINY
            rec = {"optimizer": opt, "seed": seed, "best_params": params, "best_validation": 0.1 + shift + 0.01 * seed,
                   "verification": {"accuracy": 0.8 + 0.01 * seed - shift, "balanced_accuracy": 0.6 + shift}}
            if opt != "xgboost-default":
                rec.update(budget=3, fits=3, curve=[0.2 + shift, 0.15 + shift, 0.1 + shift + 0.01 * seed])
            runs.append(rec)
    tpath = root / "tuning.json"
    tpath.write_text(json.dumps({"seas": ["regular", "irregular"], "split": "time", "fitness": "error", "budget": 3,
                                 "seeds": [0, 1, 2], "verification_conditions": verif, "runs": runs}))
    return root, mpath, tpath


def test_report_mode_writes_everything(tiny, tmp_path):
    pytest.importorskip("matplotlib", reason="report figures need the [reports] extra")
    root, mpath, tpath = tiny
    out = tmp_path / "reports"
    r = run_propvent("evaluate", "--model", str(mpath), "--tuning", str(tpath), "--out", str(out),
                     "--data-root", str(root), "--heldout-variants", "drive", "--bootstrap", "200", "--nthread", "1",
                     timeout=300)
    assert "evaluation.md" in r.stdout
    for f in ("evaluation.md", "evaluation.json", "fig10_category1.png", "fig11_category2.png",
              "tuning_convergence.png"):
        assert (out / f).exists() and (out / f).stat().st_size > 500, f
    R = json.loads((out / "evaluation.json").read_text())
    for k in ("table3", "table4", "table5", "model_verification", "tuning", "heldout", "headline", "algorithms",
              "verification_conditions", "categories", "command"):
        assert k in R, k
    assert R["verification_conditions"] == [1, 24, 28]
    assert set(R["algorithms"]) == set(ev.ALGORITHMS)
    # best validation per optimiser over seeds, never verification: seed 0 everywhere here
    assert all(a["seed"] == 0 for a in R["algorithms"].values())
    t3 = R["table3"]["regular"]["poa"]
    assert set(t3["1"]) >= {"MAPE", "MSE", "MAE", "accuracy", "per_state_recall"} and t3["1"]["conditions"] == [28]
    assert t3["2"]["conditions"] == [24]
    t4 = R["table4"]
    assert t4["algorithm"] == "poa" and len(t4["random_split"]["confusion"]) == 4
    assert {"random_split", "time_block", "verification"} <= set(t4)
    t5 = R["table5"]["paper_algorithm"]["seas"]["regular"]["1"]
    assert t5["B"] == 200 and {"mean", "sd", "ci", "point_per_state_mean"} <= set(t5)
    comp = R["tuning"]
    assert comp["budget"] == 3 and "poa vs random" in comp["tests"] and "poa vs xgboost-default" in comp["tests"]
    assert comp["tests"]["poa vs random"]["best_validation"]["wilcoxon_p"] is not None
    HO = R["heldout"]["models"]
    assert set(HO) == {"states/drive", "horizon/drive", "states/oracle", "horizon/oracle"}
    for m in HO.values():      # every held-out sea state scored in both seas, with the episode-level scores
        assert set(m) >= {"regular", "irregular"}
        assert {"full_events", "warned_0_5s", "warned_1s", "false_alarms_per_min"} <= set(m["irregular"]["episodes"])
    assert len(HO["horizon/drive"]["thresholds_per_fold"]) == 3     # 5 conditions: 3 sea-state folds hold rows
    md = (out / "evaluation.md").read_text()
    for s in ("Table 3", "Table 4", "Table 5", "99.38", "0.964", "0.934", "Held-out sea states", "past-truth oracle",
              "propvent evaluate", "fig10_category1.png", "Wilcoxon"):
        assert s in md, s


def test_report_mode_without_tuning_or_heldout(tiny, tmp_path):
    pytest.importorskip("matplotlib", reason="report figures need the [reports] extra")
    root, mpath, _ = tiny
    out = tmp_path / "r"
    run_propvent("evaluate", "--model", str(mpath), "--tuning", str(tmp_path / "absent.json"), "--out", str(out),
                 "--data-root", str(root), "--no-heldout", "--seas", "regular", "--bootstrap", "50", "--nthread", "1")
    R = json.loads((out / "evaluation.json").read_text())
    assert list(R["algorithms"]) == ["xgboost-default"] and R["tuning"] is None and R["heldout"] is None
    assert (out / "fig10_category1.png").exists() and "Not run" in (out / "evaluation.md").read_text()


def test_sea_state_mode(tiny, tmp_path):
    _, mpath, _ = tiny
    js = tmp_path / "ss.json"
    r = run_propvent("evaluate", "--model", str(mpath), "--condition", "wind=20,period=12,hs=5.25",
                     "--sea", "irregular", "--seed", "7", "--duration", "15", "--json", str(js))
    assert "accuracy" in r.stdout
    d = json.loads(js.read_text())
    for k in ("accuracy", "per_state_recall", "confusion", "balanced_accuracy", "condition", "sea", "seed", "category"):
        assert k in d, k
    assert set(d["per_state_recall"]) == {"1", "2", "3", "4"}
    assert d["sea"] == "irregular" and d["seed"] == 7 and d["condition"]["wind"] == 20.0
    assert np.array(d["confusion"]).sum() == d["n"] > 0
    assert set(d["episodes"]) == {"full_events", "warned_0_5s", "warned_1s", "median_lead_s", "false_alarms_per_min"}


def test_table5_of_other_models(tiny, tmp_path):
    """`propvent evaluate --table5-models M`: Table 5 (the same episode bootstrap) of the named models on
    --data-root, written as table5.json / table5.md beside the paper's figures."""
    root, mpath, _ = tiny
    out = tmp_path / "t5"
    r = run_propvent("evaluate", "--table5-models", str(mpath), "--seas", "regular", "--data-root", str(root),
                     "--out", str(out), "--bootstrap", "50")
    assert "table5.md" in r.stdout
    R = json.loads((out / "table5.json").read_text())
    t = R["table5"][mpath.stem]["seas"]["regular"]
    assert R["verification_conditions"] == [1, 24, 28] and t["1"]["B"] == 50 and t["1"]["conditions"] == [28]
    md = (out / "table5.md").read_text()
    assert "0.964" in md and "0.934" in md and "--table5-models" in md


def test_tradeoff_markdown_and_figure_mark_the_operating_point(tmp_path):
    """training/tradeoff.py renders a curve of broad.tradeoff_curve points with the operating point marked."""
    from propvent.training import broad, tradeoff
    t = np.arange(400) * 0.1
    y = np.ones(400, int)
    y[50:60] = y[250:260] = 3
    p = np.where((t >= 4.0) & (t < 6.0), 0.8, 0.0) + np.where((t >= 20) & (t < 21), 0.3, 0.0)
    pts = broad.tradeoff_curve(y, p, t, None, np.round(np.arange(0.05, 1.0, 0.05), 2))
    op = {**next(q for q in pts if q["threshold"] == 0.5), "tau_s": 1.0, "rule": "test"}
    res = {"variants": {"forecast": {"label": "drive only", "rows": 400, "sea_states": 1, "operating_point": op,
                                     "curves": [{"tau_s": 1.0, "model": "test", "points": pts}]}}}
    md = tradeoff.render_markdown(res, "propvent evaluate --tradeoff")
    assert "**0.5** (operating point)" in md and "| 50 % |" in md
    if tradeoff.figure(res, tmp_path / "t.png"):
        assert (tmp_path / "t.png").stat().st_size > 1000
