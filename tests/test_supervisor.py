"""Issue 20 item 4: `monitor --supervise` restarts a killed monitor incarnation from its prepared
supervisor (no cold start), and the incarnation dies with its supervisor. Real processes, a real
router on loopback, real heartbeats; no timing asserts beyond generous bounds (the times are the
drill's figures, docs/results.md)."""
import json
import os
import signal
import subprocess
import time
from pathlib import Path

from conftest import ROOT, propvent_cmd
from propvent.core import net, wire


def _children(pid):
    try:
        return [int(x) for x in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []


def _wait(cond, timeout):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = cond()
        if v:
            return v
        time.sleep(0.01)
    return None


def test_a_killed_incarnation_is_forked_again_and_dies_with_its_supervisor(small_model, endpoint):
    router = net.open_session(conf=net.router_config(endpoint, None, "propvent"))
    client = net.open_session(connect=endpoint)
    beats: dict = {}                       # monitor incarnation -> first heartbeat's arrival
    sub = client.declare_subscriber(wire.key("propvent", "fantasy", "pod1", "heartbeat"),
                                    lambda s: beats.setdefault(wire.decode_heartbeat(s.payload.to_bytes())["sid"],
                                                               time.monotonic()))
    mon = subprocess.Popen(propvent_cmd("monitor", "--supervise", "--model", str(small_model), "--strategy", "identify",
                                        "--connect", endpoint, "--json"),
                           cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert _wait(lambda: beats, 90), "no heartbeat from the supervised monitor"
        first = _wait(lambda: _children(mon.pid), 10)
        assert first and len(first) == 1
        t_kill = time.monotonic()
        os.kill(first[0], signal.SIGKILL)              # the incarnation, not the supervisor
        again = _wait(lambda: [s for s, t in list(beats.items()) if t > t_kill], 30)
        assert again, "no new incarnation after kill -9"
        restart_s = beats[again[0]] - t_kill
        assert mon.poll() is None
        second = _children(mon.pid)
        assert second and second != first
        # a restart is a fork and a session, not a cold start (generous: the drill reports the figure)
        assert restart_s < 10.0, restart_s
        mon.send_signal(signal.SIGINT)                 # passed to the incarnation: its summary, exit 0
        out, err = mon.communicate(timeout=60)
        assert mon.returncode == 0, err[-2000:]
        assert "died (signal 9)" in err and "restart 1" in err
        assert json.loads(out.strip().splitlines()[-1])["monitor"]["heartbeats_withheld"] == 0
        # the incarnation dies with its supervisor: kill -9 the supervisor, nothing stays behind
        mon2 = subprocess.Popen(propvent_cmd("monitor", "--supervise", "--model", str(small_model), "--strategy",
                                             "identify", "--connect", endpoint),
                                cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        kid = _wait(lambda: _children(mon2.pid), 90)
        assert kid
        mon2.kill()
        mon2.wait(timeout=10)
        assert _wait(lambda: not Path(f"/proc/{kid[0]}").exists() or
                     Path(f"/proc/{kid[0]}/stat").read_text().split()[2] == "Z", 10), "orphaned incarnation"
    finally:
        for p in [mon] + ([mon2] if "mon2" in locals() else []):
            if p.poll() is None:
                p.kill()
        sub.undeclare()
        client.close()
        router.close()


def test_the_heartbeat_sender_process_stops_with_a_frozen_or_killed_monitor(small_model, endpoint):
    """Through a router the heartbeat comes from the monitor's own sender process (monitor/heartbeat.py):
    it beats while the monitor runs, not while the monitor is stopped (SIGSTOP), again after SIGCONT,
    and dies with a monitor killed -9."""
    router = net.open_session(conf=net.router_config(endpoint, None, "propvent"))
    client = net.open_session(connect=endpoint)
    beats: list = []
    sub = client.declare_subscriber(wire.key("propvent", "fantasy", "pod1", "heartbeat"),
                                    lambda s: beats.append(time.monotonic()))
    mon = subprocess.Popen(propvent_cmd("monitor", "--model", str(small_model), "--strategy", "identify",
                                        "--connect", endpoint),
                           cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        assert _wait(lambda: beats, 90), "no heartbeat from the monitor"
        sender = _children(mon.pid)
        assert len(sender) == 1, sender
        os.kill(mon.pid, signal.SIGSTOP)
        t_stop = time.monotonic()
        time.sleep(1.5)
        assert not [t for t in beats if t > t_stop + 0.5], "heartbeats went on while the monitor was stopped"
        os.kill(mon.pid, signal.SIGCONT)
        t_cont = time.monotonic()
        assert _wait(lambda: [t for t in beats if t > t_cont], 10), "no heartbeat after SIGCONT"
        mon.kill()
        mon.wait(timeout=10)
        assert _wait(lambda: not Path(f"/proc/{sender[0]}").exists() or
                     Path(f"/proc/{sender[0]}/stat").read_text().split()[2] == "Z", 10), "orphaned heartbeat sender"
        t_kill = time.monotonic()
        time.sleep(0.5)
        assert not [t for t in beats if t > t_kill + 0.2]
    finally:
        if mon.poll() is None:
            os.kill(mon.pid, signal.SIGCONT)
            mon.kill()
        sub.undeclare()
        client.close()
        router.close()
