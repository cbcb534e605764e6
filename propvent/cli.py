"""`propvent`: one console script, one registry of subcommands (COMMANDS below).

Every subcommand is one entry: its help line, the function that adds its options (all in
propvent/options.py, with units and defaults in every help text, numbers checked as they are
parsed), and the function that runs it ("module:function", imported only when that command runs,
so each command starts quickly and pulls in only what it uses).
"""
from __future__ import annotations

import argparse
import importlib
import math
import os
import sys

from propvent import __version__
from propvent import options
from propvent.options import SEAS

# name: (help, options, "module:function" run with the parsed arguments)
COMMANDS = {
    "demo": ("plant + monitor over Zenoh in closed loop, Rerun recording, summary", options.demo, "propvent.demo:main"),
    "sim": ("real-time plant: publishes motor samples over Zenoh, obeys switch commands", options.sim, "propvent.cli:run_sim"),
    "monitor": ("live monitor: classify every sample, switch, log to Rerun", options.monitor, "propvent.monitor.live:main"),
    "router": ("the Zenoh router the others connect to: user/password authentication, access control "
               "(--write-zenohd: the same as a zenohd config)", options.router, "propvent.router:main"),
    "watch": ("the observer: live states, commands, plant modes and fail-safes, one line each", options.watch,
              "propvent.watch:main"),
    "review": ("open a Rerun recording (--web: in a browser, for a machine without a display), or --summary to print "
               "what it holds and its events", options.review, "propvent.monitor.review:cmd_review"),
    "dataset": ("batch-generate Parquet datasets", options.dataset, "propvent.cli:run_dataset"),
    "tune": ("POA/PSO/GA/TPE/random hyperparameter search (Optuna trial store)", options.tune, "propvent.training.tune:tune_main"),
    "train": ("fit and save a model with its manifest", options.train, "propvent.training.tune:train_main"),
    "evaluate": ("paper tables, honest splits, leave-one-condition-out, any sea state", options.evaluate, "propvent.training.evaluate:main"),
    "control-eval": ("closed-loop comparison of switching strategies on the batch plant", options.control_eval,
                     "propvent.training.control_eval:main"),
    "drill": ("fault drill: floods, forged commands, kill -9 and restarts of plant, monitor and router", options.drill,
              "propvent.drill:main"),
    "credentials": ("write users, the router's password file and access control, and one client config per identity "
                    "(per-monitor users bound to their thrusters): docs/security.md", options.credentials,
                    "propvent.cli:run_credentials"),
    "bench": ("latency benchmark: simulator + monitor processes vs a bare Zenoh echo", options.bench, "propvent.bench:main"),
    "bench-plant": ("batch simulator speed (all conditions, no I/O)", options.bench_plant, "propvent.bench_plant:main"),
    "bench-publisher": ("real-time publisher vs a plain subscriber: gaps, rate, lateness", options.bench_publisher,
                        "propvent.bench_plant:soak_main"),
}


class _Formatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Defaults shown after every help text (unless the text already says it); descriptions keep
    their line breaks."""

    def _get_help_string(self, action):
        if action.default is None or "default" in (action.help or "") or action.default is argparse.SUPPRESS:
            return action.help
        return super()._get_help_string(action)


def build_parser() -> argparse.ArgumentParser:
    from propvent.core import config
    rt = config.load("runtime.toml")
    ap = argparse.ArgumentParser(prog="propvent", formatter_class=_Formatter,
                                 description="Real-time identification and prediction of propeller ventilation "
                                             "from motor current and speed.\n\nStart with `propvent demo`.")
    ap.add_argument("--version", action="version", version=f"propvent {__version__}")
    ap.add_argument("--configs", default=None, metavar="DIR",
                    help="folder of config files overriding the packaged configs/ (sets PROPVENT_CONFIGS)")
    sub = ap.add_subparsers(dest="cmd", metavar="COMMAND")
    for name, (help_, add, run) in COMMANDS.items():
        p = sub.add_parser(name, help=help_, description=help_, formatter_class=_Formatter)
        add(p, rt)
        p.set_defaults(run=run)
    return ap


def run_sim(a) -> int:
    from propvent.core import conditions, config
    from propvent.plant_sim import publisher
    if a.listen is None and a.connect is None:
        a.listen = config.load("runtime.toml")["zenoh"]["default_endpoint"]
    return publisher.main(a, config.plant_params(), conditions.parse(a.condition)[0])


def run_credentials(a) -> int:
    import json
    from pathlib import Path
    from propvent.core import net
    d = Path(a.dir)
    if d.exists() and (not d.is_dir() or any(d.iterdir())):
        raise ValueError(f"{d} exists and is not an empty folder: credentials are only written into a new one")
    out = net.make_credentials(d, base_config=a.zenoh_config, monitors=a.monitor, vessel=a.vessel, prefix=a.prefix)
    users = json.loads(Path(out["identities"]).read_text())["users"]
    print(f"credentials in {d} (0700; every file 0600):")
    print(f"  router: dictionary {out['dictionary']}, access control {out['acl']}")
    for user, ident in users.items():
        th = ident["thrusters"] if ident["thrusters"] == "*" else ",".join(ident["thrusters"])
        print(f"  {user:10s} {ident['role']:8s} thrusters {th:20s} --zenoh-config {out[user]}")
    print(f"  index: {out['identities']}")
    return 0


def run_dataset(a) -> int:
    from propvent.core import conditions, config
    from propvent.plant_sim.dataset import write_dataset
    conds = conditions.parse(a.conditions)
    for sea in (SEAS if a.sea == "both" else (a.sea,)):
        m = write_dataset(a.out, config.plant_params(), conds, a.duration, a.rate, sea, a.seed, jobs=a.jobs)
        print(f"{sea}: wrote {len(conds)} conditions x {a.duration:g} s at {a.rate:g} Hz to {a.out} "
              f"(simulated {m['realtime_factor']:.0f}x real time in {m['simulate_wall_s']:.1f} s)")
        for e in m["conditions"]:
            sh = " ".join(f"{k}:{v:.3f}" for k, v in e["state_share"].items())
            print(f"  cond {e['no']:>2}  category {e['category']}  states {sh}")
    return 0


def pin_cpu() -> None:
    """PROPVENT_CPU=N pins this process to core N before Zenoh, XGBoost or Rerun start threads (bench)."""
    cpu = os.environ.get("PROPVENT_CPU")
    if cpu is not None and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {int(c) for c in cpu.split(",")})


def _configs_flag(argv: list[str]) -> None:
    """--configs DIR takes effect before any config is read (and in the processes this one starts)."""
    for i, arg in enumerate(argv):
        if arg == "--configs" and i + 1 < len(argv):
            os.environ["PROPVENT_CONFIGS"] = argv[i + 1]
        elif arg.startswith("--configs="):
            os.environ["PROPVENT_CONFIGS"] = arg.split("=", 1)[1]
        elif not arg.startswith("-"):
            break


def main(argv=None) -> int:
    pin_cpu()
    argv = sys.argv[1:] if argv is None else list(argv)
    _configs_flag(argv)
    try:
        if os.environ.get("PROPVENT_CONFIGS"):
            from propvent.core import config
            config.check_configs_dir(os.environ["PROPVENT_CONFIGS"])
        ap = build_parser()
    except (FileNotFoundError, ValueError) as e:
        print(f"propvent: error: {e}", file=sys.stderr)
        return 2
    args = ap.parse_args(argv)
    if not args.cmd:
        ap.print_help()
        return 0
    if getattr(args, "wait_forever", False) or getattr(args, "connect_retry", None) is not None:
        from propvent.core import net
        net.set_connect_retry(math.inf if args.wait_forever else args.connect_retry)
    module, func = args.run.split(":")
    try:
        return getattr(importlib.import_module(module), func)(args) or 0
    except (FileNotFoundError, ValueError, ConnectionError) as e:
        print(f"propvent {args.cmd}: error: {e}", file=sys.stderr)
        return 2
    except Exception as e:
        if type(e).__name__ != "ZError":      # zenoh.ZError (a key or config Zenoh refused): one line, no traceback
            raise
        print(f"propvent {args.cmd}: error: Zenoh refused it: {str(e).splitlines()[0][:300]}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
