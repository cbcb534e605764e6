"""`propvent demo`: the plant and the monitor as separate processes over Zenoh on loopback, with
authentication and access control on.

Before it starts anything the demo checks its arguments and loads the model (a bad one fails within
seconds, exit code 2). It then writes throw-away credentials (propvent.core.net.make_credentials: random
passwords for the users monitor, plant and observer, files 0600 in a fresh 0700 folder), hosts a
Zenoh router on `--listen` that authenticates every client and enforces configs/acl.json5 (only the
monitor may command the drive, only the plant may publish samples), and starts the monitor and the
plant with their own credentials. Any other client can watch with the observer's config, printed at
start (docs/security.md). The plant runs for `--duration`; the monitor, a service, is then stopped
with SIGINT and flushes its recording. Ctrl-C stops both cleanly and the summary is still printed.
"""
from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from propvent.core import config, net, realtime
from propvent.monitor.live_summary import warmup_note


def propvent_cmd(*args):
    """argv running a propvent subcommand with this interpreter (a separate process)."""
    return [sys.executable, "-m", "propvent.cli", *args]


MODEL_WHY = {"mru": ": the stream carries the MRU channel", "drive": ": drive only, no MRU channel",
             "dropout": ": drive only after an MRU dropout"}


def _summary_text(mon: dict, sim: dict, rrd, rate_hz: float | None = None, load=None) -> str:
    c = mon["counts"]
    acc = mon.get("accuracy_vs_truth")
    lat = mon["latency_us"]
    lines = [
        "propvent demo summary",
        f"  samples           {c['samples']} received, {c['lost']} lost ({c['gaps']} gaps), {mon.get('bad', 0)} bad messages skipped",
        f"  accuracy vs truth {acc:.3f} over {mon['samples_with_truth']} samples from the first{warmup_note(mon)}"
        if acc is not None else
        "  accuracy vs truth n/a (no truth received)",
        f"  switches          {mon['switches']} to adverse, {mon['ineffective_switches']} ineffective "
        f"(adverse episodes without full ventilation)",
        f"  latency           p50 {lat['p50']:.0f} us, p99 {lat['p99']:.0f} us (sample's scheduled time to the monitor's output)",
        f"  monitor compute   {mon['compute_us_per_sample']:.1f} us/sample ({mon['classifier_backend']} classifier, "
        f"model {Path(mon.get('model') or '?').stem}"
        f"{MODEL_WHY.get('dropout' if c.get('mru_dropouts') else mon.get('model_chain'), '')})",
        f"  plant             {sim.get('samples', '?')} samples published, lateness p50 {sim.get('lateness_us_p50', 0):.0f} us, "
        f"{sim.get('commands_applied', 0)} commands applied, {sim.get('commands_rejected', 0)} rejected, "
        f"{sim.get('failsafes', 0)} fail-safes",
    ]
    if rrd:
        lines.append(f"  recording         {rrd}  (propvent review {rrd} --summary)")
    rate_hz = rate_hz or config.load("runtime.toml")["publisher"]["rate"]
    lines.append(f"  real time         {realtime.verdict(realtime.plant_evidence(sim, rate_hz), load)}")
    return "\n".join(lines)


def _read_json(path: Path) -> dict:
    """A child's --summary-json file ({} if it never wrote one)."""
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return {}


def check_model(model, strategy: str = "predict", trigger_model=None, duration: float | None = None,
                say=None) -> tuple[Path, list[str]]:
    """Load the model now (manifest, pipeline settings, the booster), and for the horizon strategy its
    trigger model: ValueError / FileNotFoundError with one line naming the file, before anything is
    started. Returns the model's path and the monitor arguments that name it and the trigger. Neither
    given: the monitor's model follows the stream (propvent.monitor.chains.stream_chains, both checked here), no
    arguments; unless the run (`duration` s) is not longer than the MRU model's warm-up (12.5 s: the
    forecaster's 12 s of MRU history), where it would decide nothing: then the drive-only model, and `say`
    tells why."""
    from propvent.chain.classifier import Classifier
    from propvent.chain.model_file import check_trigger, load_model, settings_for, shipped_name
    if model is None and trigger_model is None:
        from propvent.monitor.chains import stream_chains
        chains = stream_chains(strategy, 1)
        warm = chains["mru"].settings.warmup_seconds
        if duration is None or duration > warm:
            return chains["drive"].model_path, []
        model = chains["drive"].model_path
        if say:
            say(f"demo: {duration:g} s is within the MRU model's {warm:.1f} s warm-up, so the monitor runs the "
                f"drive-only model {config.shown(model)} (--duration {int(warm) + 60} or more: the model follows the stream)")
    _, manifest, path = load_model(config.model_path(model))
    if strategy != "horizon":
        return path, ["--model", str(path)]
    settings = settings_for(manifest)
    tpath = config.model_path(trigger_model or shipped_name("horizon", settings.variant))
    Classifier(check_trigger(tpath, settings)[0])     # the trigger's classifier is built as the monitor will
    return path, ["--model", str(path), "--trigger-model", str(tpath)]


def main(a) -> int:
    rt = config.load("runtime.toml")
    endpoint = net.check_loopback(a.listen or rt["zenoh"]["default_endpoint"])   # the demo stays on this machine
    model, trigger_args = check_model(a.model, a.strategy, a.trigger_model, a.duration, lambda t: print(t, flush=True))
    if a.zenoh_config:
        net.zenoh_config(a.zenoh_config)   # a broken config fails here, not in a child process
    rrd = a.rerun
    Path(rrd).parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="propvent-demo-"))
    try:                   # the throw-away credentials die with the demo (docs/security.md)
        return _run(a, rt, endpoint, model, trigger_args, rrd, work)
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _run(a, rt, endpoint, model, trigger_args, rrd, work: Path) -> int:
    creds = net.make_credentials(work / "credentials", base_config=a.zenoh_config)
    prefix = rt["topics"]["prefix"]
    try:
        router = net.open_session(conf=net.router_config(endpoint, creds["dictionary"], prefix, a.zenoh_config, creds["acl"]))
    except Exception as e:
        print(f"propvent demo: error: {e} (is another demo running?)", file=sys.stderr)
        return 2
    summary_file, sim_file = work / "monitor.json", work / "sim.json"
    common = ["--connect", endpoint, "--vessel", a.vessel, "--thruster", a.thruster]
    props = [f"condition={a.condition}", f"sea={a.sea}", f"seed={a.seed}", f"duration_s={a.duration:g}",
             "plant=simulated (propvent sim)", "source=propvent demo"]   # stored with the recording
    mon = subprocess.Popen(propvent_cmd("monitor", "--strategy", a.strategy, *trigger_args, "--rerun", rrd,
                                        "--rerun-decimate", str(a.rerun_decimate),
                                        "--summary-json", str(summary_file), "--zenoh-config", creds["monitor"], *common,
                                        *(x for prop in props for x in ("--recording-property", prop))),
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    sim = subprocess.Popen(propvent_cmd("sim", "--condition", a.condition, "--duration", str(a.duration), "--sea", a.sea,
                                        "--seed", str(a.seed), "--wait-monitor", "60", "--summary-json", str(sim_file),
                                        "--zenoh-config", creds["plant"], *common),
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    print(f"propvent demo: plant (condition {a.condition}, {a.sea} sea) and monitor ({a.strategy}) "
          f"on {endpoint} for {a.duration:g} s; recording {rrd}; Ctrl-C stops both.\n"
          f"  authentication and access control on; watch with: --connect {endpoint} --zenoh-config {creds['observer']}",
          flush=True)
    interrupted = False

    def forward(*_):
        nonlocal interrupted
        interrupted = True
        for p in (sim, mon):
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
    old = signal.signal(signal.SIGINT, forward)
    signal.signal(signal.SIGTERM, forward)
    try:
        try:
            sim_out, sim_err = sim.communicate(timeout=a.duration + 120)
        except subprocess.TimeoutExpired:
            forward()
            sim_out, sim_err = sim.communicate(timeout=30)
        time.sleep(0.5)                    # the last samples and truth reach the monitor
        if mon.poll() is None:
            mon.send_signal(signal.SIGINT)   # the monitor is a service: it stops on a signal
        try:
            mon_out, mon_err = mon.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            mon.kill()
            mon_out, mon_err = mon.communicate()
    finally:
        signal.signal(signal.SIGINT, old)
        router.close()
    sim_stats = _read_json(sim_file).get("sim", {})
    mon_stats = _read_json(summary_file)
    if not mon_stats:
        print("propvent demo: the monitor did not report; its log:\n" + mon_err[-3000:], file=sys.stderr)
        return 1
    if sim.returncode not in (0, None) and not interrupted:
        print("propvent demo: the simulator failed:\n" + sim_err[-3000:], file=sys.stderr)
    load = realtime.load_average()
    print(_summary_text(mon_stats, sim_stats, mon_stats.get("recording") or rrd, load=load))
    if a.json:
        config.write_json(a.json, {"monitor": mon_stats, "sim": sim_stats, "load_average": load,
                                   "not_real_time": realtime.plant_evidence(sim_stats, rt["publisher"]["rate"])})
    return 0 if mon.returncode == 0 else 1

