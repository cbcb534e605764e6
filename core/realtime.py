"""Was a run real time? Said from the run's own evidence (issue 21 item 3), so an overloaded
machine's figures are never shown like a good run's: the plant's lateness against its sample period,
any fail-safe, and (benchmarks) the bare Zenoh echo against its usual figure. The load average is
reported beside the verdict (a drill under a defined load is meant to be loaded). Thresholds:
configs/runtime.toml [realtime].
"""
from __future__ import annotations

import os
from pathlib import Path

from . import config


def die_with_parent() -> None:
    """Ask the kernel to SIGKILL this (forked) process when the thread that forked it ends
    (PR_SET_PDEATHSIG, Linux): a helper process never outlives what it serves. Not Linux: nothing."""
    import ctypes
    import signal
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)     # 1 = PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def set_niceness(nice: int, pid: int | None = None) -> str | None:
    """Every thread of process `pid` (default this one) to niceness `nice` (Linux keeps one per thread:
    /proc/<pid>/task; threads started later inherit their creator's). None when done, else why not (a
    raised priority needs CAP_SYS_NICE), so the caller can say so and go on at the priority it has."""
    pid = os.getpid() if pid is None else int(pid)
    try:
        tids = [int(t) for t in os.listdir(f"/proc/{pid}/task")]
    except OSError:
        tids = [pid]
    try:
        for tid in tids:
            os.setpriority(os.PRIO_PROCESS, tid, int(nice))
    except PermissionError:
        return f"niceness {nice} not permitted (needs CAP_SYS_NICE: root, or a raised `ulimit -e`)"
    except ProcessLookupError:
        return f"process {pid} is gone"
    return None


def process_stopped(pid: int) -> bool:
    """True when process `pid` is stopped (SIGSTOP, a debugger: state T or t in /proc/<pid>/stat) or gone."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            state = f.read().rsplit(b")", 1)[1].split()[0]
    except FileNotFoundError:
        return os.path.isdir("/proc")    # /proc without that pid: gone; no /proc (not Linux): cannot tell
    except (OSError, IndexError):
        return False
    return state in (b"T", b"t", b"Z", b"X")


def load_average() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def rss_mb(pid="self") -> float | None:
    """Resident memory of process `pid` (default this one) in MiB, from /proc (None where unknown)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def load_text(load: list[float] | None = None) -> str:
    load = load if load is not None else load_average()
    if not load:
        return "load average unknown"
    return f"load average {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f} (1 / 5 / 15 min) on {os.cpu_count()} cores"


def plant_evidence(sim: dict, rate_hz: float) -> list[str]:
    """Reasons the plant's own statistics (propvent sim --summary-json) say it was not real time."""
    cfg, hb = config.load("runtime.toml")["realtime"], config.load("runtime.toml")["watchdog"]["heartbeat_timeout"]
    period_us = 1e6 / float(rate_hz)
    out = []
    p50, p99 = sim.get("lateness_us_p50"), sim.get("lateness_us_p99")
    if p50 is not None and p50 > float(cfg["lateness_p50_periods"]) * period_us:
        out.append(f"the plant's median sample left {p50 / 1e3:.1f} ms late, more than its {period_us / 1e3:g} ms period")
    if p99 is not None and p99 > float(cfg["lateness_p99_s"]) * 1e6:
        out.append(f"1 % of its samples left more than {p99 / 1e3:.0f} ms late (stalls beyond the watchdog's {hb:g} s)")
    if sim.get("failsafes"):
        out.append(f"{sim['failsafes']} fail-safe(s): the plant missed its monitor's heartbeat for over {hb:g} s")
    return out


def echo_evidence(echo: list[dict]) -> list[str]:
    """Reasons a benchmark's bare Zenoh echo says the machine was loaded."""
    cfg = config.load("runtime.toml")["realtime"]
    usual, factor = float(cfg["echo_one_way_p50_us"]), float(cfg["echo_factor"])
    out = []
    for e in echo:
        p50 = e["one_way_us"]["p50"]
        if p50 > factor * usual:
            out.append(f"the bare Zenoh echo ({e['rate_hz']:g} Hz, {e['receive']}) took {p50:.0f} us one way (p50), "
                       f"{p50 / usual:.0f}x its usual {usual:.0f} us")
        if e.get("lost"):
            out.append(f"the bare Zenoh echo ({e['rate_hz']:g} Hz, {e['receive']}) lost {e['lost']} messages")
    return out


def verdict(reasons: list[str], load: list[float] | None = None) -> str:
    """One line: 'yes' or 'NOT REAL TIME: why, and what it means for the numbers', with the load average."""
    if not reasons:
        return f"yes (plant on schedule, no fail-safe); {load_text(load)}"
    return ("NOT REAL TIME: " + "; ".join(reasons) + ". Latencies, losses and fail-safes then measure an overloaded "
            f"machine, not the monitor: rerun on an idle machine; {load_text(load)}")
