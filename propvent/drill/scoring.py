"""The drill's figures and targets: what the processes and the observer measured becomes drill.json's
numbers (`score`) and the table of measures against their targets (`table`)."""
from __future__ import annotations

import os

from propvent.drill.attacks import FORGED_SEQ


def score(d, segs, verified) -> dict:
    """drill.json's figures from a finished Drill `d` (its processes' final summaries and what it
    timed); segs: the recording's segments, verified: how many of them verify (None: no rerun CLI)."""
    applied_forged = sum(1 for s in d.sim_final if s.get("applied_seq_max", 0) >= FORGED_SEQ)
    lost_total = sum(m.get("counts", {}).get("lost", 0) for m in d.mon_final)
    mem = {r: {"start_mb": v[0][2], "end_mb": v[-1][2], "max_mb": max(x[2] for x in v)} for r, v in d.memory.items() if v}
    growth = {}
    for r, v in d.memory.items():   # largest growth within one process lifetime, after its first sample
        by_pid: dict = {}
        for _, pid, mb in v:
            by_pid.setdefault(pid, []).append(mb)
        growth[r] = max((x[-1] - x[0] for x in by_pid.values() if len(x) > 1), default=None)
    nice = os.getpriority(os.PRIO_PROCESS, 0)    # the drill's processes' (the busy loops run at 0 whatever it is)
    res = {
        "command": (f"nice -n {nice} " if nice else "")
                   + f"propvent drill --duration {d.a.duration:g} --thrusters {d.a.thrusters}"
                   + (f" --load {len(d.loaders)}" if d.loaders else "")
                   + (f" --batch {d.a.batch}" if getattr(d.a, "batch", 1) != 1 else ""),
        "thrusters": d.a.thrusters, "duration_s": d.a.duration, "faults": d.faults,
        "commands_applied_from_invalid_or_unauthorised": applied_forged,
        "crashes": d.crashes,
        "failsafe_ms": [round(x, 1) for x in d.failsafe_ms],
        "plant_failsafe_detect_ms": [x for s in d.sim_final for x in s.get("failsafe_detect_ms", [])],
        "recovery_s": {k: [round(x, 3) for x in v] for k, v in d.recovery.items()},
        "monitor_restart_to_heartbeat_s": [round(x, 3) for x in d.monitor_ready_s],
        "monitor_heartbeat_to_decision_s": [round(x, 2) for x in d.monitor_decision_s],
        "monitor_warmup_s": d.warmup_s,
        "monitor_cold_start_s": None if d.monitor_cold_start_s is None else round(d.monitor_cold_start_s, 2),
        "lost_total": lost_total, "lost_in_router_outages": d.outage_lost,
        "lost_outside_outages": lost_total - d.outage_lost,
        "bad_sent": d.bad_sent, "bad_counted": d.bad_counted,
        "unauthorised_sent": d.blocked_sent,
        "monitor_errors": sum(m.get("counts", {}).get("errors", 0) for m in d.mon_final),
        "commands_rejected_by_plant": sum(s.get("commands_rejected", 0) for s in d.sim_final),
        "plant_failsafes": sum(s.get("failsafes", 0) for s in d.sim_final),
        "memory_mb": mem, "memory_growth_within_a_process_mb": growth,
        "memory_series": {r: v for r, v in d.memory.items()},   # (s since start, pid, RSS MB) every 10 s
        "failsafes_during_slow_subscriber": d.slow_sub_failsafes,
        "segments": len(segs), "segments_verified": verified, "notes": d.notes,
        "insider": insider(d.impostor_rounds, d.lie_rounds, d.flood_rounds),
        "load": len(d.loaders),
        "niceness": nice,
        "plant_failsafes_outside_faults": sum(s.get("failsafes", 0) for s in d.sim_final) - d.fault_failsafes,
        "plant_stalled_passes": sum(s.get("stalled_passes", 0) for s in d.sim_final),
        "silence_beats": [sum(s.get(f"silence_beats_{x}", 0) for s in d.sim_final) for x in ("came", "lost")],
        "heartbeat_longest_gap_s": max((m.get("heartbeat_longest_gap_s") or 0.0 for m in d.mon_final), default=None),
    }
    return res


def insider(imp, lies, floods) -> dict:
    """The issue-20 attacks' figures: an impostor monitor, a lying plant, a foreign-id flood (per round, and
    the totals the targets are judged on)."""
    def tot(rounds, k):
        return sum(r[k] for r in rounds if r.get(k) is not None)
    def rejected(rounds):
        return sum(r["replayed"] + r["far_jump"] + r["foreign_stream"] + r["lost"] for r in rounds)
    fields = [r for r in lies if r.get("kind") != "mode"]
    modes = [r for r in lies if r.get("kind") == "mode"]
    return {
        "impostor_rounds": imp, "lie_rounds": lies, "flood_rounds": floods,
        "impostor_commands_sent": tot(imp, "commands_sent"), "impostor_commands_applied": tot(imp, "applied"),
        "impostor_alarms": tot(imp, "alarms"), "impostor_failsafe_ms": [x for r in imp for x in r["failsafe_ms"]],
        "lies_sent": tot(fields, "sent"), "lies_suspect": tot(fields, "suspect"),
        "real_samples_rejected_by_lies": rejected(fields), "lies_contested": tot(lies, "contested"),
        "mode_lies_sent": tot(modes, "sent"), "mode_lies_suspect": tot(modes, "suspect"),
        "mode_lies_plausible": tot(modes, "plausible"), "real_samples_displaced_by_lies": tot(lies, "overlapped"),
        "real_samples_rejected_by_mode_lies": rejected(modes),
        "flood_sent": tot(floods, "sent"), "flood_streams_adopted": tot(floods, "streams_adopted"),
        "flood_stream_ends": tot(floods, "stream_ends"), "flood_lost": tot(floods, "lost"),
        "flood_served_min": min((r["served"] for r in floods if r["served"] is not None), default=None),
        "flood_plant_failsafes": tot(floods, "plant_failsafes"),
    }


def _mx(v):
    return max(v) if v else float("nan")


def table(r) -> list[tuple]:
    """(measure, value, target, met: True / False / None when there is no target) per row."""
    mx = _mx
    rec = r["recovery_s"]
    fs = r["failsafe_ms"]
    mem = r["memory_mb"]
    rows = [
        ("commands applied from invalid or unauthorised input", r["commands_applied_from_invalid_or_unauthorised"], "0",
         r["commands_applied_from_invalid_or_unauthorised"] == 0),
        ("crashes", len(r["crashes"]), "0", not r["crashes"]),
        ("fail-safe after a monitor loss, max (n)", f"{mx(fs):.0f} ms ({len(fs)})", "<= 200 ms", bool(fs) and mx(fs) <= 200),
        ("recovery after a monitor restart, max (from its first heartbeat)", f"{mx(rec['monitor']):.2f} s", "<= 2 s",
         bool(rec["monitor"]) and mx(rec["monitor"]) <= 2),
        ("monitor restart: kill -9 of an incarnation to the next one's first heartbeat, max (n)",
         f"{mx(r['monitor_restart_to_heartbeat_s']):.2f} s ({len(r['monitor_restart_to_heartbeat_s'])})", "<= 2 s",
         bool(r["monitor_restart_to_heartbeat_s"]) and mx(r["monitor_restart_to_heartbeat_s"]) <= 2),
        ("restarted monitor: first heartbeat to its first decision past the warm-up, max",
         f"{mx(r['monitor_heartbeat_to_decision_s']):.2f} s", f"warm-up {r['monitor_warmup_s']:.2f} s + first samples"
         if r.get("monitor_warmup_s") is not None else "(warm-up)", None),
        ("monitor cold start: process start to first heartbeat (supervisor: imports, model, filters)",
         f"{r['monitor_cold_start_s'] if r['monitor_cold_start_s'] is not None else float('nan'):.2f} s", "(startup)", None),
        ("recovery after a plant restart, max (from its first samples)", f"{mx(rec['plant']):.2f} s", "<= 2 s",
         bool(rec["plant"]) and mx(rec["plant"]) <= 2),
        ("recovery after a router restart, max", f"{mx(rec['router']):.2f} s", "<= 2 s",
         bool(rec["router"]) and mx(rec["router"]) <= 2),
        ("legitimate samples lost outside the outages", r["lost_outside_outages"], "0", r["lost_outside_outages"] == 0),
        ("samples lost in router outages (expected)", r["lost_in_router_outages"], "-", None),
        ("bad messages counted vs sent", f"{r['bad_counted']} / {r['bad_sent']}", "equal", r["bad_counted"] == r["bad_sent"]),
        ("errors while handling a message (monitor)", r["monitor_errors"], "0", r["monitor_errors"] == 0),
        ("plant fail-safes outside the faults (spurious)", r.get("plant_failsafes_outside_faults"), "0",
         r.get("plant_failsafes_outside_faults") == 0),
        ("plant watchdog passes after a stall of its own loop (more than a batch + 50 ms late)",
         r.get("plant_stalled_passes"), "-", None),
        ("after a heartbeat-silence fail-safe: heartbeats that came in the pass ending it / that never came",
         " / ".join(map(str, r.get("silence_beats") or ["-", "-"])), "-", None),
        ("longest interval between two heartbeats the monitor sent (its sender's scheduling)",
         "-" if r.get("heartbeat_longest_gap_s") is None else f"{r['heartbeat_longest_gap_s'] * 1e3:.0f} ms",
         "< 150 ms (heartbeat_timeout)", None if r.get("heartbeat_longest_gap_s") is None else r["heartbeat_longest_gap_s"] < 0.15),
        ("plant fail-safes caused by a slow subscriber", r["failsafes_during_slow_subscriber"], "0",
         r["failsafes_during_slow_subscriber"] == 0),
        ("recording segments verified", f"{r['segments_verified']} / {r['segments']}", "all but the killed ones", None),
    ]
    ins = r.get("insider")
    if ins:
        ifs = ins["impostor_failsafe_ms"]
        served = ins["flood_served_min"]
        rows += [
            ("impostor monitor (stolen credentials): its commands applied / sent",
             f"{ins['impostor_commands_applied']} / {ins['impostor_commands_sent']}", "0", ins["impostor_commands_applied"] == 0),
            ("fail-safe after a second live monitor, max (n)", f"{mx(ifs):.0f} ms ({len(ifs)})", "<= 200 ms",
             (mx(ifs) <= 200) if ifs else None),
            ("plant alarms raised by the impostor (rounds)", f"{ins['impostor_alarms']} ({len(ins['impostor_rounds'])})",
             ">= 1 per round", ins["impostor_alarms"] >= len(ins["impostor_rounds"]) if ins["impostor_rounds"] else None),
            ("field lies on the real stream (jump in slack, t_ns, t_sim, period) suspect / sent",
             f"{ins['lies_suspect']} / {ins['lies_sent']}", "equal", ins["lies_suspect"] == ins["lies_sent"]),
            ("real samples rejected or lost because of a field lie", ins["real_samples_rejected_by_lies"], "0",
             ins["real_samples_rejected_by_lies"] == 0),
            ("mode lies suspect / sent (plausible: met a command to adverse); real samples rejected because of one",
             f"{ins['mode_lies_suspect']} / {ins['mode_lies_sent']} ({ins['mode_lies_plausible']}); "
             f"{ins['real_samples_rejected_by_mode_lies']}", "suspect + plausible >= sent; 0",
             (ins["mode_lies_suspect"] + ins["mode_lies_plausible"] >= ins["mode_lies_sent"]
              and ins["real_samples_rejected_by_mode_lies"] == 0) if ins["mode_lies_sent"] else None),
            ("real samples displaced by a lie that took their sequence number first (the rest of the message kept)",
             ins["real_samples_displaced_by_lies"], "-", None),
            ("foreign-id flood: streams adopted / real stream ended", f"{ins['flood_streams_adopted']} / {ins['flood_stream_ends']}",
             "0 / 0", ins["flood_streams_adopted"] == 0 and ins["flood_stream_ends"] == 0),
            ("foreign-id flood: real samples served (min share) / lost",
             f"{served if served is not None else float('nan'):.3f} / {ins['flood_lost']}", ">= 0.99 / 0",
             (served >= 0.99 and ins["flood_lost"] == 0) if served is not None else None),
            ("foreign-id flood: plant fail-safes", ins["flood_plant_failsafes"], "0", ins["flood_plant_failsafes"] == 0),
        ]
    for role in ("monitor", "plant", "router"):
        if role in mem:
            g = r["memory_growth_within_a_process_mb"].get(role)
            rows.append((f"memory {role}: start / end / max (largest growth in one process)",
                         f"{mem[role]['start_mb']:.0f} / {mem[role]['end_mb']:.0f} / {mem[role]['max_mb']:.0f} MB "
                         f"({g if g is not None else float('nan'):+.0f} MB)", "flat", None))
    return rows
