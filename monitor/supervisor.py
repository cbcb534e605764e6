"""`propvent monitor --supervise`: a monitor restarted in a fraction of a second (issue 20 item 4).

A cold monitor start costs 2.6-4.7 s on an idle 2-core VM and 8.9 s on a loaded one (imports, model
load, classifier compile check, filter design), while the drive waits in its fallback mode. A
supervisor does that once (propvent.monitor.chains.Prepared), then forks each monitor incarnation from the
prepared process: the child opens its own Zenoh session, declares its liveliness token and serves;
when it dies (kill -9, a crash, an exception) the supervisor forks the next one at once, so a restart
costs a fork and a session (~0.1-0.3 s), not the start-up. Nothing networked exists before the fork
(the Zenoh session, Rerun, threads are all the child's), so each child starts clean. Nor does the
child read a model: XGBoost's `load_model` hangs in a forked child (measured, xgboost 3.2: its thread
pool), so every thruster's Monitor takes the prepared (booster, manifest, path); predicting works.

- The child dies with the supervisor (PR_SET_PDEATHSIG, Linux): killing the supervisor is a whole
  stop, never an orphaned monitor.
- SIGINT / SIGTERM are passed to the child and end the supervision; SIGUSR1 (write the status file)
  is passed on. A child that exits 0 (--duration, --idle-timeout) ends it too.
- A child that dies within `crash_window` s of its start is restarted after a back-off that doubles
  up to `max_backoff` (a monitor that cannot start does not spin the CPU); a later death restarts at once.

What it does not cover: the supervisor itself killed (the service manager's restart, a cold start)."""
from __future__ import annotations

import logging
import os
import signal
import sys
import time

from ..core.realtime import die_with_parent

log = logging.getLogger("propvent.monitor")


def supervise(work, crash_window: float = 2.0, max_backoff: float = 5.0) -> int:
    """Run `work()` (returns an exit code) in forked children until one exits 0 or a stop signal comes.
    Returns the last child's exit code (0 after a requested stop)."""
    parent = os.getpid()
    state = {"child": None, "stop": False}

    def forward(sig, _frame):
        if sig in (signal.SIGINT, signal.SIGTERM):
            state["stop"] = True
        if state["child"]:
            try:
                os.kill(state["child"], sig)
            except ProcessLookupError:
                pass

    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGUSR1):
        signal.signal(sig, forward)
    backoff, restarts = 0.0, 0
    while True:
        sys.stdout.flush()
        sys.stderr.flush()
        started = time.monotonic()
        pid = os.fork()
        if pid == 0:                                     # the monitor incarnation
            code = 1
            try:
                for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGUSR1):
                    signal.signal(sig, signal.SIG_DFL)
                die_with_parent()
                if os.getppid() != parent:               # the supervisor died before the line above
                    os._exit(1)
                code = int(work() or 0)
            except SystemExit as e:
                code = e.code if isinstance(e.code, int) else 1
            except BaseException:                        # noqa: BLE001 - logged, then the supervisor restarts
                log.exception("monitor incarnation failed")
            finally:
                logging.shutdown()
                sys.stdout.flush()
                sys.stderr.flush()
                os._exit(code)
        state["child"] = pid
        _, status = os.waitpid(pid, 0)                    # PEP 475: retried across the forwarded signals
        state["child"] = None
        code = os.waitstatus_to_exitcode(status)
        if state["stop"] or code == 0:
            return 0 if state["stop"] else code
        restarts += 1
        lived = time.monotonic() - started
        how = f"signal {-code}" if code < 0 else f"exit {code}"
        backoff = min(max_backoff, max(0.1, 2 * backoff)) if lived < crash_window else 0.0
        log.warning("monitor incarnation %d died (%s) after %.1f s: restart %d%s", pid, how, lived, restarts,
                    f" in {backoff:.1f} s" if backoff else " now")
        if backoff:
            end = time.monotonic() + backoff
            while time.monotonic() < end and not state["stop"]:
                time.sleep(0.05)
            if state["stop"]:
                return 0
