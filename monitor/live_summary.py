"""What the live monitor says about itself: its recorder and the recording's properties, the status
line every `status_every` s, and the human summary at the end (`human_summary`, `summaries_of`)."""
from __future__ import annotations

import collections
import time
from pathlib import Path

import numpy as np

from ..core import config
from ..core.constants import WARMING
from .chains import chain_text
from .stream_guard import BAD


def make_recorder(a, segment_s, roots, name):
    """One recorder (one stream, one recording) for every thruster of this process; the blueprint has a
    tab per thruster root."""
    from .recording import Recorder, default_blueprint
    bp = default_blueprint(roots)
    if a.rerun:
        return Recorder(a.rerun, "save", recording_id=None, prefix="", segment_s=segment_s, blueprint=bp, name=name)
    if a.rerun_spawn:
        return Recorder("", "spawn", blueprint=bp, name=name)
    if a.rerun_connect:
        return Recorder(a.rerun_connect, "connect", blueprint=bp, name=name)
    return None


def recording_properties(a, mon, names, sid) -> dict:
    """The recording's properties: the run (what the caller says, e.g. condition, sea, seed, plus the
    vessel, thrusters, strategy, decimation), the model (path relative to the working directory, its
    manifest's name and feature set) and the software versions."""
    import platform
    import socket
    import sys

    import rerun
    import xgboost

    from ..core import __version__
    man = mon.manifest or {}
    run_props = dict(getattr(a, "recording_property", None) or [])
    run_props.update({"vessel": a.vessel, "thrusters": ",".join(names), "strategy": a.strategy,
                      "recorded_every_k_samples": mon.log_every, "sample_rate_hz": mon.rate,
                      "monitor_incarnation": sid, "host": socket.gethostname(),
                      "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())})
    model = {"path": config.shown(mon.model_path), "sha256": config.file_digest(mon.model_path),
             "name": man.get("name") or Path(mon.model_path).stem,
             "variant": mon.settings.variant, "kind": man.get("model_kind", "states"),
             "features": ",".join(mon.settings.feature_names)}
    if a.strategy == "horizon" and getattr(a, "trigger_model", None):
        model["trigger"] = config.shown(a.trigger_model)
    if mon.chains is not None:    # the model follows the stream (an event marks an MRU dropout)
        model["chosen"] = chain_text(mon.chains)
    software = {"propvent": __version__, "rerun_sdk": rerun.__version__, "python": platform.python_version(),
                "xgboost": xgboost.__version__, "numpy": np.__version__, "platform": sys.platform}
    return {"run": run_props, "model": model, "software": software}


def status_line(mons, since, prev) -> str:
    if not mons:
        return "status: no thruster discovered yet"
    samples = sum(m.counts["samples"] for m in mons)
    rate = (samples - prev) / max(1e-9, since)
    sc = [sum(m.state_counts[s] for m in mons) for s in range(6)]
    tot = max(1, sum(sc))
    mons[0]._flush_latency()
    lat = mons[0].latency
    bad = sum(m.counts[k] for m in mons for k in BAD)
    return (f"status: {rate:.0f} samples/s, states " + " ".join(f"{s}:{100 * sc[s] / tot:.0f}%" for s in range(1, 5))
            + (f" warming up:{100 * sc[WARMING] / tot:.0f}%" if sc[WARMING] else "")
            + f", {sum(m.switches for m in mons)} switches, {sum(m.counts['commands'] for m in mons)} commands, "
            f"latency p50 {lat.percentile(50):.0f} us p99 {lat.percentile(99):.0f} us, "
            f"{sum(m.counts['lost'] for m in mons)} lost, {bad} bad, "
            f"streams {sum(m.plant_sid is not None for m in mons)}/{len(mons)} live"
            + ("" if mons[0].chains is None else ", model " + models_in_use(mons)))


def models_in_use(mons) -> str:
    """The models the thrusters run now, with how many (the model follows each stream)."""
    used = collections.Counter(f"{Path(m.model_path).stem} ({'MRU' if m.chain == 'mru' else 'drive only'})"
                               for m in mons if m.plant_sid is not None)
    return ", ".join(f"{k}" + (f" x{n}" if len(mons) > 1 else "") for k, n in used.items()) or "none yet (no stream)"


MRU_NOTE = "the stream carries the MRU channel; the drive-only model decides until it is warm"


def warmup_note(s: dict) -> str:
    """How the summary's accuracy counted the warm-up (issue 19)."""
    w = s.get("warmup_samples_with_truth") or 0
    return f" ({w} in warm-up, counted as no decision: right where the truth is 1 or 4)" if w else ""


def human_summary(s: dict) -> str:
    c = s["counts"]
    acc = s.get("accuracy_vs_truth")
    lat = s["latency_us"]
    bad = {k: c[k] for k in BAD if c.get(k)}
    lines = [
        "propvent monitor summary",
        f"  samples      {c['samples']} accepted, {c['lost']} lost ({c['gaps']} gaps), {c['streams']} stream(s), "
        f"{c['stream_ends']} ended",
        f"  bad input    {sum(bad.values())} skipped" + (" (" + ", ".join(f"{k} {v}" for k, v in bad.items()) + ")" if bad else ""),
        f"  accuracy     {acc:.3f} over {s['samples_with_truth']} samples with truth from the first sample"
        f"{warmup_note(s)}" if acc is not None else
        "  accuracy     n/a (no truth received)",
        *([f"  model        {Path(s['model']).name}"
           + (f" ({MRU_NOTE if s['model_chain'] == 'mru' else 'drive only: no MRU channel'}"
              + (f"; {c['mru_dropouts']} MRU dropout(s)" if c.get("mru_dropouts") else "")
              + (f", {c['mru_returns']} return(s)" if c.get("mru_returns") else "") + ")"
              if s.get("model_chain") else "")] if s.get("model") else []),
        f"  switches     {s['switches']} to adverse, {s['ineffective_switches']} ineffective; {c['commands']} commands "
        f"({c['resends']} re-sent)",
        f"  latency      p50 {lat['p50']:.0f} us, p99 {lat['p99']:.0f} us (sample's scheduled time to the output)",
        f"  compute      {s['compute_us_per_sample']:.1f} us/sample ({s['classifier_backend']} classifier), "
        f"CPU {s.get('cpu_percent', float('nan')):.0f} %",
    ]
    if s.get("recording"):
        lines.append(f"  recording    {s['recording']}  (propvent review {s['recording']} --summary)")
    return "\n".join(lines)


def summaries_of(summary: dict, names) -> list[dict]:
    """Per-thruster summaries of a run's summary (one thruster: the summary itself)."""
    return [summary["thrusters"][n] for n in names] if "thrusters" in summary else [summary]
