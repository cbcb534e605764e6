"""`propvent drill`, short: plant, monitor and router as real processes with credentials and access control;
floods, forged and invalid commands, SIGSTOP, kill -9 and restart of every process (issue 10 items 1-7)."""
import json

from conftest import run_propvent


def test_short_drill_meets_its_targets(tmp_path, small_model):
    out, tmp = tmp_path / "drill", tmp_path / "tmp"
    tmp.mkdir()
    r = run_propvent("drill", "--duration", "60", "--thrusters", "2", "--model", str(small_model), "--out", str(out),
                     timeout=400, env={"TMPDIR": str(tmp)})
    assert list(tmp.glob("propvent-drill-*")) == []      # its credentials and recording do not outlive it
    res = json.loads((out / "drill.json").read_text())
    print((out / "drill.md").read_text())
    assert res["crashes"] == [], res["crashes"]
    assert res["commands_applied_from_invalid_or_unauthorised"] == 0
    assert res["bad_sent"] == 10000 and res["bad_counted"] == res["bad_sent"]
    assert res["monitor_errors"] == 0 and res["lost_outside_outages"] == 0
    assert res["failsafe_ms"] and all(x < float("inf") for x in res["failsafe_ms"])     # the plant fell back
    for kind in ("monitor", "plant", "router"):
        assert res["recovery_s"][kind] and all(x < float("inf") for x in res["recovery_s"][kind]), kind
    # the drill's monitor is supervised: a killed incarnation is forked again (issue 20 item 4)
    assert res["monitor_restart_to_heartbeat_s"] and all(x < float("inf") for x in res["monitor_restart_to_heartbeat_s"])
    assert res["monitor_heartbeat_to_decision_s"] and all(x < float("inf") for x in res["monitor_heartbeat_to_decision_s"])
    # every segment but the one the killed monitor was writing verifies
    assert res["segments_verified"] >= res["segments"] - 1 >= 1
    assert "| commands applied from invalid or unauthorised input | 0 | 0 | yes |" in r.stdout
    # the insider (issue 20): an impostor monitor with valid credentials, a lying plant, a foreign-id flood
    ins = res["insider"]
    assert ins["impostor_commands_sent"] > 0 and ins["impostor_commands_applied"] == 0
    assert ins["impostor_alarms"] >= 1
    assert ins["lies_sent"] > 0 and ins["lies_suspect"] == ins["lies_sent"]
    assert ins["real_samples_rejected_by_lies"] == 0
    assert ins["flood_sent"] > 0 and ins["flood_streams_adopted"] == 0
