"""Issue 11: one plant of 4 thrusters sending batches, two monitor processes splitting the fleet
through one router (each its own key expressions), commands back to the right thrusters."""
import json
import re
import signal
import subprocess
import time

from conftest import ROOT, propvent_cmd
from propvent.core import net


def test_two_monitors_split_a_fleet(small_model, endpoint):
    router = net.open_session(conf=net.router_config(endpoint, None, "propvent"))
    mons = [subprocess.Popen(propvent_cmd("monitor", "--model", str(small_model), "--strategy", "identify", "--connect",
                                          endpoint, "--names", names, "--json"),
                             cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            for names in ("pod1,pod2", "pod3,pod4")]
    try:
        sim = subprocess.run(propvent_cmd("sim", "--condition", "3", "--thrusters", "4", "--batch", "5", "--duration", "6",
                                          "--connect", endpoint, "--wait-monitor", "60"),
                             cwd=ROOT, capture_output=True, text=True, timeout=120)
        time.sleep(0.5)
        for m in mons:
            m.send_signal(signal.SIGINT)
        outs = [m.communicate(timeout=60) for m in mons]
    finally:
        for m in mons:
            if m.poll() is None:
                m.kill()
        router.close()
    assert sim.returncode == 0, sim.stderr
    stats = json.loads(sim.stdout.strip().splitlines()[-1])["sim"]
    sums = [json.loads(o.strip().splitlines()[-1])["monitor"] for o, _ in outs]
    assert [sorted(s["thrusters"]) for s in sums] == [["pod1", "pod2"], ["pod3", "pod4"]]
    for s in sums:
        assert s["counts"]["samples"] == 2 * 6000 and s["counts"]["lost"] == 0 and s["bad"] == 0
    # every thruster obeyed the monitor serving it: the first command of pod1/pod2 from one incarnation,
    # of pod3/pod4 from the other (a command decided on the last samples may arrive after the plant stopped)
    first = dict(re.findall(r"(pod\d) command (\d+)\.1:", sim.stderr))
    assert sorted(first) == ["pod1", "pod2", "pod3", "pod4"], sim.stderr[-3000:]
    assert first["pod1"] == first["pod2"] != first["pod3"] == first["pod4"]
    assert 0 < stats["commands_applied"] <= sum(s["counts"]["commands"] for s in sums)
    assert stats["commands_rejected"] == 0


def test_monitors_discover_their_thrusters_by_key_expression(small_model, endpoint):
    """`monitor --match`: each process serves the thrusters whose names match its key expression as
    their plants appear (two plants, port1-2 and stbd1-2, one router); --max-thrusters bounds what one
    process takes, and what is beyond is counted, not served (its plant falls back on its own)."""
    router = net.open_session(conf=net.router_config(endpoint, None, "propvent"))
    mons = [subprocess.Popen(propvent_cmd("monitor", "--model", str(small_model), "--strategy", "identify", "--connect",
                                          endpoint, "--match", match, "--max-thrusters", cap, "--json"),
                             cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            for match, cap in (("port$*", "8"), ("stbd$*", "1"))]
    try:
        time.sleep(3)            # the monitors are up before the plants (they also find plants already there)
        sims = [subprocess.Popen(propvent_cmd("sim", "--condition", "3", "--thruster", side, "--thrusters", "2", "--batch",
                                              "5", "--duration", "4", "--connect", endpoint, "--wait-monitor", wait),
                                 cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
                for side, wait in (("port", "60"), ("stbd", "4"))]
        souts = [s.communicate(timeout=120) for s in sims]
        time.sleep(0.5)
        for m in mons:
            m.send_signal(signal.SIGINT)
        outs = [m.communicate(timeout=60) for m in mons]
    finally:
        for p in mons + sims:
            if p.poll() is None:
                p.kill()
        router.close()
    assert all(s.returncode == 0 for s in sims), [e[-2000:] for _, e in souts]
    port, stbd = [json.loads(o.strip().splitlines()[-1])["monitor"] for o, _ in outs]
    assert sorted(port["thrusters"]) == ["port1", "port2"], outs[0][1][-3000:]
    assert port["counts"]["samples"] == 2 * 4000 and port["counts"]["lost"] == 0 and port["bad"] == 0
    assert len(stbd["thrusters"]) == 1 and list(stbd["thrusters"])[0] in ("stbd1", "stbd2")
    assert stbd["ignored_messages"]["over_capacity"] > 0
    assert "discovered" in outs[0][1]
