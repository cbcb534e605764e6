"""`propvent bench` end to end, briefly: real processes over real Zenoh; no timing asserts (docs/sources.md)."""
import json
import subprocess
import sys

from conftest import ROOT, run_propvent


def test_bench_writes_its_tables(small_model, tmp_path):
    out = tmp_path / "bench"
    r = run_propvent("bench", "--rates", "1000", "--thrusters", "2", "--batch", "1,10", "--receive", "poll,spin",
                     "--duration", "2", "--echo-duration", "1", "--no-input-cost", "--model", str(small_model), "--out", str(out), timeout=600)
    res = json.loads((out / "bench.json").read_text())
    assert [e["receive"] for e in res["echo"]] == ["poll", "spin"]
    assert [(x["receive"], x["thrusters"], x["batch"]) for x in res["runs"]] == [
        ("poll", 2, 1), ("poll", 2, 10), ("spin", 2, 1), ("spin", 2, 10)]
    for run in res["runs"]:
        assert run["lost"] == 0 and run["missing"] == 0 and run["samples_received"] == 4000
        assert run["monitor_cpu_us_per_sample"] >= run["monitor_main_thread_cpu_us_per_sample"] > 0
        assert run["classifier_backend"] == "compiled"
        assert run["latency_back_at_plant_us"]["n"] >= 150          # every 10th sample's state came back
        assert run["arithmetic_floor_us_per_sample"] > 0 and run["monitor_cpu_over_floor"] > 0   # issue 18's ratios
        assert set(run["stage_us_per_sample"]) == {"decode", "features", "classifier", "strategy", "publish", "logging"}
    assert [t["target"] for t in res["targets"]] == ["cpu_over_floor", "p99_vs_echo", "p50_vs_echo"]
    for t in res["targets"]:                        # 40 x 10 judged on the 2 x 10 run, 1 x 1 on 2 x 1: stand-ins
        assert t["stand_in"] and isinstance(t["met"], bool) and t["value"] is not None and t["limit"] > 0
    md = (out / "bench.md").read_text()
    assert "## Ratio targets (issue 18)" in md and "against" in md and "met: " in md
    assert "monitor-added p50 vs echo" in md and "Thrusters x batch" in md and "Thrusters at 1 kHz" in md
    assert md in r.stdout
    assert "**Real time:** " in md and "load average" in md and len(res["load_average"]["end"]) == 3   # issue 21 item 3
    assert isinstance(res["not_real_time"], list)
    # the latency CDF (issue 12), drawn from the monitor's histogram of every run
    assert all(sum(run["latency_bins_us"]["counts"]) == run["samples_received"] for run in res["runs"])
    assert (out / "latency_cdf.png").stat().st_size > 10_000


def test_bench_put_times_first_and_later_puts_over_real_zenoh():
    """`python -m propvent.bench_put`, briefly: a real subscriber process receives every state put."""
    r = subprocess.run([sys.executable, "-m", "propvent.bench_put", "--keys", "3", "--rounds", "20"], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "first of a round" in r.stdout and "the others" in r.stdout
    assert "the subscriber received 60 of 60" in r.stdout
