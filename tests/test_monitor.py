"""The live monitor: hostile input changes nothing (issue 10 items 1-4, 8), mismatched models are refused,
live equals replay, and the closed loop over real Zenoh with real processes and a real recording.

Kinds of equality (issue 17): live equals replay is computed in this process on this machine (states
exactly); the shipped model is checked against the settings by rules (tests/test_portability.py)."""
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest

from conftest import ROOT, propvent_cmd, run_propvent
from propvent.monitor.live import BAD, Monitor
from propvent.chain.pipeline import FeaturePipeline, PipelineSettings
from propvent.monitor.recording_read import recording_files, summarize_files
from propvent.plant_sim.dataset import simulate
from propvent.core import conditions, config, net, wire
from propvent.core.constants import WARMING
from propvent.chain.model_file import load_model
from propvent.training.model import predict_state

SID = 4242
RERUN = Path(sys.executable).parent / "rerun"


def motor(seq, sid=SID, x=(1.0, 2.0, -3.0, 55.0), **over):
    """A v2 motor message as a map (tests alter fields before packing)."""
    m = {"v": 2, "sid": sid, "seq": seq, "n": 1, "t_ns": 1_000_000 * seq if 0 <= seq < 2 ** 40 else 1, "period_ns": 1_000_000, "t_sim": seq / 1e3,
         "mode": "normal", "x": np.asarray(x, "<f8").tobytes()}
    m.update(over)
    return m


def feed(mon, seqs, t_ns=None, **over):
    for s in seqs:
        mon.process(wire.pack(motor(s, **over)), recv_ns=t_ns)


def test_bad_input_is_counted_and_never_commands(small_model):
    sent = []
    mon = Monitor(small_model, "identify", publish_cmd=sent.append)
    good = motor(0)
    mon.process(b"\xc1\xff garbage")                                              # not msgpack
    mon.process(msgpack.packb([1, 2, 3]))                                         # not a map
    mon.process(wire.pack({k: v for k, v in good.items() if k != "x"}))           # missing field
    mon.process(wire.pack(motor(0, x=(1.0, 2.0, 3.0, float("nan")))))             # NaN
    mon.process(wire.pack({**good, "v": 1}))                                      # wrong version
    mon.process(wire.pack({**good, "mode": "sideways"}))                          # bad mode
    mon.process(wire.pack(motor(0, x=(1.0, float("inf"), 0.0, 55.0))))           # infinite current
    mon.process(wire.pack({**good, "seq": True}))                                 # bool is not a sequence number
    mon.process(wire.pack({**good, "n": 3}))                                      # n does not match x
    mon.process(wire.pack({**good, "n": 10 ** 6}))                                # absurd batch
    mon.process(b"\xc6" + (2 * wire.MAX_PAYLOAD).to_bytes(4, "big") + bytes(2 * wire.MAX_PAYLOAD))  # oversize
    mon.process(wire.pack(motor(0, x=(1e200, 0.0, 0.0, 55.0))))                  # finite, but its square is not
    mon.process(wire.pack(motor(0, x=(0.0, 0.0, 0.0, 1.7e308))))                 # absurd speed
    c = mon.counts
    assert (c["malformed"], c["nan"], c["out_of_range"], c["samples"]) == (8, 2, 3, 0)
    mon.process(wire.pack(good))
    mon.process(wire.pack(good))                                                  # replayed
    feed(mon, [1, 2])
    assert c["replayed"] == 1 and c["samples"] == 3
    assert sent == [] and c["commands"] == 0
    assert all(np.isfinite(mon.bank.update(mon.row, [1.0, 2.0, -3.0], 55.0, "normal")))   # the filters were not poisoned


@pytest.mark.parametrize("n", [1, 3])
def test_bad_mru_fields_are_refused_alike_on_both_decode_paths(n):
    """The MRU channels of one sample (struct, plain comparisons) and of a batch (numpy) are checked by
    the same rules: the wrong length, NaN, infinity and values beyond the bounds are WireErrors of the
    same kind; a good field comes back as n rows of Python floats."""
    x = np.tile([1.0, 2.0, -3.0, 55.0], (n, 1))

    def dec(mru):
        return wire.decode_motor(wire.pack(motor(0, x=x, n=n, mru=np.asarray(mru, "<f8").tobytes())))
    good = np.tile([0.5, -0.01], (n, 1))
    got = dec(good).mru
    assert got == good.tolist() and all(type(v) is float for row in got for v in row)
    for bad, kind in (([float("nan"), 0.0], "nan"), ([0.0, float("-inf")], "nan"),
                      ([wire.MAX_ACC * 1.01, 0.0], "out_of_range"), ([0.0, -wire.MAX_RATE * 1.01], "out_of_range")):
        rows = good.copy()
        rows[-1] = bad
        with pytest.raises(wire.WireError) as e:
            dec(rows)
        assert e.value.kind == kind, (bad, e.value)
    with pytest.raises(wire.WireError, match="mru"):
        dec(good[:, :1])                                   # n * 8 bytes, not n * 16


def test_poisoned_sequence_numbers_change_nothing(small_model):
    """Item 1 and 2: 2^63, -2^62, replays and far jumps are counted, never reset anything, never change
    "lost", and the real stream goes on being accepted and answered."""
    states, sent = [], []
    mon = Monitor(small_model, "identify", publish_cmd=sent.append, publish_state=states.append, decimate_state=1)
    t = 10 ** 12
    feed(mon, range(0, 100), t_ns=t)
    lost0, streams0 = mon.counts["lost"], mon.counts["streams"]
    mon.process(wire.pack(motor(2 ** 63)), recv_ns=t)       # 64-bit overflow
    mon.process(wire.pack(motor(-2 ** 62)), recv_ns=t)      # negative
    mon.process(wire.pack(motor(2 ** 53 - 1)), recv_ns=t)            # far jump within range
    mon.process(wire.pack(motor(100 + 10 ** 7)), recv_ns=t)          # far jump
    for s in (0, 5, 50, 99):                                         # replays
        mon.process(wire.pack(motor(s)), recv_ns=t)
    mon.process(wire.pack(motor(100, sid=999)), recv_ns=t)           # a foreign stream while this one is live
    c = mon.counts
    # (2^53 - 1 with an unchanged t_ns breaks the stream's time before it is a far jump: suspect)
    assert (c["out_of_range"], c["malformed"], c["far_jump"], c["suspect"], c["replayed"], c["foreign_stream"]) == \
        (2, 0, 1, 1, 4, 1), c
    assert c["lost"] == lost0 and c["streams"] == streams0 == 1 and mon.plant_sid == SID
    n_states = len(states)
    feed(mon, range(100, 300), t_ns=t + 10 ** 8)                     # the real stream, 0.1 s later
    assert c["samples"] == 300 and len(states) == n_states + 200 and c["lost"] == 0
    # a real gap (the router was away 5 s) is accepted and counted as lost
    feed(mon, [5300], t_ns=t + 5 * 10 ** 9 + 10 ** 8)
    assert c["lost"] == 5000 and c["gaps"] == 1 and c["samples"] == 301
    # the plant restarted: a new stream id after the old one fell silent resets the filters
    mon.tick(t + 8 * 10 ** 9)
    assert mon.plant_sid is None and c["stream_ends"] == 1
    feed(mon, [0, 1, 2], t_ns=t + 9 * 10 ** 9, sid=777)
    assert mon.plant_sid == 777 and c["streams"] == 2 and c["samples"] == 304
    assert all(json.loads(json.dumps(wire.decode_monitor_state(s)))["plant_sid"] in (SID, 777) for s in states)


def test_truth_is_bounded(small_model, tmp_path, monkeypatch):
    """Item 3: a truth map without its fields is counted, not a KeyError; a resolve of 0..3,000,000
    is refused and allocates nothing; truth fills only the samples held."""
    mon = Monitor(small_model, "predict")
    feed(mon, range(50))
    mon.on_truth(wire.pack({"v": 2, "kind": "truth", "seq": 1, "state": 1}))
    mon.on_truth(wire.pack({"v": 1, "kind": "truth", "seq": 1, "state": 1, "level": 0}))
    mon.on_truth(wire.encode_truth(SID, 0, 0.0, 1_000_000, [], np.zeros((0, 9)), [(0, 3_000_000, 2)]))
    mon.on_truth(wire.encode_truth(SID, 0, 0.0, 1_000_000, [3], np.zeros((1, 9))))          # level 3
    mon.on_truth(wire.encode_truth(SID + 1, 0, 0.0, 1_000_000, [0], np.zeros((1, 9))))      # another stream
    assert mon.counts["truth_bad"] == 5 and mon.acc_n == 0
    size = mon.truth.nbytes
    mon.on_truth(wire.encode_truth(SID, 0, 0.0, 1_000_000, [0] * 40 + [1] * 10, np.zeros((50, 9)), [(40, 49, 4)]))
    assert mon.counts["truth_bad"] == 5 and mon.acc_n == 50 and mon.truth.nbytes == size
    assert mon.summary(final=True)["samples_with_truth"] == 50


def test_history_is_a_ring(small_model, tmp_path, monkeypatch):
    """Item 8: the evaluation history is fixed-size (O(1) per sample, flat memory), whatever the run length."""
    cfg = tmp_path / "cfg"
    cfg.mkdir()
    text = config.config_path("runtime.toml").read_text().replace("history_samples = 600000", "history_samples = 500")
    (cfg / "runtime.toml").write_text(text)
    monkeypatch.setenv(config.CONFIGS_ENV, str(cfg))
    mon = Monitor(small_model, "predict")
    assert mon.H == 500
    feed(mon, range(3000))
    mon.on_truth(wire.encode_truth(SID, 2000, 2.0, 1_000_000, [0] * 1000, np.zeros((1000, 9))))
    assert mon.pred.shape == (500,) and mon.acc_n == 500      # only the samples still held
    mon._flush_latency()
    assert mon.latency.n == 3000 and len(mon.latency.counts) == mon.latency.nbins


def test_ring_write_wraps():
    """A message's states go into the history ring by slices, wrapping at its end."""
    import array
    from propvent.monitor.live import ring_write
    ring = array.array("b", bytes(7))
    ring_write(ring, 5, bytes([1, 2, 3, 4]))
    assert ring.tolist() == [3, 4, 0, 0, 0, 1, 2]
    ring_write(ring, 0, b"\xff" * 7)
    assert ring.tolist() == [-1] * 7


def test_model_with_other_pipeline_settings_is_refused(small_model, tmp_path):
    bad = tmp_path / "other.ubj"
    shutil.copy(small_model, bad)
    man = json.loads(small_model.with_suffix(".json").read_text())
    man["pipeline"]["rms_window"] = 0.05
    bad.with_suffix(".json").write_text(json.dumps(man))
    with pytest.raises(ValueError, match=r"other\.json.*rms_window"):
        Monitor(bad)
    r = run_propvent("monitor", "--model", str(bad), "--duration", "1", check=False)
    assert r.returncode == 2 and "rms_window" in r.stderr and "other.json" in r.stderr
    r = run_propvent("monitor", "--model", str(tmp_path / "missing.ubj"), "--duration", "1", check=False)
    assert r.returncode == 2 and "missing.ubj" in r.stderr and "propvent train" in r.stderr


def assert_replay_after_warmup(got, replay, settings, rate=1000.0):
    """The monitor's states are the replay's, except the warm-up at the stream's start: no decision
    (WARMING) for PipelineSettings.warmup_seconds (to a sample at the boundary: times are floats), or
    the whole stream where it is shorter than the warm-up."""
    warm = np.flatnonzero(got == WARMING)
    n = min(settings.warmup_seconds * rate, len(got))
    assert len(warm) and np.array_equal(warm, np.arange(len(warm))) and abs(len(warm) - n) <= 1, (len(warm), n)
    assert np.array_equal(got[len(warm):], replay[len(warm):])


def test_live_gives_the_same_states_as_replay(small_model):
    r = simulate(config.plant_params(), conditions.parse("12"), 10.0, seed=4)[0]
    booster, _, _ = load_model(small_model)
    i_abc = np.column_stack([r["i_a"], r["i_b"], r["i_c"]])
    replay = predict_state(booster, FeaturePipeline().replay(i_abc, r["speed_rpm"], r["mode"]))
    mon = Monitor(small_model, "predict")
    x = np.column_stack([i_abc, r["speed_rpm"]])
    for k in range(len(replay)):
        mon.process(wire.encode_motor(SID, k, k * 1_000_000, 1_000_000, float(r["t_sim"][k]), r["mode"][k], x[k:k + 1]))
    assert_replay_after_warmup(mon.predicted_states(0, len(replay) - 1), replay, mon.settings)
    assert len(set(replay[2000:])) > 1
    # a batch of 10 per message gives the same states as one per message
    mon2 = Monitor(small_model, "predict")
    for k in range(0, len(replay), 10):
        if len(set(r["mode"][k:k + 10])) == 1:
            mon2.process(wire.encode_motor(SID, k, k * 1_000_000, 1_000_000, float(r["t_sim"][k]), r["mode"][k], x[k:k + 10]))
        else:
            for j in range(k, k + 10):
                mon2.process(wire.encode_motor(SID, j, j * 1_000_000, 1_000_000, float(r["t_sim"][j]), r["mode"][j], x[j:j + 1]))
    assert_replay_after_warmup(mon2.predicted_states(0, len(replay) - 1), replay, mon2.settings)


def _wait(proc, timeout):
    try:
        return proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.communicate()


@pytest.mark.parametrize("receive", ["block", "poll", "spin"])
def test_closed_loop_over_zenoh_with_recording(small_model, endpoint, tmp_path, receive):
    rrd = tmp_path / "run.rrd"
    mon = subprocess.Popen(propvent_cmd("monitor", "--model", str(small_model), "--strategy", "identify", "--listen",
                                        endpoint, "--rerun", str(rrd), "--receive", receive, "--json"),
                           cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    sim = subprocess.Popen(propvent_cmd("sim", "--condition", "12", "--duration", "8", "--connect", endpoint,
                                        "--wait-monitor", "30", "--batch", "2" if receive == "spin" else "1"),
                           cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # a third Zenoh client on the same endpoint: watches the monitor's state and injects garbage
    session = None
    for _ in range(100):
        try:
            session = net.open_session(connect=endpoint)
            break
        except Exception:
            time.sleep(0.1)
    states, motor_rows = [], []
    sub_s = session.declare_subscriber(wire.key("propvent", "fantasy", "pod1", "state"))
    sub_m = session.declare_subscriber(wire.key("propvent", "fantasy", "pod1", "motor"))
    pub = session.declare_publisher(wire.key("propvent", "fantasy", "pod1", "motor"))
    injected = False
    deadline = time.monotonic() + 60
    while sim.poll() is None and time.monotonic() < deadline:
        got = False
        s = sub_s.try_recv()
        if s is not None:
            states.append(wire.decode_monitor_state(s.payload.to_bytes()))
            got = True
        s = sub_m.try_recv()
        if s is not None:
            try:
                m = wire.decode_motor(s.payload.to_bytes())
                motor_rows += [(m.seq + j, m.mode, *r) for j, r in enumerate(m.rows)]
            except wire.WireError:
                pass  # the garbage this test injects comes back to its own subscriber
            got = True
        if motor_rows and not injected:
            pub.put(b"not a sample")
            pub.put(wire.pack({"v": 2, "seq": "x"}))
            injected = True
        if not got:
            time.sleep(0.0005)
    sim_out, sim_err = _wait(sim, 30)
    time.sleep(0.5)
    mon.send_signal(signal.SIGINT)      # a service: it stops on a signal, not when the plant goes
    mon_out, mon_err = _wait(mon, 60)
    for s in (sub_s, sub_m, pub):
        s.undeclare()
    session.close()
    assert sim.returncode == 0, sim_err
    assert mon.returncode == 0, mon_err
    assert "status:" in mon_err      # the status line
    sim_stats = json.loads(sim_out.strip().splitlines()[-1])["sim"]
    summary = json.loads(mon_out.strip().splitlines()[-1])["monitor"]
    assert summary["counts"]["malformed"] == 2 and summary["counts"]["lost"] == 0 and summary["bad"] == 2
    assert summary["counts"]["samples"] == 8000
    # the monitor's commands arrived and changed the plant's mode
    assert summary["switches"] >= 1 and sim_stats["commands_applied"] == summary["counts"]["commands"]
    assert sim_stats["mode_changes"] >= 1 and sim_stats["commands_rejected"] == 0
    assert sim_stats["failsafes"] == 0, [ln for ln in sim_err.splitlines() if "FAIL" in ln or "alive" in ln]
    assert summary["accuracy_vs_truth"] is not None
    assert summary["receive"] == receive and summary["classifier_backend"] == "compiled"
    # live equals replay on the stream the plant actually published (closed loop included)
    motor_rows.sort()
    booster, _, _ = load_model(small_model)
    a = np.array([r[2:] for r in motor_rows])
    feats = FeaturePipeline().replay(a[:, :3], a[:, 3], np.array([r[1] for r in motor_rows]))
    replay = dict(zip((r[0] for r in motor_rows), predict_state(booster, feats)))
    warm = PipelineSettings.from_config().warmup_seconds * 1000     # the states of the warm-up say so (WARMING)
    assert len(states) > 100 and all(st["state"] == (WARMING if st["seq"] < warm - 1 else replay[st["seq"]])
                                     for st in states if st["seq"] in replay and abs(st["seq"] - warm) > 1)
    # the recording (segments) holds the expected entities and passes rerun's own check
    files = recording_files(rrd)
    assert files and summary["recording"] == str(tmp_path / "run")
    info = summarize_files(files)
    root = "/fantasy/pod1/"     # <vessel>/<thruster>/ (docs/recordings.md)
    for e in ("signals/i_a", "signals/speed_rpm", "features/i_rms", "features/domega", "state/predicted",
              "state/p/2", "state/truth", "truth/level", "truth/beta_T", "commands/mode", "latency/end_to_end_us",
              "lanes/predicted", "lanes/truth", "lanes/mode", "events"):
        assert root + e in info["entities"], (e, list(info["entities"]))
    assert info["timelines"] == ["seq", "sim_time", "wall_time"]
    assert info["entities"][root + "state/p/2"]["names"] == ["p(partial->full)"]    # named series, read back
    assert info["properties"]["model"]["variant"] and info["properties"]["software"]["rerun_sdk"]
    assert info["properties"]["summary"]["samples"] == 8000
    texts = [ev["text"] for ev in info["events"]]
    assert any(t.startswith("switch 1 to adverse") for t in texts) and any(t.startswith("summary:") for t in texts)
    assert all(ev["wall_time"] is not None for ev in info["events"])
    for f in files:
        assert subprocess.run([str(RERUN), "rrd", "verify", str(f)], capture_output=True).returncode == 0


def test_text_summary_and_status_line(small_model, endpoint, tmp_path):
    """The monitor prints a human summary at the end; --json FILE also writes it as JSON (every --json is a path)."""
    js = tmp_path / "out" / "monitor.json"
    r = run_propvent("monitor", "--model", str(small_model), "--listen", endpoint, "--duration", "1.5", "--json", str(js))
    assert "propvent monitor summary" in r.stdout and not r.stdout.lstrip().startswith("{")
    assert json.loads(js.read_text())["monitor"]["counts"]["samples"] == 0


def test_monitor_runs_the_shipped_model_by_default(endpoint):
    """Without --model the monitor serves the shipped model (and discovers thrusters with --match)."""
    r = run_propvent("monitor", "--listen", endpoint, "--match", "*", "--duration", "1", "--json", timeout=300)
    s = json.loads(r.stdout.strip().splitlines()[-1])["monitor"]
    assert s["thrusters"] == {} and s["counts"]["samples"] == 0
    assert "broad.ubj" in r.stderr and "thrusters discovered" in r.stderr and "strategy horizon" in r.stderr


def test_the_model_follows_the_stream_and_an_mru_dropout(endpoint, tmp_path):
    """Issue 19 item 5, real processes over Zenoh: without --model a stream carrying the MRU channel gets
    the MRU model, with the drive-only model beside it deciding until the MRU model is warm, and one
    without it the drive-only model; they say which. When the MRU drops out mid-stream the monitor says
    so (log, recording event) and goes on with the drive-only model, which ran beside it: no new
    warm-up; when it comes back the MRU model starts afresh and the drive-only model decides meanwhile."""
    rrd = tmp_path / "run"
    mon = subprocess.Popen(propvent_cmd("monitor", "--names", "pod1,pod2", "--listen", endpoint, "--rerun", str(rrd),
                                        "--json"), cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    common = ("--condition", "12", "--duration", "10", "--connect", endpoint, "--wait-monitor", "60", "--batch", "10")
    sims = [subprocess.Popen(propvent_cmd("sim", *common, "--thruster", "pod1", "--mru-dropout-at", "3",
                                          "--mru-back-at", "5"), cwd=ROOT,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True),
            subprocess.Popen(propvent_cmd("sim", *common, "--thruster", "pod2", "--no-mru"), cwd=ROOT,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)]
    for sim in sims:
        _, err = _wait(sim, 120)
        assert sim.returncode == 0, err
    time.sleep(0.5)
    mon.send_signal(signal.SIGINT)
    out, err = _wait(mon, 60)
    assert mon.returncode == 0, err
    s = json.loads(out.strip().splitlines()[-1])["monitor"]["thrusters"]
    assert "pod1: stream" in err and "carries the MRU channel: model models/broad-motion.ubj" in err
    assert "pod2: stream" in err and "has no MRU channel: drive only, model models/broad.ubj" in err
    assert "broad-motion (MRU)" in err or "broad (drive only)" in err          # the status line names them
    p1, p2 = s["pod1"], s["pod2"]
    assert p2["model_chain"] == "drive" and p2["model"].endswith("broad.ubj") and p2["counts"]["mru_dropouts"] == 0
    assert p1["model_chain"] == "mru" and p1["counts"]["mru_dropouts"] == 1 and p1["counts"]["mru_returns"] == 1
    assert p1["counts"]["missing_input"] == 0 and p1["counts"]["samples"] == p2["counts"]["samples"] == 10000
    assert "pod1: MRU channel lost at seq 3000" in err and "pod1: MRU channel back at seq 5000" in err
    assert "on the drive-only model while the MRU model warms up" in err
    # no decision only in the drive model's warm-up, on both: pod1's drive-only model decided from then
    # on (the MRU model's 12.5 s never passed), through the dropout and after the MRU came back
    warm = PipelineSettings.from_config(variant="forecast").warmup_seconds
    assert abs(p1["state_share"]["5"] - warm / 10) < 0.002, p1["state_share"]
    assert abs(p2["state_share"]["5"] - warm / 10) < 0.002, p2["state_share"]
    info = summarize_files(recording_files(rrd))
    for pod in ("pod1", "pod2"):        # the forecaster's h/R beside the simulator's (issue 19 item 3)
        for e in ("submergence/true", "submergence/hR_fc0", "submergence/hR_fc1"):
            assert f"/{pod}/{e}" in info["entities"] or f"/fantasy/{pod}/{e}" in info["entities"], (e, list(info["entities"]))
    texts = [ev["text"] for ev in info["events"]]
    assert any(t.startswith("MRU channel lost at seq 3000") and "drive-only model models/broad.ubj" in t for t in texts)
    assert "broad-motion.ubj when it carries the MRU channel" in info["properties"]["model"]["chosen"]


def test_motion_model_uses_and_needs_the_mru_channel(tmp_path):
    """Issue 9: a model of the motion feature set records its input; the monitor builds that pipeline,
    gives the same states live (singles and batches) as the replay, and refuses a stream without the
    MRU channel (counted, nothing accepted, no command)."""
    from propvent.chain.pipeline import PipelineSettings
    from propvent.training import model as tmodel
    st = PipelineSettings.from_config(variant="motion")
    r = simulate(config.plant_params(), conditions.parse("12"), 12.0, seed=4)[0]
    i_abc = np.column_stack([r["i_a"], r["i_b"], r["i_c"]])
    acc, rate = np.asarray(r["acc_z_stern"], float), np.asarray(r["pitch_rate"], float)
    F = FeaturePipeline(st).replay(i_abc, r["speed_rpm"], r["mode"], np.column_stack([acc, rate]))
    keep = np.arange(0, len(F), 20)
    b = tmodel.fit(F[keep], r["state"][keep], {"max_depth": 3, "n_estimators": 10}, tmodel_cfg(), weights="balanced")
    path = tmodel.save_model(b, tmp_path / "motion.ubj", {"kind": "propvent-model", "model_kind": "states",
                                                          "pipeline": st.as_dict(), "inputs": list(st.inputs)})
    replay = predict_state(b, F)
    mon = Monitor(path, "never")    # no decisions: the states are the classifier's from the first sample (live = replay)
    assert mon.settings.variant == "motion" and mon.needs_mru
    x, mru = np.column_stack([i_abc, r["speed_rpm"]]), np.column_stack([acc, rate])
    k = 0
    while k < len(replay):
        n = 1 if (k // 10) % 2 else 10      # singles and batches of 10 in turn
        if len(set(r["mode"][k:k + n])) > 1:
            n = 1
        mon.process(wire.encode_motor(SID, k, k * 1_000_000, 1_000_000, float(r["t_sim"][k]), r["mode"][k], x[k:k + n], mru[k:k + n]))
        k += n
    assert np.array_equal(mon.predicted_states(0, len(replay) - 1), replay)
    before = dict(mon.counts)
    mon.process(wire.encode_motor(SID, k, k * 1_000_000, 1_000_000, 99.0, "normal", x[:1]))      # no MRU field
    assert mon.counts["missing_input"] == before["missing_input"] + 1
    assert mon.counts["samples"] == before["samples"] and mon.counts["commands"] == before["commands"]


def tmodel_cfg():
    from propvent.training import data
    return data.training_config()


def test_thrusters_gathered_into_one_block_decide_as_each_alone(small_model):
    """Issue 11: the monitor process runs the messages of all its thrusters that arrived together as
    one block of one shared bank (`handle_items`). That gives the same states, commands and counts as
    each thruster's own monitor taking its messages one by one: random batch lengths, mode changes,
    a thruster's two messages in one wake-up, a stream that ends and a new one."""
    from propvent.monitor.live import handle_items
    from propvent.chain.pipeline import PipelineBank, PipelineSettings
    runs = simulate(config.plant_params(), conditions.parse("12,7,28"), 6.0, seed=4)
    K = len(runs)
    rng = np.random.default_rng(3)
    msgs = []                        # per thruster: [(sid, payload)] in order
    for k, r in enumerate(runs):
        x = np.column_stack([r["i_a"], r["i_b"], r["i_c"], r["speed_rpm"]])
        mode, out, a = np.asarray(r["mode"]), [], 0
        while a < len(x):
            b = min(len(x), a + int(rng.integers(1, 13)))
            if (mode[a:b] != mode[a]).any():                 # one mode per message: cut at a change
                b = a + int(np.flatnonzero(mode[a:b] != mode[a])[0])
            sid = SID + (k == 1 and a >= 3000)             # thruster 1: a new stream from sample 3000
            out.append((sid, wire.encode_motor(sid, a, a * 1_000_000, 1_000_000, float(r["t_sim"][a]), mode[a], x[a:b]),
                        mode[a]))
            a = b
        msgs.append(out)
    assert any(len(set(np.asarray(r["mode"]))) == 2 for r in runs)

    def monitors(shared):
        sent = [[] for _ in range(K)]
        bank = PipelineBank(PipelineSettings.from_config(), K) if shared else None
        mons = []
        for k in range(K):
            mons.append(Monitor(small_model, "predict", publish_cmd=sent[k].append, name=f"pod{k}", bank=bank,
                                row=k if shared else 0, classifier=mons[0].classifier if mons else None))
            mons[-1].resend_ns = 1 << 62   # a re-sent command depends on the wall clock, not on the samples: off
        return mons, sent

    alone, sent_alone = monitors(False)
    shared, sent_shared = monitors(True)
    pos = [0] * K
    failures = []
    while any(p < len(m) for p, m in zip(pos, msgs)):
        items = []
        for k in rng.permutation(K).tolist():               # each wake-up: 0-3 messages of every thruster
            for _ in range(int(rng.integers(0, 4))):
                if pos[k] < len(msgs[k]):
                    sid, payload, drive_mode = msgs[k][pos[k]]
                    for m in (alone[k], shared[k]):
                        m.guard.command(drive_mode, m.newest_ns)   # the batch plant switches itself: as if told
                        if sid != SID and msgs[k][pos[k] - 1][0] == SID:      # the old stream ended:
                            m.end_stream("test")
                            m.guard.recv_ns -= 2 * 10 ** 9                    # silent for 2 s, and the
                            m.guard.plant_token(True, time.monotonic_ns(), sid)   # drive's token shows it
                    items.append((0, k, payload))
                    pos[k] += 1
        for _, k, payload in items:
            alone[k].process(payload)
        handle_items(shared, items, lambda ks, e: failures.append((ks, e)))
    assert not failures
    for k in range(K):
        a, s = alone[k], shared[k]
        assert a.counts == s.counts and a.counts["samples"] == len(runs[k]["t_sim"])
        assert np.array_equal(a.predicted_states(0, a.newest), s.predicted_states(0, s.newest))
        assert a.switches == s.switches and len(sent_alone[k]) == len(sent_shared[k])
    assert sum(m.switches for m in alone) > 0 and shared[1].counts["streams"] == 2


def test_a_plant_fail_safe_is_an_event_in_the_recording(small_model, tmp_path):
    """The plant obeys, then falls back to normal while the monitor still wants adverse (what a lost
    heartbeat does): the recording holds a 'plant fail-safe' event (issue 21 item 3)."""
    from propvent.monitor.recording import Recorder
    r = simulate(config.plant_params(), conditions.parse("12"), 10.0, seed=4)[0]
    x = np.column_stack([r["i_a"], r["i_b"], r["i_c"], r["speed_rpm"]])
    mon = Monitor(small_model, "predict", publish_cmd=lambda b: None)
    rec = Recorder(tmp_path / "fs.rrd")
    mon.attach_recorder(rec)
    plant_mode, adverse_for, failed_at = "normal", 0, None
    for k in range(len(x)):
        mon.process(wire.encode_motor(SID, k, k * 1_000_000, 1_000_000, float(r["t_sim"][k]), plant_mode, x[k:k + 1]))
        adverse_for = adverse_for + 1 if mon.mode == "adverse" else 0
        if failed_at is None:
            plant_mode = mon.mode                       # the plant obeys ...
            if adverse_for >= 20:
                plant_mode, failed_at = "normal", k     # ... until its watchdog fires
    mon.flush_log()
    rec.close()
    assert failed_at is not None
    events = [e["text"] for e in summarize_files(recording_files(tmp_path / "fs.rrd"))["events"]]
    assert any(t.startswith("plant fail-safe: the plant's samples show normal mode") for t in events), events


def _real(seq, **over):
    return wire.pack(motor(seq, **over))


def test_a_lie_costs_the_liar_not_the_stream(small_model):
    """Issue 20 item 2: a jump inside jump_slack, far-future t_ns / t_sim, another period, a mode the drive
    was never told: each is one suspect message; the real stream after it is accepted in full, nothing
    is lost and the latency never sees the lie."""
    sent = []
    mon = Monitor(small_model, "identify", publish_cmd=sent.append)
    t0 = 10 ** 12
    n_lies = 0
    for s in range(3000):
        now = t0 + s * 1_000_000 + 200_000                           # 0.2 ms latency
        mon.process(_real(s), recv_ns=now)
        if s % 300 == 150:                                           # a lie 0.1 ms after a real sample
            d = 1990 if s < 1500 else 20
            lies = [motor(s + d, t_ns=1_000_000 * (s + d), t_sim=(s + d) / 1e3),   # consistent jump, inside the slack
                    motor(s + 1, t_ns=2 ** 63 - 1), motor(s + 1, t_sim=1e300),
                    motor(s + 1, period_ns=10 ** 10), motor(s + 1, mode="adverse")]
            mon.guard.cmd_ns.clear()         # the monitor has told the drive nothing lately: adverse is a lie
            for lie in lies:
                mon.process(wire.pack(lie), recv_ns=now + 100_000)
                n_lies += 1
    c = mon.counts
    assert c["suspect"] == n_lies and c["samples"] == 3000, c
    assert c["lost"] == 0 and c["replayed"] == 0 and c["gaps"] == 0 and c["contested"] == 0
    mon._flush_latency()
    assert mon.latency.n == 3000       # the latency is of the real samples only
    # a real loss (the router was away 2 s) is still a gap, explained by the silence
    mon.process(_real(5000), recv_ns=t0 + 5000 * 1_000_000)
    assert c["lost"] == 2000 and c["samples"] == 3001


def test_a_second_history_on_one_stream_is_contested(small_model):
    """Two consistent histories on one stream id (a replay of the stream beside it): reported, and the
    monitor stops commanding that thruster (its heartbeat too: live.run) until it is over."""
    sent = []
    mon = Monitor(small_model, "identify", publish_cmd=sent.append)
    t0 = 10 ** 12
    for s in range(1000):
        now = t0 + s * 1_000_000
        mon.process(_real(s), recv_ns=now)
        if s >= 500:
            mon.process(_real(s - 400), recv_ns=now + 1)             # the same stream, 400 samples behind
    assert mon.counts["contested"] == 1 and mon.guard.contested(t0 + 1000 * 1_000_000)
    assert mon.counts["samples"] == 1000 and mon.counts["replayed"] == 500
    n = len(sent)
    mon._command("adverse", 2, 999, 0.999, switch=True)
    assert len(sent) == n                                            # no command while contested
    for s in range(1000, 3000):                                      # the second history stopped
        mon.process(_real(s), recv_ns=t0 + s * 1_000_000)
    assert not mon.guard.contested(t0 + 3000 * 1_000_000)
    mon._command("adverse", 2, 2999, 2.999, switch=True)
    assert len(sent) == n + 1


def test_a_new_stream_needs_silence_and_a_restart_of_the_drives_token(small_model):
    """Issue 20 item 3: a foreign stream id is not adopted while the stream is live, nor after it fell
    silent unless the drive's liveliness token showed a restart."""
    mon = Monitor(small_model, "predict")
    t0 = 10 ** 12
    mon.guard.plant_token(True, t0 - 1, SID)                         # the drive declares a token
    for s in range(100):
        mon.process(_real(s), recv_ns=t0 + s * 1_000_000)
    later = t0 + 3 * 10 ** 9                                         # silent 3 s (a starved loop, say)
    mon.process(_real(0, sid=777), recv_ns=later)
    assert mon.plant_sid == SID and mon.counts["foreign_stream"] == 1
    mon.guard.plant_token(False, later + 1, SID)                     # the drive went ...
    mon.process(_real(0, sid=777), recv_ns=later + 2)
    assert mon.plant_sid == SID and mon.counts["foreign_stream"] == 2     # ... but 777 has no token
    mon.guard.plant_token(True, later + 2, 777)                      # ... and came again as 777
    mon.process(_real(0, sid=777), recv_ns=later + 3)
    assert mon.plant_sid == 777 and mon.counts["streams"] == 2


def test_flood_budget_serves_the_live_stream():
    from propvent.monitor.stream_guard import FloodBudget, peek_sid
    x = np.zeros((1, 4))
    for sid in (1, 127, 128, 255, 256, 65535, 65536, 2 ** 32, wire.MAX_ID):
        assert peek_sid(wire.encode_motor(sid, 5, 0, 1, 0.0, "normal", x)) == sid
        assert peek_sid(wire.encode_motor(sid, 5, 0, 1, 0.0, "normal", x, np.zeros((1, 2)))) == sid
    assert peek_sid(b"garbage") is None and peek_sid(b"") is None
    b = FloodBudget({"flood_budget": 100.0, "flood_burst": 10.0})
    key = "propvent/fantasy/pod1/motor"
    b.live[key] = 42
    real, fake = wire.encode_motor(42, 1, 0, 1, 0.0, "normal", x), wire.encode_motor(43, 1, 0, 1, 0.0, "normal", x)
    t = 10 ** 12
    admitted = sum(b.admit(key, fake, t + i) for i in range(10_000))
    assert admitted == 10 and b.dropped_of(key) == 9_990
    assert all(b.admit(key, real, t + i) for i in range(10_000))     # the live stream is never budgeted
    assert b.admit(key, fake, t + 10 ** 9)                           # refilled: 100 per second


def test_a_monitor_that_accepts_nothing_is_blind(small_model):
    """Messages keep coming but none is accepted for stream_silence (every one a lie, say): the monitor is
    'blind' and stops that thruster's heartbeat (live.run), so the drive falls back instead of holding
    its last mode; once a real sample is accepted again it is not."""
    mon = Monitor(small_model, "predict")
    t0 = 10 ** 12
    for s in range(100):
        mon.process(_real(s), recv_ns=t0 + s * 1_000_000)
    for j in range(1, 30):                                   # 1.5 s of lies only
        mon.process(_real(100, t_ns=1), recv_ns=t0 + 99_000_000 + j * 50_000_000)
    now = t0 + 99_000_000 + 29 * 50_000_000
    assert mon.guard.blind(now) and not mon.guard.blind(now + 2 * 10 ** 9)
    mon.process(_real(1549), recv_ns=now + 1)                 # the real stream, its gap explained by the silence
    assert not mon.guard.blind(now + 2) and mon.counts["lost"] == 1449


def test_a_stream_at_another_rate_than_the_models_is_refused(small_model):
    """Issue 18: a stream's period is fixed at its start and checked against the rate the model's filters
    were designed for (500 Hz samples are not fed to 1 kHz filters): counted, nothing accepted."""
    mon = Monitor(small_model, "predict")
    x = np.array([[812.5, -402.25, -410.0, 61.5]])
    for k in range(5):
        mon.process(wire.encode_motor(SID, k, k * 2_000_000, 2_000_000, k * 0.002, "normal", x))
    assert mon.counts["wrong_rate"] == 5 and mon.counts["samples"] == 0 and mon.plant_sid is None
    mon.process(wire.encode_motor(SID + 1, 0, 0, 1_000_000, 0.0, "normal", x))
    assert mon.counts["samples"] == 1


def test_a_hung_zenoh_teardown_ends_the_monitor_after_its_results(tmp_path):
    """The monitor's Zenoh teardown (undeclares, session close) has hung now and then on the loaded VM;
    run's results are written before it, and live.close_bounded ends the process (status 0) with every
    thread's stack logged once the teardown outlives its timeout. A real session; an entity whose undeclare
    never returns stands in for the hang, in a child process (the guard ends its process)."""
    code = ("import time, logging\n"
            "from core import net\n"
            "from propvent.monitor.live import close_bounded\n"
            "logging.basicConfig()\n"
            "class Stuck:\n"
            "    def undeclare(self):\n"
            "        time.sleep(60)\n"
            "s = net.open_session()\n"
            "close_bounded([Stuck()], s, 1.0)\n"
            "print('not reached')\n")
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "not reached" not in r.stdout, (r.returncode, r.stderr[-2000:])
    assert time.monotonic() - t0 < 30
    assert "Zenoh teardown still running" in r.stderr and "undeclare" in r.stderr, r.stderr[-2000:]


def test_poll_inbox_serves_the_live_stream_through_a_flood():
    """receive = "poll" (issue 20 item 3 on the loaded host): Zenoh's own ring queues, no Python callback
    per message; a flood of a foreign stream id on the real key costs the loop a peek each and is
    budgeted, the live stream's messages all come through in order, truth messages too."""
    from propvent.core import net
    from propvent.monitor.inbox import ChannelInbox
    from propvent.monitor.stream_guard import FloodBudget, peek_sid as peek
    key, tkey = "propvent/fantasy/pod1/motor", "propvent/fantasy/pod1/truth"
    x = np.zeros((10, 4))
    session = net.open_session()
    try:
        flood = FloodBudget({"flood_budget": 100.0, "flood_burst": 10.0})
        flood.live[key] = 42
        inbox = ChannelInbox(session, [(key, 0), (tkey, 1)], capacity=8192, wait=0.001, admit=flood.admit)
        pub, tpub = session.declare_publisher(key), session.declare_publisher(tkey)
        for i in range(50):
            for j in range(40):
                pub.put(wire.encode_motor(43, i * 40 + j, 0, 1_000_000, 0.0, "normal", x))
            pub.put(wire.encode_motor(42, i * 10, 0, 1_000_000, 0.0, "normal", x))
        tpub.put(b"truth")
        got, deadline, quiet = [], time.monotonic() + 10.0, 0
        while time.monotonic() < deadline and quiet < 100:     # until 0.1 s without a message
            item = inbox.get()
            quiet = 0 if item is not None else quiet + 1
            if item is not None:
                got.append(item)
        real = [wire.decode_motor(b).seq for kind, _, b in got if kind == 0 and peek(b) == 42]
        assert real == [i * 10 for i in range(50)]
        assert [b for kind, _, b in got if kind == 1] == [b"truth"]
        fake = sum(1 for kind, _, b in got if kind == 0 and peek(b) == 43)
        assert 10 <= fake <= 20 and flood.dropped_of(key) == 2000 - fake
        for s in inbox.subscribers:
            s.undeclare()
    finally:
        session.close()


def test_a_plausible_lie_displaces_only_its_own_samples(small_model):
    """A lie that agrees with the whole history (the next seq, the right times, a mode the monitor just
    commanded) cannot be told from the drive; arriving before the real message it takes its seq. The real
    message keeps the rest of its samples (`overlap`, Motor.tail): no gap, nothing lost, no re-warm of
    the features (which a gap would cause: a liar could keep the monitor warming up, blind, for ever)."""
    mon = Monitor(small_model, "identify", publish_cmd=[].append)
    x = np.tile([812.5, -402.25, -410.0, 61.5], (10, 1))
    t0 = 10 ** 12
    for k in range(300):                                   # 3 s of 10-sample messages
        mon.process(wire.encode_motor(SID, 10 * k, 10_000_000 * k, 1_000_000, k / 100, "normal", x),
                    recv_ns=t0 + 10_000_000 * k + 9_000_000)
    assert not mon.det.warming
    s = 3000                                               # the lie at the next seq, just before the real one
    mon.process(wire.pack(motor(s, t_ns=1_000_000 * s, t_sim=s / 1e3)), recv_ns=t0 + 2_999_500_000)
    for k in range(300, 400):
        mon.process(wire.encode_motor(SID, 10 * k, 10_000_000 * k, 1_000_000, k / 100, "normal", x),
                    recv_ns=t0 + 10_000_000 * k + 9_000_000)
    c = mon.counts
    assert c["overlapped"] == 1 and c["lost"] == 0 and c["gaps"] == 0 and c["replayed"] == 0, c
    assert c["samples"] == 4000 and not mon.det.warming and mon.newest == 3999
