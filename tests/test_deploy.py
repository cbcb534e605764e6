"""Deploying by hand (issue 21 items 1, 2): `propvent router`, `propvent watch`, connecting processes
that say what they wait for and give up with a clear error, a ready zenohd config. Real processes,
real Zenoh on loopback with free ports, credentials from the demo's own generator (propvent.core.net)."""
import json
import subprocess

import zenoh

from conftest import ROOT, propvent_cmd, run_propvent
from propvent.core import net


def _no_traceback(r):
    assert "Traceback" not in r.stderr and "Traceback" not in r.stdout, r.stderr


def test_no_router_says_so_every_few_seconds_then_exits(endpoint):
    r = run_propvent("monitor", "--connect", endpoint, "--connect-retry", "4", "--duration", "1", check=False)
    _no_traceback(r)
    assert r.returncode == 2
    assert f"waiting for {endpoint}: no router yet" in r.stderr, r.stderr
    assert f"could not connect to {endpoint} within 4 s: no router yet" in r.stderr and "--wait-forever" in r.stderr


def test_a_wrong_password_is_told_apart_and_names_the_credentials(endpoint, tmp_path):
    creds = net.make_credentials(tmp_path / "c")
    bad = tmp_path / "wrong.json5"
    conf = json.loads(open(creds["observer"]).read())
    conf["transport"]["auth"]["usrpwd"]["password"] = "not-the-password"
    bad.write_text(json.dumps(conf))
    router = subprocess.Popen(propvent_cmd("router", "--listen", endpoint, "--passwords", creds["dictionary"]),
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        assert "listening on" in router.stdout.readline()
        r = run_propvent("watch", "--connect", endpoint, "--zenoh-config", str(bad), "--connect-retry", "4", check=False)
        _no_traceback(r)
        assert r.returncode == 2
        assert f"check the credentials in {bad}" in r.stderr and "waiting for" in r.stderr, r.stderr
        r = run_propvent("watch", "--connect", endpoint, "--connect-retry", "1", check=False)   # no credentials at all
        assert r.returncode == 2 and "this process has no credentials" in r.stderr, r.stderr
    finally:
        router.terminate()
        router.communicate(timeout=30)


def test_router_sim_monitor_and_watch_by_hand(endpoint, tmp_path, small_model):
    """The three-shell recipe: router, plant and monitor with their own credentials; the watcher sees
    them appear, the monitor's states and commands, and the plant obeying."""
    creds = net.make_credentials(tmp_path / "c")
    router = subprocess.Popen(propvent_cmd("router", "--listen", endpoint, "--passwords", creds["dictionary"]),
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    procs = []
    try:
        assert "listening on" in router.stdout.readline()
        procs.append(subprocess.Popen(propvent_cmd("monitor", "--model", str(small_model), "--strategy", "predict",
                                                   "--connect", endpoint,
                                                   "--zenoh-config", creds["monitor"], "--duration", "60",
                                                   "--idle-timeout", "3"),
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT))
        procs.append(subprocess.Popen(propvent_cmd("sim", "--connect", endpoint, "--zenoh-config", creds["plant"],
                                                   "--duration", "8", "--wait-monitor", "60"),
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT))
        w = subprocess.Popen(propvent_cmd("watch", "--connect", endpoint, "--zenoh-config", creds["observer"],
                                          "--every", "1"),
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
        procs.append(w)
        for p in procs[:2]:
            p.communicate(timeout=240)
            assert p.returncode == 0
        w.terminate()
        out, err = w.communicate(timeout=30)
        _no_traceback(subprocess.CompletedProcess([], w.returncode, out, err))
        print(out[-3000:])
        assert "plant appeared" in out and "monitor appeared" in out and "samples flowing" in out
        assert " state " in out and "wants" in out and "last 1 s: states" in out
        assert " command " in out and "(the command)" in out          # condition 12 ventilates within seconds
        assert "propvent watch: stopped" in out
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
        router.terminate()
        router.communicate(timeout=30)


def test_zenohd_config_is_complete_and_opens_a_router(endpoint, tmp_path):
    creds = net.make_credentials(tmp_path / "c")
    out = tmp_path / "zenohd.json5"
    run_propvent("router", "--listen", endpoint, "--passwords", creds["dictionary"], "--write-zenohd", str(out))
    text = out.read_text()
    assert "PREFIX" not in text and '"propvent/*/*/cmd"' in text
    router = zenoh.open(zenoh.Config.from_file(str(out)))    # what zenohd would load, opened as a router
    try:
        plant = net.open_session(creds["plant"], connect=endpoint, retry_s=5)
        plant.close()
    finally:
        router.close()


def test_bad_passwords_file_is_named(tmp_path):
    bad = tmp_path / "passwords.txt"
    bad.write_text("justaname\n")
    for f in (bad, tmp_path / "missing.txt"):
        r = run_propvent("router", "--passwords", str(f), "--duration", "1", check=False)
        _no_traceback(r)
        assert r.returncode == 2 and str(f) in r.stderr, r.stderr


def test_watch_tells_a_fail_safe_from_a_commanded_change():
    """The watcher's judgement of the plant's mode changes, on real wire messages."""
    import io

    import numpy as np

    from propvent.core import wire
    from propvent.watch import Watch
    out = io.StringIO()
    w = Watch("normal", 1.0, out)
    x = np.zeros((1, 4))

    def motor(seq, mode):
        return wire.decode_motor(wire.encode_motor(7, seq, 0, 1_000_000, seq / 1e3, mode, x))
    w.on_motor("pod1", motor(0, "normal"))
    w.on_command("pod1", wire.decode_command(wire.pack(wire.command(1, 1, 7, 0, "adverse", 3))))
    w.on_motor("pod1", motor(1, "adverse"))
    w.on_motor("pod1", motor(2, "normal"))             # no command asked for it: the plant's fail-safe
    lines = out.getvalue().splitlines()
    assert "samples flowing" in lines[0] and "command" in lines[1]
    assert "(the command)" in lines[2] and "FAIL-SAFE" in lines[3], lines
