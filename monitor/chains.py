"""The model chains a monitor process runs, and what it prepares before it talks to anyone.

A `Chain` is one model set (states model, pipeline settings of its feature set, the horizon trigger)
with its classifiers and one PipelineBank of a row per thruster; without --model the model follows
the stream (`stream_chains`: the MRU model while the stream carries the MRU channel, else the
drive-only one). `Prepared` reads, checks and builds them before any network I/O; `--supervise`
forks each monitor incarnation from it (monitor/supervisor.py).
"""
from __future__ import annotations

from ..core import config, net, wire
from ..chain.classifier import Classifier
from ..chain.model_file import check_trigger, load_model, settings_for, shipped_name
from ..chain.pipeline import PipelineBank


class Chain:
    """One model set a monitor process can run: the states model, the pipeline settings of its feature
    set, for the horizon strategy the trigger of the same feature set, and (after `build`) their
    classifiers and one bank of filters with a row per thruster. Checked at construction (before any
    network I/O); `build` compiles the classifiers (~10-30 s once per new model)."""

    def __init__(self, model, strategy: str, capacity: int, trigger_model=None):
        self.booster, self.manifest, self.model_path = load_model(model)    # model None: the shipped drive model
        self.settings = settings_for(self.manifest)
        self.needs_mru = self.settings.needs_mru
        self.trigger_booster = self.threshold = self.trigger_path = None
        if strategy == "horizon":    # the trigger model of the same feature set
            self.trigger_path = trigger_model or shipped_name("horizon", self.settings.variant)
            self.trigger_booster, self.threshold, _ = check_trigger(self.trigger_path, self.settings)
        self.capacity = max(1, int(capacity))
        self.classifier = self.trigger = self.bank = None

    @property
    def loaded(self) -> tuple:
        """(booster, manifest, path): what a Monitor takes instead of reading the model again."""
        return self.booster, self.manifest, self.model_path

    def build(self) -> "Chain":
        self.classifier = Classifier(self.booster)
        if self.trigger_booster is not None:
            self.trigger = (Classifier(self.trigger_booster), self.threshold)
        self.bank = PipelineBank(self.settings, self.capacity)
        self.settings.warmup_seconds       # the filter design behind it, cached for every Monitor
        return self


def stream_chains(strategy: str, capacity: int) -> dict:
    """The monitor without --model: the model its stream supports, "mru" (configs/training.toml
    [default_model] with_mru) when the stream carries the MRU channel, "drive" ([default_model] name)
    otherwise; each with the trigger of its feature set."""
    return {"mru": Chain(config.default_model_name(mru=True), strategy, capacity),
            "drive": Chain(None, strategy, capacity)}


def chain_text(chains: dict) -> str:
    """How the model is chosen, for logs and the recording."""
    return (f"by stream: {config.shown(chains['mru'].model_path)} when it carries the MRU channel, else "
            f"{config.shown(chains['drive'].model_path)}")



class Prepared:
    """What a monitor process needs before it talks to anyone: the models read and checked (one Chain,
    or without --model one per stream kind), their classifiers compiled and filters designed (1-3 s of a
    cold start; ~10-30 s once per new model for the compile). The model is checked before any network
    I/O, so a wrong model fails fast and clearly. `--supervise` keeps it in a parent process and forks
    each monitor incarnation from it, so a restart skips all of it (monitor/supervisor.py)."""

    def __init__(self, a):
        self.rt = config.load("runtime.toml")
        net.zenoh_config(a.zenoh_config, a.listen, a.connect)     # a wrong endpoint or config: refused first
        match = getattr(a, "match", None)
        self.names = [] if match else (getattr(a, "names", None) or wire.thruster_names(a.thruster, a.thrusters))
        mcfg = self.rt["monitor"]
        self.capacity = (getattr(a, "max_thrusters", None) or int(mcfg["max_thrusters"])) if match else len(self.names)
        # without --model (and --trigger-model) the model follows the stream: the MRU model while it carries
        # the MRU channel, else the drive-only one (Chain, stream_chains); an explicit model is the only one
        self.auto = a.model is None and getattr(a, "trigger_model", None) is None
        self.chains = stream_chains(a.strategy, self.capacity) if self.auto else {
            "given": Chain(a.model, a.strategy, self.capacity, getattr(a, "trigger_model", None))}
        for c in self.chains.values():
            c.build()
        self.main = self.chains["drive" if self.auto else "given"]
        if getattr(a, "rerun", None):
            # imported here, not first in a forked incarnation: out of a restart's path (rerun ~0.7 s), and an
            # incarnation runs the code its supervisor loaded even if the files change on disk meanwhile
            import rerun  # noqa: F401
            from . import recording, recording_layout  # noqa: F401

