"""Closed-loop evaluation of the switching strategies: does switching to the adverse-sea controller
when the monitor says so actually help, and does predicting full ventilation (the paper's idea)
switch less often in vain than switching on any ventilation?

Loop (`run_closed_loop`): one batch `Plant` steps all n conditions together in blocks of `block`
samples (default 10 = 10 ms at 1 kHz). After each block the monitor's own loop runs on it,
`propvent.chain.detector.step_block` over one `propvent.chain.detector.Detector` per condition (their filters rows
of one `PipelineBank`, one batched classifier call on the (n block, n_features) feature rows, then
each condition's strategy of `propvent.chain.strategy.make_strategy` sample by sample; nothing is
re-implemented here). The mode a strategy holds at the end of a block
is applied with `plant.set_mode(mode, which=c)` at the next block boundary, so a decision reaches
the plant 1-10 samples (at most 10 ms at the defaults) after the sample that caused it, like a
command over the wire.

Warm-up (issue 19): runs count from the first sample of each stream, as the live monitor meets it. The
strategy objects exist from t = 0 and each is wrapped in `propvent.chain.strategy.WarmingUp` by the same
Detector as in the live monitor: no decision (normal mode) until the pipeline's features are valid
(PipelineSettings.warmup_seconds). `--warmup S` (default 0) still lets a run skip its first S s, both
from acting and from counting, for comparison with earlier reports (which used 5 s).

Inputs per strategy:
- never: nothing (always normal);
- identify / predict: the classifier's most probable state (argmax) of the pipeline features
  (the pipeline is given the mode the drive runs in, as the live monitor is: a feature since adverse
  mode changes how ventilation looks in current and speed);
- observer: `ObserverStrategy.update(t, i_rms, omega)` with the pipeline's Kalman-smoothed RMS
  current and shaft speed (features i_rms and omega);
- oracle: the TRUE look-ahead state `propvent.plant_sim.truth.label_states(level)` of its own run. Ventilation
  depends on the control (the inception submergence and the ventilated thrust depend on the
  propeller's loading, plant_sim/physics.py inception_submergence, ventilated_thrust_ratio, and
  adverse mode changes the shaft speed), so labels borrowed from another run would be another run's
  future. The oracle therefore runs to a fixed point: pass 1 acts on the labels of the `never` run's
  levels, each further pass on the labels of the previous pass's own levels, until a pass's levels
  equal the ones its labels came from (it then knew its own future exactly) or `ORACLE_PASSES` passes
  are spent; each result records the passes and whether it converged.

Metrics (pure functions on per-sample arrays below; `mode` is the commanded mode the plant ran
with, 0 normal / 1 adverse; `lam` the plant's controller blend 0..1; `level` 0 none / 1 partial /
2 full). Only the evaluation window counts: events, episodes and switches whose onset is at or
after the warm-up, continuous quantities over the samples after the warm-up.
- switches: normal->adverse transitions of `mode`.
- adverse episode: a maximal run of mode == 1, from switch-on to switch-off (an episode still open
  at the end of the run is judged on the samples seen).
- ineffective switches: adverse episodes during which no full ventilation (level 2) occurs.
- full-ventilation event: a maximal run of level == 2; its onset is its first sample.
  ventilation episode: the maximal run of level >= 1 that contains a full-ventilation event.
- late: full-ventilation events whose onset has lam < 1, i.e. the adverse controller was not fully
  active when full ventilation began (every event of `never` is late; missed events are also late).
  In plant_sim/plant.py the PI integrator tracks the applied torque only once adverse mode is fully
  active (lam = 1); during the switch-on ramp the applied torque is the linear blend
  Q_n + lam (Q_a - Q_n) with the PI still free, so lam < 1 at the onset means the anti-spin
  controller was not yet fully in command.
- missed: full-ventilation events with no adverse command (mode == 1) at any sample of the event.
- lead time: for events with mode == 1 at the onset whose adverse episode began inside the same
  ventilation episode, onset time minus switch-on time (>= 0); the median over these events. Events
  entered in adverse mode carried over from an earlier ventilation episode (the hold time) are
  "pre-armed" and have no lead time. lag: for events switched on only after the onset (during the
  event), switch-on time minus onset time; median reported beside the lead.
- power fluctuation: sd and peak-to-peak of the motor power P_m / P_rated (reported in % of rated).
- shaft-speed overshoot: 100 (max shaft_rpm / reference rpm - 1), reference `plant.omega_ref`.
- mean thrust: mean propeller thrust T_p of the one modelled pod, kN.
- shaft (issue 19 item 6): shaft-speed sd in % of the reference; motor-torque sd in % of rated
  torque; torque travel, the wear proxy: sum |Delta Q_m| / Q_rated per minute (twice the summed
  ranges of all torque cycles, i.e. a rainflow count with S-N exponent 1, no cycle counting needed);
  full-ventilation share, the fraction of samples at level 2 (what the drive mode does to ventilation).
- also reported: share of samples in adverse command, mean motor power (% of rated), mean ship
  speed (kn), so a thrust gain can be read against the energy it costs.

The command that runs it (`propvent control-eval`: every strategy, sea and seed, the reports) is
training/control_eval.py; the tables are training/control_report.py.
"""
from __future__ import annotations

import contextlib
import time

import numpy as np

from ..core.constants import KN
from ..core.series import full_events, ineffective_switches, late_events, lead_lag, missed_events, switch_onsets
from ..core.wire import MRU_FIELDS

STRATEGIES = ("never", "identify", "observer", "predict", "horizon", "oracle")
CLASSIFIER_STRATEGIES = ("identify", "predict", "horizon")   # run once per feature set (--variants)
FEATURE_STRATEGIES = ("identify", "predict", "horizon", "observer")
SEAS = ("regular", "irregular")
DEFAULT_DURATION = 120.0   # s per condition and run; see the measured cost in the module report
DEFAULT_WARMUP = 0.0       # s at the start neither acted upon nor counted: 0, from the first sample (issue 19)
COUNT_KEYS = ("switches", "ineffective", "full_events", "late", "missed", "prearmed")
ORACLE_PASSES = 6          # fixed-point passes of the oracle at most (see the module docstring)
MEAN_KEYS = ("power_sd_pct", "power_ptp_pct", "overshoot_pct", "thrust_kN", "power_mean_pct", "speed_kn",
             "speed_sd_pct", "torque_sd_pct", "torque_travel_per_min", "full_share")


# --- metrics: pure functions on per-sample arrays -----------------------------------------------

def power_fluctuation(P_m, P_rated: float) -> tuple[float, float]:
    """(sd, peak-to-peak) of P_m / P_rated, in % of rated power."""
    p = np.asarray(P_m, float) / P_rated * 100.0
    return float(np.std(p)), float(np.ptp(p))


def overshoot_pct(shaft_rpm, ref_rpm: float) -> float:
    """100 (max shaft speed / reference - 1), % (negative if the shaft never reaches the reference)."""
    return float((np.max(shaft_rpm) / ref_rpm - 1.0) * 100.0)


def torque_swing(Q_m, Q_rated: float, rate: float) -> tuple[float, float]:
    """(sd of Q_m / Q_rated in %, torque travel sum |Delta Q_m| / Q_rated per minute), the shaft's wear
    proxy: the travel is twice the summed ranges of all torque cycles (rainflow with S-N exponent 1)."""
    q = np.asarray(Q_m, float) / Q_rated
    minutes = len(q) / rate / 60.0
    return float(np.std(q) * 100.0), float(np.sum(np.abs(np.diff(q))) / minutes) if minutes > 0 else 0.0


def _median(x) -> float | None:
    return float(np.median(x)) if len(x) else None


def condition_metrics(mode, lam, level, P_m, shaft_rpm, T_p, *, rate: float, P_rated: float, ref_rpm: float,
                      start: int = 0, u=None, Q_m=None, Q_rated: float | None = None) -> dict:
    """Every metric of one closed-loop run of one condition (see the module docstring)."""
    ll = lead_lag(mode, level, rate, start)
    sd, ptp = power_fluctuation(P_m[start:], P_rated)
    tq_sd, tq_travel = torque_swing(Q_m[start:], Q_rated, rate) if Q_m is not None and Q_rated else (None, None)
    return {
        "switches": int(len(switch_onsets(mode, start))),
        "ineffective": ineffective_switches(mode, level, start),
        "full_events": len(full_events(level, start)),
        "late": late_events(level, lam, start),
        "missed": missed_events(level, mode, start),
        "prearmed": ll["prearmed"],
        "lead_s": ll["lead"], "lag_s": ll["lag"],
        "median_lead_s": _median(ll["lead"]), "median_lag_s": _median(ll["lag"]),
        "adverse_share": float(np.mean(np.asarray(mode[start:]) == 1)),
        "power_sd_pct": sd, "power_ptp_pct": ptp,
        "overshoot_pct": overshoot_pct(shaft_rpm[start:], ref_rpm),
        "thrust_kN": float(np.mean(T_p[start:]) / 1e3),
        "power_mean_pct": float(np.mean(P_m[start:]) / P_rated * 100.0),
        "speed_kn": float(np.mean(u[start:]) / KN) if u is not None else None,
        "speed_sd_pct": float(np.std(shaft_rpm[start:]) / ref_rpm * 100.0),
        "torque_sd_pct": tq_sd, "torque_travel_per_min": tq_travel,
        "full_share": float(np.mean(np.asarray(level[start:]) == 2)),
    }


# --- the closed loop -----------------------------------------------------------------------------

def true_levels(conditions, sea: str, seed: int, duration: float, rate: float = 1000.0, params=None) -> np.ndarray:
    """Ventilation level (n, N) of a plant-only run (normal mode, 1 s blocks). The same in every
    closed-loop run only if ventilation does not depend on the control, which since issue 8 it may
    (load-dependent inception; see the module docstring, "oracle")."""
    from ..plant_sim.plant import Plant
    from ..core import config
    plant = Plant(params or config.plant_params(), conditions, sea, seed, rate)
    N = int(round(duration * rate))
    out, done = [], 0
    with single_thread_blas():
        while done < N:
            m = min(int(rate), N - done)
            out.append(plant.step(m)["level"])
            done += m
    return np.concatenate(out, axis=1)


@contextlib.contextmanager
def single_thread_blas():
    """Limit BLAS to one thread for the loop. The plant's irregular sea (plant_sim/sea.py
    SeaResponse.at: (100 x 80) complex matrix-vector products once per simulated second and condition)
    goes to multi-threaded OpenBLAS otherwise, which costs ~23 ms per call instead of ~0.4 ms here (the
    thread hand-off of tiny products; measured on this 2-vCPU VM), i.e. ~0.65 s of every simulated
    second for 32 irregular conditions. threadpoolctl is used if installed, else nothing changes."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        yield
        return
    with threadpool_limits(limits=1, user_api="blas"):
        yield


class Models:
    """What the classifier strategies of one feature set need: the pipeline settings of the variant,
    the 4-state classifier and, if its file exists, the horizon trigger (classifier, threshold)."""

    def __init__(self, variant: str | None = None, states=None, trigger=None, settings=None):
        from ..chain.model_file import check_trigger, load_model, settings_for, shipped_name
        from ..chain.pipeline import PipelineSettings
        from ..chain.classifier import Classifier
        from ..core import config
        if settings is None:
            settings = PipelineSettings.from_config(variant=variant)
        states = states or shipped_name("states", settings.variant)
        booster, manifest, self.states_path = load_model(states)
        if settings.forecast and settings.forecaster is None:    # the fitted forecaster comes with the model
            settings = settings_for(manifest)
        self.settings, self.variant = settings, settings.variant
        if settings_for(manifest).as_dict() != settings.as_dict():
            raise ValueError(f"model {self.states_path} has the {manifest['pipeline'].get('variant')!r} features, "
                             f"not {self.variant!r}")
        self.states = Classifier(booster)
        self.trigger, self.trigger_path = None, None
        trigger = trigger or shipped_name("horizon", self.variant)
        path = config.model_path(trigger)
        if path.is_file():
            booster, thr, _ = check_trigger(path, settings)
            self.trigger, self.trigger_path = (Classifier(booster), thr), path
        self.backup: Models | None = None     # the drive-only models beside an MRU feature set (`with_backup`)

    @property
    def needs_mru(self) -> bool:
        return self.settings.needs_mru

    def with_backup(self) -> "Models":
        """An MRU feature set with the shipped drive-only models beside it, as the live monitor runs them
        (monitor/thruster.py `backup`): they decide until the MRU model is warm (chain/detector.py
        `backed_up`). A drive-only feature set: unchanged."""
        if self.needs_mru:
            from ..chain.model_file import load_manifest
            from ..core import config
            name = config.default_model_name(mru=False)         # its variant from the manifest; Models reads the model
            self.backup = Models(load_manifest(name)[1]["pipeline"].get("variant"), name)
        return self


def run_closed_loop(strategy_name: str, conditions, sea: str, seed: int, duration: float, models: "Models | None" = None,
                    rate: float = 1000.0, block: int = 10, warmup: float = DEFAULT_WARMUP, *, params=None,
                    true_level=None, strategy_cfg=None, keep_series: bool = False,
                    progress=None) -> list[dict]:
    """Run one strategy in closed loop on all `conditions` at once; one result dict per condition
    (condition, sea, seed, strategy, the `condition_metrics`, wall time; `series` of per-sample arrays
    if keep_series: mode, level, lam, P_m, shaft_rpm, T_p, u and, for identify/predict, pred_state,
    0 during the warm-up). `models` (a Models of one feature set) is needed for identify/predict/horizon only.
    The oracle runs to its fixed point (module docstring), starting from `true_level` (n, N), the
    levels of the `never` run, computed by a plant-only pre-pass if not given.
    `progress`: an object with update(sim_seconds) (tqdm) or None."""
    args = (conditions, sea, seed, duration, models, rate, block, warmup, params)
    with single_thread_blas():
        if strategy_name != "oracle":
            return _run_closed_loop(strategy_name, *args, None, strategy_cfg, keep_series, progress)[0]
        if true_level is None:
            true_level = true_levels(conditions, sea, seed, duration, rate, params)
        labels = np.asarray(true_level)
        for passes in range(1, ORACLE_PASSES + 1):
            results, level = _run_closed_loop("oracle", *args, labels, strategy_cfg, keep_series, progress)
            same = [bool(np.array_equal(level[c], labels[c])) for c in range(len(results))]
            if all(same):
                break
            labels = level
        for r, ok in zip(results, same):
            r["oracle_passes"], r["oracle_converged"] = passes, ok
        return results


def _run_closed_loop(strategy_name, conditions, sea, seed, duration, models, rate, block, warmup, params,
                     true_level, strategy_cfg, keep_series, progress) -> tuple[list[dict], np.ndarray]:
    """One closed-loop pass: (results per condition, the level series (n, N) of this run)."""
    from ..chain.detector import Detector, backed_up, features_block, step_block
    from ..chain.pipeline import PipelineBank, PipelineSettings
    from ..plant_sim.plant import Plant
    from ..plant_sim.truth import category, label_states
    from ..core import config

    if strategy_name not in STRATEGIES:
        raise ValueError(f"unknown strategy {strategy_name!r}; choose from {', '.join(STRATEGIES)}")
    params = params or config.plant_params()
    scfg = strategy_cfg or config.load("strategy.toml")
    conditions = list(conditions)
    n, N = len(conditions), int(round(duration * rate))
    w0 = int(round(warmup * rate))
    if N <= w0:
        raise ValueError(f"duration {duration} s must exceed the warm-up {warmup} s")
    settings = models.settings if models is not None else PipelineSettings.from_config()
    if settings.sample_rate != rate:
        raise ValueError(f"the pipeline is configured for {settings.sample_rate:g} Hz, the run for {rate:g} Hz")

    clf, trigger = None, None
    if strategy_name in CLASSIFIER_STRATEGIES:
        if models is None:
            raise ValueError(f"{strategy_name} needs models (closed_loop.Models)")
        clf = models.states
        if strategy_name == "horizon":
            if models.trigger is None:
                raise ValueError(f"the horizon strategy needs a trigger model for the {models.variant!r} features: "
                                 f"`propvent train --kind horizon --variant {models.variant}`")
            trigger = models.trigger
    true_state = None
    if strategy_name == "oracle":
        if true_level is None:
            true_level = true_levels(conditions, sea, seed, duration, rate, params)
        true_level = np.asarray(true_level)
        if true_level.shape != (n, N):
            raise ValueError(f"true_level must have shape {(n, N)}, got {true_level.shape}")
        true_state = [label_states(lv).tolist() for lv in true_level]

    t_wall, t_cpu = time.perf_counter(), time.process_time()
    plant = Plant(params, conditions, sea, seed, rate)
    # the monitor's own loop (chain/detector.py), one Detector per condition, their filters rows of one
    # bank: one block call per plant block (bit-for-bit the per-sample features: chain/pipeline.py);
    # the mode a block ran in is known at its start
    bank = PipelineBank(settings, n) if strategy_name in FEATURE_STRATEGIES else None
    dets = None if strategy_name == "never" else [
        Detector(strategy_name, settings, clf, trigger, bank, c, strategy_cfg=scfg, plant_params=params)
        for c in range(n)]
    # the drive-only models beside an MRU feature set, deciding until it is warm (Models.with_backup)
    backup = models.backup if (models is not None and strategy_name in CLASSIFIER_STRATEGIES) else None
    if backup is not None and strategy_name == "horizon" and backup.trigger is None:
        raise ValueError(f"the backup {backup.states_path} has no horizon trigger")
    dets_b = None if backup is None else [
        Detector(strategy_name, backup.settings, backup.states, backup.trigger if strategy_name == "horizon" else None,
                 PipelineBank(backup.settings, n), c, strategy_cfg=scfg, plant_params=params) for c in range(n)]
    applied = ["normal"] * n
    modes = list(applied)
    keys_f = ("lam", "P_m", "shaft_rpm", "T_p", "u", "Q_m") + (("h_over_R", "beta_T") if keep_series else ())
    buf = {k: np.empty((n, N), np.float64) for k in keys_f}
    buf["mode"] = np.empty((n, N), np.int8)
    buf["level"] = np.empty((n, N), np.int8)
    pred = np.zeros((n, N), np.int8) if clf is not None else None
    probs = np.zeros((n, N, clf.n_classes), np.float32) if (clf is not None and keep_series) else None
    k_irms = list(settings.feature_names).index("i_rms")
    irms = np.zeros((n, N)) if keep_series and strategy_name in FEATURE_STRATEGIES else None
    names = list(settings.feature_names)
    if clf is not None and clf.n_features != len(names):
        raise ValueError(f"the model takes {clf.n_features} features, the pipeline gives {len(names)} ({names})")
    done = 0
    while done < N:
        m = min(block, N - done)
        out = plant.step(m)
        for k in buf:
            buf[k][:, done:done + m] = out[k]
        if dets is not None:
            # applied[c]: the mode the drive runs in during this block
            blk = (out["i_abc"], out["speed_rpm"], np.repeat(np.array(applied)[:, None], m, axis=1),
                   np.stack([out[c] for c in MRU_FIELDS], axis=2))
            if done < w0:          # --warmup: only the pipelines run (they settle), nothing is decided
                F = features_block(dets, *blk, classify=False)[0] if bank is not None else None
                if dets_b is not None:
                    features_block(dets_b, *blk, classify=False)
            else:
                # every strategy: update(t, state, features); the state is the classifier's
                # (identify/predict), the true look-ahead state (oracle), or unused (1)
                st = [true_state[c][done:done + m] for c in range(n)] if true_state is not None else None
                ts = out["t_sim"][0].tolist()
                F, P, block_states, block_modes = step_block(dets, ts, *(blk if bank is not None else ()), states=st)
                if dets_b is not None:
                    b = step_block(dets_b, ts, *blk)
                    block_modes = [backed_up((block_states[c], block_modes[c]), (b.states[c], b.modes[c]))[1]
                                   for c in range(n)]
                if P is not None:  # the classifier's most probable state, recorded from the first sample
                    pred[:, done:done + m] = P.argmax(axis=2) + 1
                    if probs is not None:
                        probs[:, done:done + m] = P
                modes = [md[-1] for md in block_modes]
            if irms is not None:
                irms[:, done:done + m] = F[:, :, k_irms]
        done += m
        for c in range(n):   # the decision at the end of this block drives the next block
            if modes[c] != applied[c]:
                plant.set_mode(modes[c], which=c)
                applied[c] = modes[c]
        if progress is not None:
            progress.update(m / rate)
    wall, cpu = time.perf_counter() - t_wall, time.process_time() - t_cpu

    ref_rpm = plant.omega_ref * 60 / (2 * np.pi)
    P_rated = params["motor"]["P_rated"]
    results = []
    for c, cond in enumerate(conditions):
        r = {"condition": cond.no, "wind": cond.wind, "period": cond.period, "hs": cond.hs, "sea": sea, "seed": seed,
             "strategy": strategy_name, "duration_s": duration, "warmup_s": warmup, "block": block,
             "ref_rpm": float(ref_rpm[c]), "wall_s": wall / n, "cpu_s": cpu / n,
             "adverse": params["control"].get("adverse", "power"),
             "category": category(buf["level"][c, w0:])}
        r.update(condition_metrics(buf["mode"][c], buf["lam"][c], buf["level"][c], buf["P_m"][c],
                                   buf["shaft_rpm"][c], buf["T_p"][c], rate=rate, P_rated=P_rated,
                                   ref_rpm=float(ref_rpm[c]), start=w0, u=buf["u"][c], Q_m=buf["Q_m"][c],
                                   Q_rated=plant.Q_rated))
        if keep_series:
            r["series"] = {k: v[c] for k, v in buf.items()}
            r["series"]["state"] = label_states(buf["level"][c])
            if pred is not None:
                r["series"]["pred_state"] = pred[c]
            if probs is not None:
                r["series"]["p"] = probs[c]
            if irms is not None:
                r["series"]["i_rms"] = irms[c]
        results.append(r)
    return results, buf["level"]
