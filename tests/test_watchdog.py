"""plant_sim/watchdog.py: the drive's view of its monitor incarnations, as pure state (the real processes
are in tests/test_publisher.py). Times are made-up ns on one clock."""
from propvent.core.wire import token_sid
from propvent.plant_sim.watchdog import MonitorWatch

MS = 1_000_000
TOK = "propvent/fantasy/pod1/alive/monitor/"


def watch():
    return MonitorWatch(150 * MS, 1000 * MS)


def test_one_incarnation_obeyed_and_a_restart_adopted():
    w = watch()
    assert w.status(0)[0] is False
    w.token(TOK + "11", True, 0)
    assert w.heartbeat(11, 1, 1 * MS) and w.status(2 * MS)[0]
    assert w.status(200 * MS) == (False, "heartbeat silent for 199 ms", 151 * MS)
    assert w.status(200 * MS, judge_silence=False) == (None, "", 0)      # the drive's own stall: no verdict yet
    w.heartbeat(11, 2, 210 * MS)
    w.token(TOK + "11", False, 220 * MS)                 # the old one died: its token went
    assert w.status(221 * MS)[1] == "liveliness token gone"
    assert w.status(400 * MS, judge_silence=False)[:2] == (False, "liveliness token gone")   # never waits
    w.token(TOK + "12", True, 300 * MS)
    assert w.heartbeat(12, 1, 301 * MS) and w.status(302 * MS)[0] and w.alarms == 0


def test_two_live_incarnations_alarm_until_one_is_left_for_alarm_hold():
    w = watch()
    w.token(TOK + "11", True, 0)
    w.heartbeat(11, 1, 0)
    w.token(TOK + "12", True, 10 * MS)
    ok, why, since = w.status(10 * MS)
    assert not ok and why.startswith("ALARM") and since == 10 * MS and w.alarms == 1
    assert not w.heartbeat(12, 1, 20 * MS) and w.sid == 11          # not adopted while 11's token is live
    for t in range(30, 500, 40):
        w.heartbeat(11, t, t * MS)
        assert not w.status(t * MS)[0]
    assert w.alarms == 1                                              # one continuing cause: one alarm
    w.token(TOK + "12", False, 500 * MS)
    for t in range(520, 1700, 40):
        w.heartbeat(11, t, t * MS)
    assert w.status(1690 * MS)[0]


def test_an_incarnation_heard_beside_the_live_one_or_copied():
    w = watch()
    w.token(TOK + "11", True, 0)
    w.heartbeat(11, 5, 0)
    w.heartbeat(99, 1, 1 * MS)             # heartbeats without a token, beside the live one
    assert not w.status(1 * MS)[0] and w.alarms == 1
    w2 = watch()
    w2.token(TOK + "11", True, 0)
    w2.heartbeat(11, 5, 0)
    w2.heartbeat(11, 3, 1 * MS)            # its counter went back: two senders on one sid
    assert not w2.status(1 * MS)[0]


def test_command_counter_going_back_is_an_alarm_and_no_counter_locks_out():
    w = watch()
    w.token(TOK + "11", True, 0)
    w.heartbeat(11, 1, 0)
    assert w.command_seq(11, 2 ** 53 - 1, 1 * MS)
    assert not w.command_seq(11, 7, 2 * MS) and w.alarmed(3 * MS)
    w.heartbeat(11, 2, 1100 * MS)
    assert w.status(1100 * MS)[0] and w.command_seq(11, 8, 1100 * MS)


def test_token_sid():
    assert token_sid(TOK + "42") == 42
    assert token_sid(TOK + "x") is None and token_sid(TOK + "0") is None and token_sid(TOK + "9" * 30) is None


def test_set_niceness_sets_every_thread_and_says_when_not_permitted():
    """core/realtime.py set_niceness ([monitor] heartbeat_nice): every thread of a process; a lower
    priority is always permitted, a raised one only with CAP_SYS_NICE, and then it says why not."""
    import os
    import subprocess
    import sys
    import time
    from propvent.core.realtime import set_niceness
    code = "import threading, time; [threading.Thread(target=time.sleep, args=(30,), daemon=True).start() for _ in range(2)]; time.sleep(30)"
    p = subprocess.Popen([sys.executable, "-c", code])
    try:
        for _ in range(100):
            if len(os.listdir(f"/proc/{p.pid}/task")) >= 3:
                break
            time.sleep(0.02)
        assert set_niceness(4, p.pid) is None
        tids = [int(t) for t in os.listdir(f"/proc/{p.pid}/task")]
        assert len(tids) >= 3 and {os.getpriority(os.PRIO_PROCESS, t) for t in tids} == {4}
        why = set_niceness(-1, p.pid)
        if why is None:                            # permitted here (root): raised
            assert os.getpriority(os.PRIO_PROCESS, p.pid) == -1
        else:
            assert "CAP_SYS_NICE" in why
    finally:
        p.kill()
        p.wait()
    assert "gone" in set_niceness(1, p.pid)       # a reaped process: said, no crash


def test_heartbeat_sender_logs_its_long_garbage_collections():
    """monitor/heartbeat.py gc_pauses_logged (installed in the forked sender): a collection longer than the
    limit is logged with its generation; run in a child, as the sender is, so this process's collector
    keeps no callback."""
    import subprocess
    import sys
    code = ("import gc, logging; logging.basicConfig(); from propvent.monitor.heartbeat import gc_pauses_logged; "
            "x = [[i] for i in range(200000)]; gc_pauses_logged(0.0, limit=1); gc.collect(); gc.collect()")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if "garbage collection (generation 2)" in ln]
    assert len(lines) == 1          # limit 1: the second collection is not logged
