"""propvent.training.closed_loop, control_report, control_eval: metric definitions on hand-made series, a
short closed loop with a small real model trained here, and the CLI writing both report files."""
import json

import numpy as np
import pytest

from propvent.core import series
from propvent.training import closed_loop as cl, control_report as report

RATE = 10.0  # hand-made series: 10 samples per second, so one sample = 0.1 s

#                0  1  2  3  4  5  6  7  8  9 10 11 12 13 14 15 16 17 18 19
LEVEL = np.array([0, 0, 1, 1, 2, 2, 1, 0, 0, 1, 1, 0, 0, 1, 2, 2, 0, 1, 2, 0])
MODE = np.array([0, 0, 0, 1, 1, 1, 1, 1, 0, 0, 1, 1, 0, 0, 0, 1, 1, 0, 0, 0])
# full-ventilation events (4,6) (14,16) (18,19); ventilation episodes (2,7) (9,11) (13,16) (17,19);
# adverse episodes (3,8) with full, (10,12) without, (15,17) with full (sample 15)


def test_runs_and_episodes():  # the shared definitions in propvent.core.series, as control_eval uses them
    s, e = series.runs([0, 1, 1, 0, 1])
    assert s.tolist() == [1, 4] and e.tolist() == [3, 5]
    assert series.full_events(LEVEL) == [(4, 6), (14, 16), (18, 19)]
    assert series.adverse_episodes(MODE) == [(3, 8), (10, 12), (15, 17)]
    assert series.switch_onsets(MODE).tolist() == [3, 10, 15]
    assert series.switch_onsets(MODE, start=4).tolist() == [10, 15]
    assert series.switch_onsets([1, 1, 0]).tolist() == [0]


def test_ineffective_missed_late():
    assert series.ineffective_switches(MODE, LEVEL) == 1          # (10,12) sees no level 2
    assert series.ineffective_switches(MODE, LEVEL, start=11) == 0
    assert series.missed_events(LEVEL, MODE) == 1                  # (18,19): never adverse during it
    lam = np.zeros(len(LEVEL))
    assert series.late_events(LEVEL, lam) == 3                     # lam < 1 at every onset
    lam[4] = 1.0                                               # adverse fully active at the first onset
    assert series.late_events(LEVEL, lam) == 2
    lam[14] = 1.0 - 1e-12                                      # float noise below 1 is "fully active"
    assert series.late_events(LEVEL, lam) == 1
    assert series.late_events(LEVEL, lam, start=15) == 1           # only the event at 18 counts


def test_lead_lag_prearmed():
    ll = series.lead_lag(MODE, LEVEL, RATE)
    assert ll["lead"] == [pytest.approx(0.1)]    # switch at 3, onset at 4, same ventilation episode (2,7)
    assert ll["lag"] == [pytest.approx(0.1)]     # onset at 14 in normal mode, switch at 15 during the event
    assert ll["prearmed"] == 0
    # adverse held over two ventilation episodes: the second event is pre-armed, no lead time
    level = np.array([1, 2, 0, 0, 1, 1, 2, 0])
    mode = np.ones(8, int)
    ll = series.lead_lag(mode, level, RATE)
    assert ll["lead"] == [pytest.approx(0.1)] and ll["prearmed"] == 1
    # switch exactly at the onset: lead 0
    assert series.lead_lag([0, 0, 1, 1], [0, 1, 2, 0], RATE)["lead"] == [0.0]


def test_continuous_metrics_and_condition_metrics():
    sd, ptp = cl.power_fluctuation(np.array([1.0, 3.0]) * 1e6, 10e6)
    assert sd == pytest.approx(10.0) and ptp == pytest.approx(20.0)
    assert cl.overshoot_pct([50.0, 55.0, 49.0], 50.0) == pytest.approx(10.0)
    n = len(LEVEL)
    lam = np.clip(np.cumsum(MODE) / 3.0, 0, 1)
    m = cl.condition_metrics(MODE, lam, LEVEL, np.full(n, 2e6), np.full(n, 50.0), np.full(n, 2e5),
                             rate=RATE, P_rated=10e6, ref_rpm=50.0)
    assert (m["switches"], m["ineffective"], m["full_events"], m["missed"]) == (3, 1, 3, 1)
    assert m["median_lead_s"] == pytest.approx(0.1) and m["median_lag_s"] == pytest.approx(0.1)
    assert m["power_sd_pct"] == 0.0 and m["overshoot_pct"] == 0.0 and m["thrust_kN"] == pytest.approx(200.0)
    assert m["power_mean_pct"] == pytest.approx(20.0)


def test_torque_swing_is_the_torque_travel():
    # a triangle wave between 0.2 and 0.4 Q_rated, 1 cycle per 10 samples at 10 Hz: travel 0.4 Q_rated per s
    q = np.tile(np.r_[np.linspace(0.2, 0.4, 6), np.linspace(0.4, 0.2, 6)[1:-1]], 60) * 1e6
    sd, travel = cl.torque_swing(q, 1e6, 10.0)
    assert sd == pytest.approx(np.std(q) / 1e4)
    assert travel == pytest.approx(0.4 * 60 * (len(q) - 1) / len(q), rel=1e-9)   # per minute, n - 1 steps
    n = len(LEVEL)
    m = cl.condition_metrics(MODE, np.zeros(n), LEVEL, np.full(n, 1e6), np.full(n, 50.0), np.full(n, 1e5), rate=RATE,
                             P_rated=10e6, ref_rpm=50.0, Q_m=np.full(n, 3e5), Q_rated=1e6)
    assert m["torque_sd_pct"] == pytest.approx(0.0, abs=1e-9) and m["torque_travel_per_min"] == 0.0
    assert m["speed_sd_pct"] == 0.0
    assert m["full_share"] == pytest.approx(np.mean(np.asarray(LEVEL) == 2))


def test_aggregate_and_targets():
    base = dict(cl.condition_metrics(MODE, np.zeros(len(LEVEL)), LEVEL, np.full(20, 1e6), np.full(20, 50.0),
                                     np.full(20, 1e5), rate=RATE, P_rated=10e6, ref_rpm=50.0))
    rs = []
    for strat, ineff, missed, sd in (("never", 0, 3, 3.0), ("identify", 10, 0, 1.0), ("predict", 1, 0, 2.0)):
        r = dict(base, strategy=strat, sea="regular", seed=0, condition=3, ineffective=ineff, missed=missed,
                 power_sd_pct=sd)
        if strat == "never":
            r.update(switches=0, lead_s=[], lag_s=[])
        rs.append(r)
    summ = report.summarise(rs)
    assert summ["regular"]["all"]["identify"]["ineffective"] == 10
    t = {x["key"]: x for x in report.targets(summ["regular"])}
    assert t["ineffective"]["reached"] and t["ineffective"]["reduction"] == pytest.approx(0.9)
    assert t["missed"]["reached"]
    assert t["power_sd"]["reached"] and t["power_sd"]["reduction"] == pytest.approx(1 / 3)
    md = report.render_markdown(summ, dict(conditions="3", seeds=[0], duration=30.0, warmup=5.0, rate=1000.0, block=10,
                                       model="m.ubj", wall_s=1.0))
    assert "## regular sea" in md and "| predict |" in md and "**reached**" in md


# --- closed loop with a small real model (tests/conftest.py small_model: conditions 12 and 7) -----

@pytest.fixture(scope="module")
def closed_loop(small_model):
    from propvent.core import conditions, config
    conds = conditions.parse("12,7")
    models = cl.Models(states=str(small_model))
    out = {}
    level = None
    for s in ("never", "oracle", "predict"):
        rs = cl.run_closed_loop(s, conds, "regular", 0, 25.0, models, keep_series=True, true_level=level)
        if s == "never":
            level = np.stack([r["series"]["level"] for r in rs])
        out[s] = rs
    return out


def test_never_has_no_switches(closed_loop):
    for r in closed_loop["never"]:
        assert r["switches"] == 0 and r["ineffective"] == 0 and r["adverse_share"] == 0.0
        assert r["missed"] == r["full_events"] == r["late"]     # never: every full event is missed and late
    r3, r13 = closed_loop["never"]
    assert r3["condition"] == 12 and r3["full_events"] > 0     # category 1 in the regular sea
    assert r13["full_events"] == 0


def test_oracle_misses_nothing_and_switches_at_block_boundaries(closed_loop):
    for r in closed_loop["oracle"]:
        assert r["missed"] == 0
        on = series.switch_onsets(r["series"]["mode"])
        assert np.all(on % 10 == 0)                             # commands take effect at 10-sample block starts
    r3 = closed_loop["oracle"][0]
    assert r3["switches"] > 0 and r3["ineffective"] == 0 and r3["median_lead_s"] > 0
    # ventilation depends on the control, so the oracle acts on the look-ahead labels of its own run:
    # at its fixed point the labels it acted on are those of the levels it produced
    for r in closed_loop["oracle"]:
        assert r["oracle_converged"] and 1 <= r["oracle_passes"] <= cl.ORACLE_PASSES


def test_predict_runs_the_classifier(closed_loop):
    r3, r13 = closed_loop["predict"]
    from propvent.chain.pipeline import PipelineSettings
    ps = r3["series"]["pred_state"]
    assert set(np.unique(ps)) <= {1, 2, 3, 4}                   # classified from the first sample (issue 19)
    warm = int(PipelineSettings.from_config().warmup_seconds * 1000)
    assert np.all(r3["series"]["mode"][:warm] == 0)            # no decision before the features are valid
    assert r13["switches"] == 0                                 # category 3: nothing to switch for
    assert r3["switches"] > 0


def test_cli_writes_reports(small_model, tmp_path):
    from conftest import run_propvent
    out = tmp_path / "reports"
    argv = ["control-eval", "--conditions", "12", "--sea", "regular", "--seeds", "0", "--duration", "10",
            "--strategies", "never,predict,oracle", "--variants", "drive", "--no-figures", "--model", str(small_model), "--out", str(out), "--jobs", "1",
            "--quiet"]
    run_propvent(*argv)
    doc = json.loads((out / "control_eval.json").read_text())
    assert {r["strategy"] for r in doc["runs"]} == {"never", "predict", "oracle"}
    assert doc["summary"]["regular"]["all"]["never"]["switches"] == 0
    md = (out / "control_eval.md").read_text()
    assert "## regular sea" in md and "Targets:" in md


def test_cli_compares_adverse_modes(tmp_path):
    """--adverse-modes runs the same strategies with each adverse controller and tables them side by side."""
    from conftest import run_propvent
    from propvent.core import config
    from propvent.plant_sim.control import ADVERSE_MODES
    a0 = config.plant_params()["control"]["adverse"]
    (other,) = [a for a in ADVERSE_MODES if a != a0]
    out = tmp_path / "reports"
    run_propvent("control-eval", "--conditions", "12", "--sea", "regular", "--seeds", "0", "--duration", "8",
                 "--strategies", "never,oracle", "--no-figures", "--out", str(out), "--jobs", "1", "--quiet",
                 "--adverse-modes", "power,antispin")
    doc = json.loads((out / "control_eval.json").read_text())
    assert {r["adverse"] for r in doc["runs"]} == {a0}                         # the configured mode's runs
    assert {(r["adverse"], r["strategy"]) for r in doc["adverse_comparison"]} == {(other, "never"), (other, "oracle")}
    md = (out / "control_eval.md").read_text()
    assert "## Adverse modes compared" in md and f"| regular | oracle | {other} |" in md
    # never switches, so it runs the same samples in both modes
    never = {r["adverse"]: r for r in doc["runs"] + doc["adverse_comparison"] if r["strategy"] == "never"}
    assert never[a0]["power_sd_pct"] == never[other]["power_sd_pct"]


def test_the_backup_decides_while_the_mru_model_warms_up():
    """chain/detector.py backed_up: per sample the MRU model's decision where it has one, else the
    drive-only model's; both warming: no decision and the backup's (fallback) mode."""
    from propvent.chain.detector import backed_up
    from propvent.core.constants import WARMING
    W = WARMING
    primary = ([W, W, W, 2, 4], ["normal", "normal", "normal", "adverse", "adverse"])
    backup = ([W, 1, 2, 2, 1], ["normal", "normal", "adverse", "adverse", "normal"])
    assert backed_up(primary, backup) == ([W, 1, 2, 2, 4], ["normal", "normal", "adverse", "adverse", "adverse"])
    assert backed_up(primary, None) == primary
    warm = ([1, 2], ["normal", "adverse"])
    assert backed_up(warm, ([W, W], ["normal", "normal"])) == warm


def test_closed_loop_runs_the_mru_model_with_its_backup():
    """Models.with_backup: an MRU feature set gets the shipped drive-only models beside it, as the live
    monitor runs them; a drive-only feature set none. The closed loop then decides from the drive-only
    model's warm-up on (4.5 s), not the MRU model's (12.5 s)."""
    from propvent.chain.pipeline import PipelineSettings
    from propvent.core import conditions
    mru = cl.Models("motion_forecast").with_backup()
    assert mru.backup is not None and not mru.backup.needs_mru and mru.needs_mru
    assert cl.Models("forecast").with_backup().backup is None
    conds = conditions.parse("12")
    [r] = cl.run_closed_loop("predict", conds, "regular", 0, 16.0, mru, keep_series=True)
    [r0] = cl.run_closed_loop("predict", conds, "regular", 0, 16.0, cl.Models("motion_forecast"), keep_series=True)
    warm_b = PipelineSettings.from_config(variant="forecast").warmup_seconds
    warm_m = mru.settings.warmup_seconds
    assert warm_b < 5.0 < 12.0 < warm_m < 16.0
    assert np.all(r["series"]["mode"][:int(warm_b * 1000)] == 0) and np.all(r0["series"]["mode"][:int(warm_m * 1000)] == 0)
