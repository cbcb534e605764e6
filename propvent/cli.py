"""`propvent` command line: one console script, one subcommand per job. Imports are lazy so each
command starts quickly and pulls in only what it uses."""
from __future__ import annotations

import argparse
import sys


def _runtime():
    from propvent import config
    return config.load("runtime.toml")


def _add_zenoh(p, rt):
    p.add_argument("--vessel", default=rt["topics"]["vessel"])
    p.add_argument("--thruster", default=rt["topics"]["thruster"])
    p.add_argument("--prefix", default=rt["topics"]["prefix"], help=argparse.SUPPRESS)
    p.add_argument("--zenoh-config", default=None, help="Zenoh JSON5 config (default configs/zenoh.json5)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--listen", default=None, help="endpoint to listen on, e.g. tcp/127.0.0.1:7447")
    g.add_argument("--connect", default=None, help="endpoint to connect to")


def _sea(p):
    p.add_argument("--sea", choices=("regular", "irregular"), default="regular")
    p.add_argument("--seed", type=int, default=0)


def cmd_sim(a):
    from plant_sim import publisher
    from propvent import config
    conds = config.parse_conditions(a.condition)
    if len(conds) != 1:
        raise SystemExit("propvent sim: --condition takes one condition (a Table 1 number or wind=,period=,hs=)")
    if a.listen is None and a.connect is None:
        a.listen = _runtime()["zenoh"]["default_endpoint"]
    return publisher.main(a, config.plant_params(), conds[0])


def cmd_dataset(a):
    from plant_sim.dataset import write_dataset
    from propvent import config
    conds = config.parse_conditions(a.conditions)
    for sea in (("regular", "irregular") if a.sea == "both" else (a.sea,)):
        m = write_dataset(a.out, config.plant_params(), conds, a.duration, a.rate, sea, a.seed, jobs=a.jobs)
        print(f"{sea}: wrote {len(conds)} conditions x {a.duration:g} s at {a.rate:g} Hz to {a.out} "
              f"(simulated {m['realtime_factor']:.0f}x real time in {m['simulate_wall_s']:.1f} s)")
        for e in m["conditions"]:
            sh = " ".join(f"{k}:{v:.3f}" for k, v in e["state_share"].items())
            print(f"  cond {e['no']:>2}  category {e['category']}  states {sh}")
    return 0


def cmd_bench_plant(a):
    from plant_sim.bench import main
    return main(a)


def cmd_bench_publisher(a):
    from plant_sim.bench import soak_main
    return soak_main(a)


def build_parser(argv=None):
    rt = _runtime()
    ap = argparse.ArgumentParser(prog="propvent", description=__doc__)
    sub = ap.add_subparsers(dest="cmd", required=True)

    p = sub.add_parser("sim", help="real-time plant publisher over Zenoh")
    p.add_argument("--condition", default="26", help="Table 1 number, or wind=W,period=T,hs=H")
    p.add_argument("--rate", type=float, default=rt["publisher"]["rate"], help="samples per second")
    p.add_argument("--duration", type=float, default=None, help="seconds (default: until Ctrl-C)")
    p.add_argument("--batch", type=int, default=rt["publisher"]["batch"], help="samples per message")
    p.add_argument("--max-command-age", type=float, default=rt["publisher"]["max_command_age"])
    p.add_argument("--thrusters", type=int, default=1, help="K thrusters in this process (pod1..podK)")
    p.add_argument("--wait-monitor", type=float, default=0.0, metavar="S",
                   help="wait up to S s for a monitor's liveliness token before publishing")
    _sea(p)
    _add_zenoh(p, rt)
    p.set_defaults(func=cmd_sim)

    p = sub.add_parser("dataset", help="batch-generate Parquet datasets")
    p.add_argument("--out", required=True)
    p.add_argument("--conditions", default="all", help="all | 1,5,26 | wind=W,period=T,hs=H")
    p.add_argument("--duration", type=float, default=600.0)
    p.add_argument("--rate", type=float, default=1000.0)
    p.add_argument("--sea", choices=("regular", "irregular", "both"), default="regular")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--jobs", type=int, default=2, help="processes the conditions are split over (same samples)")
    p.set_defaults(func=cmd_dataset)

    p = sub.add_parser("bench-plant", help="batch simulator speed (all conditions, no I/O)")
    p.add_argument("--duration", type=float, default=600.0)
    p.add_argument("--rate", type=float, default=1000.0)
    p.add_argument("--jobs", type=int, default=2, help="processes the conditions are split over")
    _sea(p)
    p.set_defaults(func=cmd_bench_plant)

    p = sub.add_parser("bench-publisher", help="real-time publisher vs a plain subscriber: gaps, rate, lateness")
    p.add_argument("--condition", default="3")
    p.add_argument("--rate", type=float, default=1000.0)
    p.add_argument("--duration", type=float, default=600.0)
    p.set_defaults(func=cmd_bench_publisher)

    # subcommands defined next to their code; a module is imported only when one of its commands runs
    wanted = {EXTRA[c][0] for c in (argv or []) if c in EXTRA}
    done = set()
    for name, (module, help_) in EXTRA.items():
        if module in wanted:
            if module not in done:
                __import__(module, fromlist=["add_parser"]).add_parser(sub, rt)
                done.add(module)
        else:
            sub.add_parser(name, help=help_, add_help=False)
    return ap


# command -> (module providing add_parser(subparsers, runtime_config), one-line help)
EXTRA: dict[str, tuple[str, str]] = {
    "tune": ("training.tune", "POA/PSO/GA/TPE/random hyperparameter search (Optuna trial store)"),
    "train": ("training.tune", "fit and save a model with its manifest"),
    "review": ("monitor.recording", "open a Rerun recording, or --summary to print what it holds"),
    "monitor": ("monitor.live", "live monitor: classify every sample, switch, log to Rerun"),
    "demo": ("propvent.demo", "plant + monitor over Zenoh in closed loop, Rerun recording, summary"),
    "bench": ("propvent.bench", "latency benchmark: simulator + monitor processes vs a bare Zenoh echo"),
    "evaluate": ("training.evaluate", "paper tables, honest splits, LOCO, any sea state"),
    "control-eval": ("training.control_eval", "closed-loop comparison of switching strategies on the batch plant"),
}


def _pin_cpu():
    """PROPVENT_CPU=N pins this process to core N before Zenoh, XGBoost or Rerun start threads (bench)."""
    import os
    cpu = os.environ.get("PROPVENT_CPU")
    if cpu is not None and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {int(c) for c in cpu.split(",")})


def main(argv=None):
    _pin_cpu()
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser(argv).parse_args(argv)
    try:
        return args.func(args) or 0
    except (FileNotFoundError, ValueError, ConnectionError) as e:
        print(f"propvent {args.cmd}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
