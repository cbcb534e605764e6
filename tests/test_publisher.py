"""The real-time plant as a real process behind a real authenticating, access-controlled Zenoh router
on loopback (issue 10 items 5-7): only the live monitor's commands are applied, freshness is judged
on the plant's own clock, the watchdog falls back when the monitor goes, a new monitor incarnation is
obeyed at once; plus rate, gaps and the v2 stream."""
import json
import subprocess
import threading
import time

import numpy as np
import pytest

from conftest import ROOT, propvent_cmd
from propvent.core import net, wire

KEY = lambda t, thruster="pod1": wire.key("propvent", "fantasy", thruster, t)   # noqa: E731


@pytest.fixture
def secured(tmp_path, endpoint):
    """A router with user/password authentication and configs/acl.json5, and the users' configs."""
    creds = net.make_credentials(tmp_path / "creds")
    router = net.open_session(conf=net.router_config(endpoint, creds["dictionary"], "propvent", acl_file=creds["acl"]))
    yield endpoint, creds
    router.close()


class FakeMonitor:
    """A client with the monitor's credentials: liveliness token + 25 Hz heartbeat, sends commands."""

    def __init__(self, endpoint, conf, thruster="pod1"):
        self.session = net.open_session(conf, connect=endpoint)
        self.thruster = thruster
        self.cmd = net.publisher(self.session, KEY("cmd", thruster), "control")
        self.hb = net.publisher(self.session, KEY("heartbeat", thruster), "heartbeat")
        self.sid, self.token, self.thread, self.run = wire.new_id(), None, None, False
        self.hb_seq = 0

    def start(self, sid=None):
        self.sid = sid or self.sid
        self.token = self.session.liveliness().declare_token(f"{KEY('alive', self.thruster)}/monitor/{self.sid}")
        self.run = True
        self.thread = threading.Thread(target=self._beat, daemon=True)
        self.thread.start()

    def _beat(self):
        while self.run:
            self.hb_seq += 1
            self.hb.put(wire.heartbeat(self.sid, self.hb_seq))
            time.sleep(0.04)

    def stop(self):
        self.run = False
        self.thread.join()
        self.token.undeclare()

    def send(self, seq, plant_sid, sample_seq, mode, sid=None, **over):
        self.cmd.put(wire.pack({**wire.command(sid or self.sid, seq, plant_sid, sample_seq, mode, 2), **over}))

    def close(self):
        self.session.close()


class Watch:
    def __init__(self, endpoint, conf, thruster="pod1"):
        self.session = net.open_session(conf, connect=endpoint)
        self.last = None     # (sid, newest seq, mode, t)
        self.changes = []    # (t, mode)
        self.seqs = []
        self.sub = self.session.declare_subscriber(KEY("motor", thruster), self._on)

    def _on(self, s):
        m = wire.decode_motor(s.payload.to_bytes())
        t = time.monotonic()
        if self.last is None or self.last[2] != m.mode:
            self.changes.append((t, m.mode))
        self.last = (m.sid, m.seq + m.n - 1, m.mode, t)
        self.seqs.append((m.seq, m.n, m.t_ns, m.period_ns))

    def mode_after(self, t, mode, timeout=3.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            hit = [c for c in self.changes if c[0] >= t and c[1] == mode]
            if hit:
                return hit[0][0] - t
            time.sleep(0.002)
        return None

    def close(self):
        self.sub.undeclare()
        self.session.close()


def test_only_the_live_monitor_commands_the_drive(secured):
    endpoint, creds = secured
    proc = subprocess.Popen(propvent_cmd("sim", "--condition", "4", "--duration", "18", "--connect", endpoint,
                                         "--zenoh-config", creds["plant"], "--batch", "2"),
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    mon = watch = outsider = None
    try:
        # without credentials, or with a wrong password, nobody gets in
        with pytest.raises(ConnectionError):
            net.open_session(connect=endpoint, retry_s=0)
        watch = Watch(endpoint, creds["observer"])
        outsider_session = net.open_session(creds["observer"], connect=endpoint)   # its own session: no local loop-back
        outsider = net.publisher(outsider_session, KEY("cmd"), "control")
        outsider_motor = net.publisher(outsider_session, KEY("motor"))
        mon = FakeMonitor(endpoint, creds["monitor"])
        deadline = time.monotonic() + 20
        while watch.last is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert watch.last is not None, "no samples from the plant"
        time.sleep(1.5)
        psid, newest = watch.last[0], watch.last[1]
        mon.send(1, psid, newest, "adverse")                                # no live monitor yet: refused
        time.sleep(0.5)
        mon.start()
        time.sleep(0.3)
        psid, newest = watch.last[0], watch.last[1]
        # an outsider copying every live id: dropped by the router's access control
        outsider.put(wire.pack(wire.command(mon.sid, 5, psid, newest, "adverse", 2)))
        outsider_motor.put(wire.encode_motor(psid, newest + 1, 0, 1, 0.0, "adverse", np.zeros((1, 4))))
        # the monitor's own identity, but invalid: not yet sent, stale, another stream, out of range, not live
        mon.send(2, psid, newest + 10 ** 6, "adverse")
        mon.send(3, psid, newest - 1500, "adverse")                        # 1.5 s old on the plant's clock
        mon.send(4, wire.new_id(), newest, "adverse")
        mon.send(2 ** 63 - 1, psid, newest, "adverse")
        mon.send(6, psid, newest, "adverse", sid=wire.new_id())
        time.sleep(0.5)
        assert watch.last[2] == "normal" and all(m == "normal" for _, m in watch.changes)
        # valid: applied
        newest = watch.last[1]
        mon.send(wire.MAX_SEQ, psid, newest, "adverse")
        assert watch.mode_after(time.monotonic() - 0.05, "adverse") is not None
        mon.send(wire.MAX_SEQ, psid, newest, "adverse")                    # the same command again: a replay
        time.sleep(0.3)
        assert watch.last[2] == "adverse"
        # a counter that goes back within one incarnation: two command histories, an alarm (fail-safe)...
        mon.send(7, psid, watch.last[1], "adverse")
        assert watch.mode_after(time.monotonic() - 0.05, "normal") is not None
        # ...that even the largest counter cannot make last: after alarm_hold the monitor is obeyed again
        time.sleep(1.5)
        mon.send(8, psid, watch.last[1], "adverse")
        assert watch.mode_after(time.monotonic() - 0.05, "adverse") is not None
        mon.send(9, psid, watch.last[1], "normal")
        assert watch.mode_after(time.monotonic() - 0.05, "normal") is not None
        # fail-safe: the monitor goes while the plant is adverse
        mon.send(10, psid, watch.last[1], "adverse")
        assert watch.mode_after(time.monotonic() - 0.05, "adverse") is not None
        t_loss = time.monotonic()
        mon.stop()
        fs = watch.mode_after(t_loss, "normal")
        assert fs is not None, "the plant did not fall back"
        print(f"fail-safe after the monitor's token went: {fs * 1e3:.0f} ms")
        # a new monitor incarnation (counter from 1 again) is obeyed at once
        mon.start(sid=wire.new_id())
        time.sleep(0.3)
        mon.send(1, psid, watch.last[1], "adverse")
        assert watch.mode_after(time.monotonic() - 0.05, "adverse") is not None
        # a hung monitor (heartbeat silent, token still there): fall back too
        mon.run = False
        mon.thread.join()
        t_hang = time.monotonic()
        assert watch.mode_after(t_hang, "normal") is not None
    finally:
        for c in (mon, watch):
            if c is not None:
                c.close()
        if "outsider_session" in locals():
            outsider_session.close()
        out, err = proc.communicate(timeout=40)
    assert proc.returncode == 0, err
    stats = json.loads(out.strip().splitlines()[-1])["sim"]
    assert stats["commands_applied"] == 5, stats
    rej = stats["rejected"]
    for reason in ("no live monitor (fail-safe)", "answers a sample not yet sent",
                   "stale (answers a sample sent more than max_command_age ago)", "answers another plant stream",
                   "undecodable (out_of_range)", "not from the live monitor incarnation",
                   "replayed or older than the last applied command", "alarm: two command histories on one incarnation"):
        assert rej.get(reason, 0) >= 1, (reason, rej)
    assert stats["failsafes"] >= 3 and stats["applied_seq_max"] == wire.MAX_SEQ and stats["alarms"] >= 1
    assert "FAIL-SAFE" in err


def test_publisher_rate_no_gaps_and_stream(endpoint):
    """Plaintext on loopback without a router: the v2 stream is consecutive, on schedule, one stream id."""
    proc = subprocess.Popen(propvent_cmd("sim", "--condition", "4", "--duration", "3", "--listen", endpoint),
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    watch = None
    try:
        for _ in range(50):  # the publisher needs a moment to open its listener
            try:
                watch = Watch(endpoint, None)
                break
            except Exception:
                time.sleep(0.1)
        out, err = proc.communicate(timeout=30)
        time.sleep(0.2)
    finally:
        if watch is not None:
            watch.close()
    assert proc.returncode == 0, err
    stats = json.loads(out.strip().splitlines()[-1])["sim"]
    seqs = np.array([s[0] for s in watch.seqs])
    assert np.all(np.diff(seqs) == 1), "sequence gaps at the subscriber"
    assert seqs[-1] == 2999 and stats["samples"] == 3000
    t_ns = np.array([s[2] for s in watch.seqs])
    np.testing.assert_allclose(np.diff(t_ns), 1e6, atol=1)  # scheduled at t0 + i / rate
    assert {s[3] for s in watch.seqs} == {1_000_000} and watch.last[0] == stats["sid"][0]
    assert stats["failsafes"] == 0 and stats["commands_applied"] == 0


def test_the_drive_knows_its_monitor(tmp_path, endpoint):
    """Issue 20 item 1: per-monitor identities bound to their thrusters by the router's ACL, and one
    monitor incarnation at a time: a second one with valid credentials makes the drive fall back
    (an alarm), its commands are never applied, and the real monitor is obeyed again once it alone is live."""
    creds = net.make_credentials(tmp_path / "creds", monitors=[["pod1"], ["pod2"]])
    router = net.open_session(conf=net.router_config(endpoint, creds["dictionary"], "propvent", acl_file=creds["acl"]))
    proc = subprocess.Popen(propvent_cmd("sim", "--condition", "4", "--duration", "16", "--connect", endpoint,
                                         "--zenoh-config", creds["plant"], "--thrusters", "2", "--thruster", "pod"),
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    clients = []
    try:
        w1, w2 = Watch(endpoint, creds["observer"], "pod1"), Watch(endpoint, creds["observer"], "pod2")
        real = FakeMonitor(endpoint, creds["monitor1"], "pod1")
        wrong = FakeMonitor(endpoint, creds["monitor1"], "pod2")     # pod1's identity on pod2's keys
        impostor = FakeMonitor(endpoint, creds["monitor1"], "pod1")  # a stolen copy of pod1's identity
        clients += [w1, w2, real, wrong, impostor]
        deadline = time.monotonic() + 20
        while (w1.last is None or w2.last is None) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert w1.last is not None and w2.last is not None, "no samples from the plant"
        real.start()
        wrong.start()
        time.sleep(0.5)
        real.send(1, w1.last[0], w1.last[1], "adverse")
        wrong.send(1, w2.last[0], w2.last[1], "adverse")                # dropped by the router's ACL
        assert w1.mode_after(time.monotonic() - 0.05, "adverse") is not None
        time.sleep(0.3)
        assert w2.last[2] == "normal" and all(m == "normal" for _, m in w2.changes)
        # a second live incarnation with valid credentials: alarm, fall back, its commands refused
        t_two = time.monotonic()
        impostor.start()
        fs = w1.mode_after(t_two, "normal")
        assert fs is not None, "the drive did not fall back with two live monitors"
        print(f"fail-safe after a second live monitor: {fs * 1e3:.0f} ms (from outside)")
        for i in range(20):
            impostor.send(100 + i, w1.last[0], w1.last[1], "adverse")
            real.send(2 + i, w1.last[0], w1.last[1], "adverse")
            time.sleep(0.02)
        assert all(m == "normal" for t, m in w1.changes if t > t_two + fs + 0.01)
        # the impostor goes: exactly one monitor live again, obeyed after alarm_hold
        impostor.stop()
        time.sleep(1.6)
        real.send(30, w1.last[0], w1.last[1], "adverse")
        assert w1.mode_after(time.monotonic() - 0.05, "adverse") is not None
        # its beats stop 0.3 s, its token stays: a silence fail-safe; when they come again the drive says
        # how many of those sent meanwhile never came (7 seqs skipped here) and how many came at once
        real.run = False
        real.thread.join()
        assert w1.mode_after(time.monotonic(), "normal") is not None
        real.hb_seq += 7
        real.run, real.thread = True, threading.Thread(target=real._beat, daemon=True)
        real.thread.start()
        time.sleep(0.3)
        real.send(31, w1.last[0], w1.last[1], "adverse")               # obeyed again
        assert w1.mode_after(time.monotonic() - 0.05, "adverse") is not None
        # an impostor copying the real incarnation id (heartbeat counter going back): an alarm too
        t_copy = time.monotonic()
        impostor.hb_seq = 0
        impostor.start(sid=real.sid)
        assert w1.mode_after(t_copy, "normal") is not None
        impostor.stop()
        real.stop()
        wrong.stop()
    finally:
        for c in clients:
            c.close()
        out, err = proc.communicate(timeout=40)
        router.close()
    assert proc.returncode == 0, err
    stats = json.loads(out.strip().splitlines()[-1])["sim"]
    assert stats["alarms"] >= 2 and "ALARM" in err, stats
    assert not any(seq >= 100 for _, seq, _ in stats["applied"]), stats["applied"]   # no impostor command applied
    assert stats["rejected"].get("alarm: not one live monitor (fail-safe)", 0) >= 1, stats["rejected"]
    assert stats["obeying"][1] is False     # pod2 never had a monitor it could obey
    assert stats["silence_beats_lost"] == 7 and "7 never came" in err, (stats["silence_beats_lost"], err[-3000:])


def test_a_stalled_drive_loop_does_not_fall_back_on_heartbeats_it_slept_through(secured):
    """Issue 20 item 4: on a loaded host the drive's own process can be descheduled longer than the
    heartbeat timeout. The heartbeats that came meanwhile wait in Zenoh's ring, filled by its own threads,
    which race the drive's loop on waking: the loop judges no silence for [watchdog] stall_grace after a
    stall of its own. SIGSTOP the real plant process for 0.4 s beside a live monitor: no fail-safe, the
    stall counted. Then the monitor really goes: the drive falls back."""
    import os
    import signal
    endpoint, creds = secured
    proc = subprocess.Popen(propvent_cmd("sim", "--condition", "1", "--duration", "8", "--connect", endpoint,
                                         "--zenoh-config", creds["plant"], "--batch", "10"),
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    watch, mon = Watch(endpoint, creds["observer"]), FakeMonitor(endpoint, creds["monitor"])
    try:
        deadline = time.monotonic() + 20
        while watch.last is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert watch.last is not None, "no samples from the plant"
        mon.start()
        time.sleep(0.5)
        mon.send(1, watch.last[0], watch.last[1], "adverse")
        assert watch.mode_after(time.monotonic() - 0.05, "adverse") is not None
        os.kill(proc.pid, signal.SIGSTOP)
        time.sleep(0.4)
        os.kill(proc.pid, signal.SIGCONT)
        time.sleep(1.0)
        assert watch.last[2] == "adverse" and not [c for c in watch.changes if c[1] == "normal"][1:], watch.changes
        t_gone = time.monotonic()
        mon.run = False                          # heartbeats stop, the token stays: only the silence tells
        mon.thread.join()
        fs = watch.mode_after(t_gone, "normal")
        assert fs is not None and fs < 0.5, fs
    finally:
        mon.run = False
        if mon.thread is not None:
            mon.thread.join()
        mon.close()
        watch.close()
        out, err = proc.communicate(timeout=40)
    assert proc.returncode == 0, err
    stats = json.loads(out.strip().splitlines()[-1])["sim"]
    assert stats["stalled_passes"] >= 1 and stats["failsafes"] == 1, (stats["stalled_passes"], stats["failsafes"], err[-2000:])
