"""Every subcommand's options (propvent/cli.py registers them): units and defaults in every help
text, numbers checked as they are parsed (a rate, duration or count that is zero, negative or not a
number is refused with a one-line message and exit code 2), the option groups several commands share."""
from __future__ import annotations

import argparse
import math

SEAS = ("regular", "irregular")
STRATEGIES_LIVE = ("predict", "horizon", "identify", "observer")
STRATEGY_HELP = ("predict: switch on states 2-3 (the paper); horizon: on p(full within H s) from the trigger model; "
                 "identify: on any ventilation; observer: Smogeli's load-torque observer")


# --- argument types: checked at parse time, one line on error --------------------------------

def _number(kind, lowest: float, strict: bool):
    """An argparse type: `kind` ('1.5' -> float, '3' -> int), finite, > lowest (strict) or >= lowest."""
    what = "a number" if kind is float else "a whole number"
    bound = (f"> {lowest:g}" if strict else f">= {lowest:g}") if kind is float else f">= {int(lowest) + strict}"

    def check(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {what}") from None
        if not (math.isfinite(v) and (v > lowest if strict else v >= lowest)):
            raise argparse.ArgumentTypeError(f"{text!r} must be {'a finite number ' if kind is float else ''}{bound}")
        return v
    check.__name__ = f"{'positive' if strict else 'nonneg'}_{kind.__name__}"
    return check


positive_float = _number(float, 0.0, strict=True)
nonneg_float = _number(float, 0.0, strict=False)
positive_int = _number(int, 0, strict=True)
nonneg_int = _number(int, 0, strict=False)


def key_value(text: str) -> tuple[str, str]:
    """'condition=12' -> ('condition', '12'); the value may hold '=' and ',' (wind=20,period=12,hs=5)."""
    key, sep, value = text.partition("=")
    key = key.strip()
    if not sep or not key or not key.replace("_", "").replace("-", "").isalnum():
        raise argparse.ArgumentTypeError(f"{text!r}: expected KEY=VALUE with a word as KEY (condition=12)")
    return key, value.strip()


def positive_list(kind):
    """Comma-separated positive numbers ('1,4,16'; '' for none); returned as the text, checked here."""
    def check(text: str) -> str:
        for part in text.split(","):
            if part.strip() or text.strip():
                kind(part.strip())
        return text
    return check


def key_chunk(text: str) -> str:
    """One key-expression chunk for --match ('*', 'pod1$*'): no '/', as long as a thruster name at most."""
    from propvent.core import wire
    if not text or "/" in text or len(text) > wire.MAX_NAME or not text.isprintable() or " " in text:
        raise argparse.ArgumentTypeError(f"{text!r}: one key-expression chunk ('*', 'pod$*'), without '/'")
    return text


def thruster_name(text: str) -> str:
    """One thruster name (one key-expression chunk, wire.valid_thruster_name): 'po/d*' is refused here,
    in one line, not by Zenoh with a traceback."""
    from propvent.core import wire
    if not wire.valid_thruster_name(text):
        raise argparse.ArgumentTypeError(f"{text!r}: a thruster name is 1-{wire.MAX_NAME} printable characters "
                                         "without '/', '*', '$', '?', '#' or spaces (pod1)")
    return text


def batch_size(text: str) -> int:
    """Samples per motor message: 1 .. configs/runtime.toml [wire] max_batch (what a receiver accepts)."""
    from propvent.core import wire
    v = positive_int(text)
    if v > wire.MAX_BATCH:
        raise argparse.ArgumentTypeError(f"{text!r}: at most {wire.MAX_BATCH} samples per message "
                                         "(configs/runtime.toml [wire] max_batch)")
    return v


def thruster_list(text: str) -> list[str]:
    """'pod1,pod2': distinct names usable as one key-expression chunk (no '/', '*', '$', '?', '#')."""
    from propvent.core import wire
    names = [n.strip() for n in text.split(",")]
    for n in names:
        if not wire.valid_thruster_name(n):
            raise argparse.ArgumentTypeError(f"{text!r}: thruster names are comma-separated words (pod1,pod2)")
    if len(set(names)) != len(names):
        raise argparse.ArgumentTypeError(f"{text!r}: a thruster is named twice")
    return names


def condition_spec(many: bool):
    """A condition string checked now ('3', 'all', '1,5,26', 'wind=20,period=12,hs=5.25')."""
    def check(text: str) -> str:
        from propvent.core import conditions
        try:
            conds = conditions.parse(text)
        except ValueError as e:
            raise argparse.ArgumentTypeError(str(e)) from None
        if not many and len(conds) != 1:
            raise argparse.ArgumentTypeError(f"{text!r}: one condition (a Table 1 number or wind=W,period=T,hs=H)")
        return text
    return check


# --- shared option groups ----------------------------------------------------------------------

def _zenoh(p, rt, *, endpoint_help="(default: connect to {ep})"):
    p.add_argument("--vessel", default=rt["topics"]["vessel"], help="vessel name in the key expressions")
    p.add_argument("--thruster", type=thruster_name, default=rt["topics"]["thruster"],
                   help="thruster name (with --thrusters K > 1: <name>1..<name>K)")
    p.add_argument("--prefix", default=rt["topics"]["prefix"], help=argparse.SUPPRESS)
    p.add_argument("--zenoh-config", default=None, metavar="FILE.json5",
                   help="your Zenoh config; propvent still forces multicast scouting off (default: configs/zenoh.json5)")
    g = p.add_mutually_exclusive_group()
    ep = rt["zenoh"]["default_endpoint"]
    g.add_argument("--listen", default=None, metavar="ENDPOINT", help=f"listen on this endpoint, e.g. {ep}")
    g.add_argument("--connect", default=None, metavar="ENDPOINT", help="connect to this endpoint " + endpoint_help.format(ep=ep))
    _patience(p, rt)


def _patience(p, rt):
    w = p.add_mutually_exclusive_group()
    w.add_argument("--connect-retry", type=nonneg_float, default=None, metavar="S",
                   help=f"with --connect: keep trying this long, a line every few seconds, then exit with an error [s] "
                        f"(default: {rt['zenoh']['connect_retry']:g}, configs/runtime.toml [zenoh] connect_retry)")
    w.add_argument("--wait-forever", action="store_true",
                   help="with --connect: keep trying until the router is there (a service started before its router)")


def _json_opt(p, what: str):
    """Every --json is a path: FILE, or '-' (or --json alone) for one JSON line on stdout."""
    p.add_argument("--json", nargs="?", const="-", default=None, metavar="FILE",
                   help=f"also write {what} as JSON to FILE ('-' or no FILE: one line on stdout)")


def _sea(p):
    p.add_argument("--sea", choices=SEAS, default="regular", help="regular wave (the paper's) or JONSWAP irregular sea")
    p.add_argument("--seed", type=int, default=0, help="simulation seed (sea phases, sensor noise)")


# --- the subcommands' options ------------------------------------------------------------------

def sim(p, rt):
    p.add_argument("--condition", type=condition_spec(False), default=rt["demo"]["condition"],
                   help="Table 1 number, or wind=W,period=T,hs=H (m/s, s, m)")
    p.add_argument("--rate", type=positive_float, default=rt["publisher"]["rate"], help="motor samples per second [Hz]")
    p.add_argument("--duration", type=positive_float, default=None, help="seconds of samples [s] (default: until Ctrl-C)")
    p.add_argument("--batch", type=batch_size, default=rt["publisher"]["batch"],
                   help="samples per Zenoh message (at most [wire] max_batch)")
    p.add_argument("--max-command-age", type=positive_float, default=rt["publisher"]["max_command_age"],
                   help="a command older than this on arrival is rejected [s]")
    p.add_argument("--thrusters", type=positive_int, default=1, help="thrusters simulated by this process")
    p.add_argument("--wait-monitor", type=nonneg_float, default=0.0, metavar="S",
                   help="wait up to S seconds for a monitor's liveliness token before publishing [s]")
    p.add_argument("--mru", action=argparse.BooleanOptionalAction, default=rt["publisher"]["mru"],
                   help="also send the stern's motion reference unit channel (vertical acceleration, pitch rate)")
    p.add_argument("--mru-dropout-at", type=nonneg_float, default=None, metavar="S",
                   help="stop sending the MRU channel after S seconds of samples (an MRU failure; default: never)")
    p.add_argument("--mru-back-at", type=nonneg_float, default=None, metavar="S",
                   help="send the MRU channel again from S seconds of samples on (after --mru-dropout-at)")
    p.add_argument("--summary-json", default=None, metavar="FILE",
                   help="also write the statistics here: every status interval, on SIGUSR1 and at the end")
    _sea(p)
    _zenoh(p, rt, endpoint_help="(default: listen on {ep})")


def dataset(p, rt):
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (Parquet per condition + manifest.json)")
    p.add_argument("--conditions", type=condition_spec(True), default="all", help="all | 1,5,26 | wind=W,period=T,hs=H")
    p.add_argument("--duration", type=positive_float, default=600.0, help="simulated seconds per condition [s]")
    p.add_argument("--rate", type=positive_float, default=rt["publisher"]["rate"], help="samples per second [Hz]")
    p.add_argument("--sea", choices=SEAS + ("both",), default="regular", help="sea model(s) to generate")
    p.add_argument("--seed", type=int, default=0, help="simulation seed")
    p.add_argument("--jobs", type=positive_int, default=2, help="processes the conditions are split over (same samples)")


def bench_plant(p, rt):
    p.add_argument("--duration", type=positive_float, default=600.0, help="simulated seconds per condition [s]")
    p.add_argument("--rate", type=positive_float, default=rt["publisher"]["rate"], help="samples per second [Hz]")
    p.add_argument("--jobs", type=positive_int, default=2, help="processes the conditions are split over")
    p.add_argument("--out", default="runs/bench-plant/bench_plant.json", metavar="FILE", help="also write the result here")
    _sea(p)


def bench_publisher(p, rt):
    p.add_argument("--condition", type=condition_spec(False), default=rt["demo"]["condition"],
                   help="Table 1 number, or wind=W,period=T,hs=H")
    p.add_argument("--rate", type=positive_float, default=rt["publisher"]["rate"], help="motor samples per second [Hz]")
    p.add_argument("--duration", type=positive_float, default=600.0, help="seconds of publishing [s]")


def tune(p, rt):
    from propvent.core import config
    cfg_t = config.load("tuning.toml")
    p.add_argument("--optimizers", default="poa,pso,ga,tpe,random", help="comma list from poa,pso,ga,tpe,random")
    p.add_argument("--seeds", default=",".join(str(s) for s in cfg_t["budget"]["seeds"]),
                   help="optimiser seeds, comma list (configs/tuning.toml [budget] seeds)")
    p.add_argument("--budget", type=positive_int, default=cfg_t["budget"]["fits_per_run"],
                   help="XGBoost fits per optimiser run (configs/tuning.toml [budget])")
    p.add_argument("--seas", default="regular,irregular", help="seas whose rows are used")
    p.add_argument("--data", default=None, metavar="DIR",
                   help="dataset root holding <sea>/ (default: configs/training.toml [data] root)")
    p.add_argument("--split", choices=("time", "random"), default="time",
                   help="validation inside training conditions: time-blocked (honest) or the paper's random 70/30")
    p.add_argument("--fitness", choices=("error", "balanced"), default="balanced",
                   help="what the optimisers minimise on validation: error or 1 - balanced accuracy")
    p.add_argument("--variant", default=None, help="feature set (configs/pipeline.toml [variants]; default its `variant`)")
    p.add_argument("--storage", default=None, help="Optuna storage URL (default: configs/tuning.toml [store])")
    p.add_argument("--jobs", type=positive_int, default=2, help="parallel runs; threads per fit = cores / jobs")
    p.add_argument("--out", default="runs/tune/tuning.json", metavar="FILE",
                   help="tuning results (the shipped reports/tuning.json is written only by `make reports`)")


def train(p, rt):
    p.add_argument("--kind", choices=("states", "horizon"), default="states",
                   help="states: the paper's four ventilation states; horizon: the trigger 'full within H s' (configs/training.toml)")
    p.add_argument("--variant", default=None,
                   help="feature set (configs/pipeline.toml [variants]; default: the tuning's, else the file's `variant`)")
    p.add_argument("--weights", choices=("none", "balanced", "sqrt"), default=None,
                   help="class weighting (default: the tuning's choice, else configs/training.toml [classes] default)")
    p.add_argument("--name", default=None, help="model name: writes runs/train/<name>.ubj + .json, or $PROPVENT_MODELS/"
                                                "<name>.ubj if set (default: configs/training.toml [models] for the kind "
                                                "and variant); the shipped models/ is written only by `make reports`")
    p.add_argument("--out", default=None, metavar="FILE.ubj", help="path of the model instead of --name")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--from-tuning", default=None, metavar="FILE",
                   help="tuning results: pick by configs/training.toml [default_model] selection")
    g.add_argument("--params", default=None, metavar="JSON", help="hyperparameters as JSON (default: XGBoost's own)")
    p.add_argument("--seas", default="regular,irregular", help="seas whose rows are used")
    p.add_argument("--data", default=None, metavar="DIR",
                   help="dataset root holding <sea>/ (default: configs/training.toml [data] root)")
    p.add_argument("--seed", type=int, default=0, help="XGBoost seed")


def evaluate(p, rt):
    p.add_argument("--model", default=None, help="model name or .ubj path (default: the shipped model)")
    p.add_argument("--tuning", default="reports/tuning.json", metavar="FILE",
                   help="tuning results to read (default: the shipped ones; yours: runs/tune/tuning.json)")
    p.add_argument("--out", default="runs/evaluate", metavar="DIR", help="report folder")
    p.add_argument("--seas", default="regular,irregular", help="seas evaluated")
    p.add_argument("--data-root", "--data", dest="data_root", default=None, metavar="DIR",
                   help="dataset root holding <sea>/ (default: configs/training.toml [data] root)")
    p.add_argument("--heldout", action=argparse.BooleanOptionalAction, default=True,
                   help="held-out sea states: every feature set, both triggers and the oracle (training/heldout.py)")
    p.add_argument("--heldout-variants", default="paper,drive,motion",
                   help="feature sets scored on the held-out sea states (configs/pipeline.toml [variants])")
    p.add_argument("--bootstrap", type=positive_int, default=1000, help="bootstrap replicates B for Table 5")
    p.add_argument("--bootstrap-seed", type=int, default=0, help="bootstrap seed")
    p.add_argument("--nthread", type=positive_int, default=None, help="XGBoost threads per fit (default: all cores)")
    g = p.add_argument_group("any-sea-state mode (when --condition is given)")
    g.add_argument("--condition", type=condition_spec(False), default=None, help="Table 1 number or wind=W,period=T,hs=H")
    g.add_argument("--sea", choices=SEAS, default="regular", help="sea model")
    g.add_argument("--seed", type=int, default=None, help="simulation seed (default: configs/training.toml test_seed)")
    g.add_argument("--duration", type=positive_float, default=300.0, help="simulated seconds [s]")
    _json_opt(g, "the result")
    g = p.add_argument_group("trade-off mode (--tradeoff): the shipped broad triggers' curve on the validation split")
    g.add_argument("--tradeoff", action="store_true",
                   help="write tradeoff.json/.md/.png to --out: missed full events, ineffective switches per full event "
                        "and lead time over the trigger's threshold and tau, the operating point marked (training/tradeoff.py)")
    g.add_argument("--broad-root", default="data/broad", metavar="DIR",
                   help="the broad datasets (python -m propvent.training.broad data; default data/broad)")
    g.add_argument("--tradeoff-variants", default="forecast,motion_forecast", help="feature sets of the shipped triggers")
    p.add_argument("--table5-models", nargs="?", const="", default=None, metavar="M,M",
                   help="only Table 5 of these models (no name: the shipped broad drive-only and MRU models) on --data-root")


def control_eval(p, rt):
    from propvent.core import config
    p.add_argument("--conditions", type=condition_spec(True), default="all", help="all | 1,5,26 | wind=W,period=T,hs=H")
    p.add_argument("--sea", choices=SEAS + ("both",), default="both", help="sea model(s)")
    p.add_argument("--seeds", default=str(config.load("training.toml")["data"]["test_seed"]),
                   help="comma list of plant seeds (default: configs/training.toml test_seed, a sea training never saw)")
    p.add_argument("--duration", type=positive_float, default=120.0, help="simulated seconds per run, warm-up included [s]")
    p.add_argument("--warmup", type=nonneg_float, default=0.0, help="seconds at the start neither acted upon nor counted "
                   "[s]; 0: from the first sample (the strategies wait for valid features themselves)")
    p.add_argument("--model", default=None, help="4-state model of the first feature set (default: the shipped one)")
    p.add_argument("--trigger-model", default=None, help="horizon trigger of the first feature set (default: the shipped one)")
    p.add_argument("--variants", default="drive,motion",
                   help="feature sets whose classifier strategies run (configs/pipeline.toml [variants]); the first is "
                        "unlabelled, the others label their strategies, e.g. predict+motion")
    p.add_argument("--backup", action=argparse.BooleanOptionalAction, default=True,
                   help="an MRU feature set runs with the shipped drive-only model beside it, deciding until the MRU "
                        "model is warm, as the live monitor does (--no-backup: the MRU model alone)")
    p.add_argument("--strategies", default="never,identify,observer,predict,horizon,oracle",
                   help="comma list from never,identify,observer,predict,horizon,oracle")
    p.add_argument("--transition-times", default="", metavar="S,S,...",
                   help="also run a sweep of the switch's ramp time [s] (e.g. 0.25,0.5,1)")
    p.add_argument("--adverse-modes", default="", metavar="MODE,MODE",
                   help="also run every strategy with these adverse-mode controllers (power, antispin; "
                        "configs/plant.toml [control] adverse) and add a comparison table")
    p.add_argument("--figures", action=argparse.BooleanOptionalAction, default=True,
                   help="also draw one closed-loop episode per category of the regular sea (60 s each)")
    p.add_argument("--rate", type=positive_float, default=rt["publisher"]["rate"], help="samples per second [Hz]")
    p.add_argument("--block", type=positive_int, default=10, help="samples per plant step; decisions apply at block boundaries")
    p.add_argument("--jobs", type=positive_int, default=2, help="worker processes, one per (sea, seed) group")
    p.add_argument("--out", default="runs/control-eval", metavar="DIR", help="output folder")
    p.add_argument("--quiet", action="store_true", help="no progress bar, no table on stdout")


def monitor(p, rt):
    from propvent.core import config
    p.add_argument("--model", default=None, help="model name or .ubj path (default: the shipped model)")
    p.add_argument("--strategy", choices=STRATEGIES_LIVE, default=config.load("strategy.toml")["switching"]["default"],
                   help=STRATEGY_HELP)
    p.add_argument("--trigger-model", default=None,
                   help="horizon trigger model for --strategy horizon (default: the shipped one of the model's feature set)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--rerun", default=None, metavar="DIR",
                   help="save the Rerun recording as a folder of .rrd segments DIR (a trailing .rrd is dropped: "
                        "runs/x.rrd is runs/x/); open it with `propvent review DIR`")
    g.add_argument("--rerun-spawn", action="store_true", help="spawn a Rerun viewer (needs a display)")
    g.add_argument("--rerun-connect", default=None, metavar="URL", help="stream to a running Rerun viewer")
    p.add_argument("--duration", type=positive_float, default=None,
                   help="stop after this many seconds [s] (default: run as a service until SIGINT / SIGTERM)")
    p.add_argument("--idle-timeout", type=positive_float, default=None,
                   help="also stop when no message arrived for this long [s] (default: never; the monitor outlives the plant)")
    p.add_argument("--summary-json", default=None, metavar="FILE",
                   help="also write the summary (JSON) here: every status interval, on SIGUSR1 and at the end")
    _json_opt(p, "the final summary (with '-': instead of the text summary)")
    p.add_argument("--thrusters", type=positive_int, default=1, help="thrusters served by this process (pod1..podK)")
    p.add_argument("--names", type=thruster_list, default=None, metavar="POD,POD",
                   help="serve exactly these thrusters (overrides --thruster/--thrusters): several monitor processes "
                        "split a fleet through one router, each with its own key expressions")
    p.add_argument("--match", type=key_chunk, default=None, metavar="KEYEXPR",
                   help="serve every thruster of the vessel whose name matches this key-expression chunk, as its plant "
                        "appears: '*' all of them, 'pod1$*' pod1, pod10, ... (overrides --names/--thrusters); several "
                        "monitor processes split a fleet through one router, each with its own --match")
    p.add_argument("--max-thrusters", type=positive_int, default=rt["monitor"]["max_thrusters"], metavar="K",
                   help="with --match: serve at most this many thrusters; further ones are counted, not served "
                        "(configs/runtime.toml [monitor] max_thrusters)")
    p.add_argument("--supervise", action="store_true",
                   help="prepare once (model, classifier, filters), then fork each monitor incarnation from this process "
                        "and restart a dead one at once: ~0.2 s to the first heartbeat instead of a cold start's 3-9 s "
                        "(monitor/supervisor.py; for deployments and the drill)")
    p.add_argument("--receive", choices=("block", "poll", "spin"), default=rt["monitor"]["receive"],
                   help="block: a Zenoh callback per message wakes the loop; poll: Zenoh's own queues, drained by the "
                        "loop, which sleeps [monitor] poll_wait when they are empty (no callback: a flood cannot take "
                        "the interpreter lock); spin: poll without sleeping (lowest latency, one busy core)")
    p.add_argument("--rerun-decimate", type=positive_int, default=rt["monitor"]["recording_decimate"], metavar="K",
                   help="record every K-th sample of the dense series [samples] (events, commands and state changes "
                        "always; configs/runtime.toml [monitor] recording_decimate)")
    p.add_argument("--recording-property", action="append", type=key_value, default=[], metavar="KEY=VALUE",
                   help="a property of the run stored with the recording (repeatable), e.g. condition=12, sea=regular, "
                        "seed=0 (default: none; model, strategy and versions are always stored)")
    _zenoh(p, rt)


def demo(p, rt):
    from propvent.core import config
    p.add_argument("--condition", type=condition_spec(False), default=rt["demo"]["condition"],
                   help="Table 1 number or wind=W,period=T,hs=H")
    p.add_argument("--duration", type=positive_float, default=rt["demo"]["duration"], help="seconds the plant runs [s]")
    p.add_argument("--sea", choices=SEAS, default="regular", help="regular wave (the paper's) or JONSWAP irregular sea")
    p.add_argument("--seed", type=int, default=0, help="simulation seed")
    p.add_argument("--listen", default=None, metavar="ENDPOINT",
                   help=f"endpoint of the demo's router (default: {rt['zenoh']['default_endpoint']})")
    p.add_argument("--rerun", default="runs/demo", metavar="DIR",
                   help="folder of the recording's .rrd segments (open it with `propvent review DIR`)")
    p.add_argument("--rerun-decimate", type=positive_int, default=rt["monitor"]["recording_decimate"], metavar="K",
                   help="record every K-th sample of the dense series [samples] (events and state changes always)")
    p.add_argument("--model", default=None, help="model name or .ubj path (default: the shipped model)")
    p.add_argument("--strategy", choices=STRATEGIES_LIVE, default=config.load("strategy.toml")["switching"]["default"],
                   help=STRATEGY_HELP)
    p.add_argument("--trigger-model", default=None, help="horizon trigger model for --strategy horizon (default: the shipped one)")
    p.add_argument("--vessel", default=rt["topics"]["vessel"], help="vessel name in the key expressions")
    p.add_argument("--thruster", type=thruster_name, default=rt["topics"]["thruster"], help="thruster name")
    p.add_argument("--zenoh-config", default=None, metavar="FILE.json5", help="your Zenoh config (default: configs/zenoh.json5)")
    _json_opt(p, "both processes' statistics")


def bench(p, rt):
    p.add_argument("--rates", type=positive_list(positive_float), default="100,1000,5000", help="sample rates, comma list [Hz]")
    p.add_argument("--thrusters", type=positive_list(positive_int), default="1,4,16", help="thruster counts, comma list")
    p.add_argument("--duration", type=positive_float, default=20.0, help="seconds per run [s]")
    p.add_argument("--echo-duration", type=positive_float, default=None,
                   help="seconds of the bare Zenoh echo baseline [s] (default: --duration)")
    p.add_argument("--receive", default="poll,block,spin", help="monitor receive modes to measure, comma list of block, poll, spin")
    p.add_argument("--batch", type=positive_list(positive_int), default="",
                   help="samples per motor message, comma list (default: one message per ms)")
    p.add_argument("--input-cost", action=argparse.BooleanOptionalAction, default=True,
                   help="also measure the monitor's cost of good and hostile messages")
    p.add_argument("--model", default=None, help="model name or .ubj path (default: the shipped model)")
    p.add_argument("--out", default="runs/bench", metavar="DIR", help="output folder (bench.json, bench.md)")


def drill(p, rt):
    d = rt["drill"]
    p.add_argument("--duration", type=positive_float, default=d["duration"], help="seconds the drill runs [s]")
    p.add_argument("--thrusters", type=positive_int, default=d["thrusters"], help="thrusters of the plant and the monitor")
    p.add_argument("--flood", type=positive_int, default=d["flood_messages"], help="hostile messages per flood")
    p.add_argument("--model", default=d["model"], help="model name or .ubj path (configs/runtime.toml [drill] model)")
    p.add_argument("--condition", type=condition_spec(False), default=rt["demo"]["condition"],
                   help="Table 1 number or wind=W,period=T,hs=H")
    p.add_argument("--out", default="runs/drill", metavar="DIR", help="output folder (drill.json, drill.md, logs)")
    p.add_argument("--load", type=nonneg_int, default=0, metavar="N",
                   help="N busy loops (one process each, normal priority) beside the drill's processes for the whole "
                        "run: a defined loaded host (issue 20 item 4)")
    p.add_argument("--batch", type=batch_size, default=rt["publisher"]["batch"],
                   help="samples per motor message of the drill's plant (configs/runtime.toml [publisher] batch)")


def credentials(p, rt):
    p.add_argument("dir", metavar="DIR", help="new (or empty) folder for the credentials; created 0700, every file 0600")
    p.add_argument("--monitor", type=thruster_list, action="append", default=[], metavar="THRUSTERS",
                   help="one per-monitor identity (monitor1, monitor2, ... in order) bound to these thrusters "
                        "(pod1 or pod1,pod2); repeat for each monitor process (default: one user `monitor` for every thruster)")
    p.add_argument("--vessel", default=rt["topics"]["vessel"], help="vessel name in the key expressions")
    p.add_argument("--prefix", default=rt["topics"]["prefix"], help=argparse.SUPPRESS)
    p.add_argument("--zenoh-config", default=None, metavar="FILE.json5",
                   help="base of every client config (default: configs/zenoh.json5)")


def review(p, rt):
    m = rt["monitor"]
    p.add_argument("file", help="recording (.rrd), a folder of segments, or one segment, written by the monitor")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--summary", action="store_true",
                   help="print properties, entities, row counts, time ranges and the events instead of opening the viewer")
    g.add_argument("--web", action="store_true",
                   help="no display needed: serve the recording with Rerun's web viewer, print the URL, run until Ctrl-C")
    p.add_argument("--max-events", type=nonneg_int, default=m["review_max_events"], metavar="N",
                   help="with --summary: list at most N events (0: all)")
    p.add_argument("--bind", default=m["review_bind"], metavar="ADDR",
                   help="with --web: the address the web viewer and its gRPC server listen on")
    p.add_argument("--web-port", type=nonneg_int, default=m["review_web_port"], metavar="PORT",
                   help="with --web: TCP port of the web viewer's HTTP server (0: any free port)")
    p.add_argument("--grpc-port", type=nonneg_int, default=m["review_grpc_port"], metavar="PORT",
                   help="with --web: TCP port of the gRPC server the page loads the data from (0: any free port)")
    p.add_argument("--server-memory-limit", default=m["review_server_memory"], metavar="SIZE",
                   help="with --web: memory the gRPC server keeps of the recording (%% of RAM or e.g. 4GiB)")


def router(p, rt):
    ep = rt["zenoh"]["default_endpoint"]
    p.add_argument("--listen", default=None, metavar="ENDPOINT", help=f"endpoint the router listens on (default: {ep}); "
                   "one not on loopback must be tls/ (docs/security.md)")
    p.add_argument("--passwords", required=True, metavar="FILE",
                   help="the users: one user:password line each (0600; users monitor, plant, observer, docs/security.md)")
    p.add_argument("--acl", default=None, metavar="FILE.json5",
                   help="access-control rules (default: the packaged configs/acl.json5; PREFIX is replaced by --prefix)")
    p.add_argument("--zenoh-config", default=None, metavar="FILE.json5",
                   help="your Zenoh config, e.g. with TLS certificates (default: configs/zenoh.json5)")
    p.add_argument("--prefix", default=rt["topics"]["prefix"], help="topic prefix the access control applies to")
    p.add_argument("--duration", type=positive_float, default=None, help="stop after this many seconds [s] (default: until Ctrl-C)")
    p.add_argument("--write-zenohd", default=None, metavar="FILE",
                   help="do not run: write the same router as a complete zenohd config to FILE ('-': stdout)")


def watch(p, rt):
    ep = rt["zenoh"]["default_endpoint"]
    p.add_argument("--connect", default=None, metavar="ENDPOINT", help=f"the router's endpoint (default: {ep})")
    p.add_argument("--zenoh-config", default=None, metavar="FILE.json5",
                   help="client config holding the observer's credentials (the demo prints its path)")
    p.add_argument("--vessel", default=rt["topics"]["vessel"], help="vessel name in the key expressions")
    p.add_argument("--prefix", default=rt["topics"]["prefix"], help=argparse.SUPPRESS)
    p.add_argument("--every", type=nonneg_float, default=1.0, metavar="S",
                   help="print every thruster's latest state and state shares this often [s] (0: never)")
    p.add_argument("--duration", type=positive_float, default=None, help="stop after this many seconds [s] (default: until Ctrl-C)")
    _patience(p, rt)
