"""What a propvent recording looks like in the viewer: one colour per state and drive mode, the default
blueprint (a thruster's container; a vessel overview and a tab per thruster), and the static styles of
the monitor's series. The writer is monitor/recording.py."""
from __future__ import annotations

import os

import numpy as np

from ..core import constants
from ..chain.features import forecast_names
from ..core.constants import STATE_SHORT


# One colour per ventilation state and per drive mode (Okabe-Ito, readable for colour-blind eyes):
# the series p(state), the state lanes and the events use these; the one place they are defined.
def rgba(hex_colour: str) -> int:
    """'#009E73' -> 0x009E73FF (Rerun's RGBA as one integer)."""
    return (int(hex_colour.lstrip("#"), 16) << 8) | 0xFF


STATE_COLORS = {s: rgba(c) for s, c in constants.STATE_COLORS.items()}
MODE_COLORS = {m: rgba(c) for m, c in constants.MODE_COLORS.items()}
STATE_AXIS = "1 none, 2 partial->full, 3 full, 4 partial->none"


def state_label(state: int) -> str:
    """'2 partial->full': the number the plots show and its name."""
    return f"{int(state)} {STATE_SHORT[int(state)]}"


def entity_path(prefix: str, key: str) -> str:
    """Entity path prefix + key, with exactly one '/' between them."""
    key = key.strip("/")
    prefix = prefix.strip("/")
    return f"{prefix}/{key}" if prefix and key else (prefix or key)


def thruster_blueprint(root: str = "", name: str | None = None):
    """One thruster's container: states (lanes, predicted vs true, probabilities, truth level and
    beta_T), signals and features, events (text log), commands, latency and bad input."""
    import rerun.blueprint as rrb

    def p(key: str) -> str:
        return "/" + entity_path(root, key)

    return rrb.Horizontal(
        rrb.Vertical(
            rrb.StateTimelineView(origin=p("lanes"), name="states: predicted, true, drive mode"),
            rrb.TimeSeriesView(origin=p("state"), contents=["$origin/predicted", "$origin/truth"],
                               name=f"state: predicted vs true ({STATE_AXIS})",
                               axis_y=rrb.ScalarAxis(range=(0.5, 4.5), zoom_lock=True)),
            rrb.TimeSeriesView(origin=p("state/p"), name="class probabilities p(state)",
                               axis_y=rrb.ScalarAxis(range=(0.0, 1.0), zoom_lock=True)),
            rrb.TimeSeriesView(origin=p("truth"), name="truth: ventilation level (0 none, 1 partial, 2 full), beta_T"),
            name="state",
        ),
        rrb.Vertical(
            rrb.TimeSeriesView(origin=p("signals"), name="signals: phase currents [A]",
                               contents=["$origin/**", "- $origin/speed_rpm"]),
            rrb.TimeSeriesView(origin=p("signals/speed_rpm"), name="signals: motor speed [rpm]"),
            rrb.TimeSeriesView(origin=p("features"), name="features"),
            rrb.TimeSeriesView(origin=p("submergence"), name="submergence h/R: true, and the forecast of now / +0.5 / +1 / +1.5 s"),
            name="signals",
        ),
        rrb.Vertical(
            # every text event of the thruster: ventilation onsets and outcomes, switches, commands, summary
            rrb.TextLogView(origin=p(""), name="events"),
            rrb.TimeSeriesView(origin=p("commands"), name="commands: mode (0 normal, 1 adverse)"),
            rrb.TimeSeriesView(origin=p("latency"), name="latency [us]"),
            rrb.TimeSeriesView(origin=p("input"), name="bad input per second"),
            name="events",
        ),
        column_shares=[2, 2, 1.5],
        name=name or root or "recording",
    )


def default_blueprint(roots=("",)):
    """The default viewer layout. roots: the thrusters' entity roots ("fantasy/pod1", ...), or one
    prefix string. One thruster: its container; several: a tab per thruster after a vessel overview
    (every thruster's state lanes and events)."""
    import rerun.blueprint as rrb
    roots = [roots] if isinstance(roots, str) else list(roots) or [""]
    panels = (rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"),
              rrb.TimePanel(timeline="sim_time", state="collapsed"))
    if len(roots) == 1:
        return rrb.Blueprint(thruster_blueprint(roots[0]), *panels)
    common = os.path.commonprefix([r.strip("/") + "/" for r in roots]).rsplit("/", 1)[0]
    base = "/" + common if common else "/"
    overview = rrb.Vertical(
        rrb.StateTimelineView(origin=base, contents=["/" + entity_path(r, "lanes/**") for r in roots],
                              name="states of every thruster: predicted, true, drive mode"),
        rrb.TextLogView(origin=base, contents=["/" + entity_path(r, "events") for r in roots],
                        name="events of every thruster"),
        name=f"{common or 'vessel'}: overview",
    )
    return rrb.Blueprint(rrb.Tabs(overview, *[thruster_blueprint(r, r.strip("/").rsplit("/", 1)[-1]) for r in roots]),
                         *panels)


def series_styles(forecast_horizons=()) -> dict:
    """Static styles of the monitor's series, keyed by entity path under a thruster root: every
    series named, and the state-valued ones coloured per state (STATE_COLORS). forecast_horizons: the
    forecaster's horizons [s] (its series submergence/hR_fc<h>) when the model has one."""
    import rerun as rr
    lines = {
        "signals/i_a": ("i_a [A]", 0xE41A1CFF), "signals/i_b": ("i_b [A]", 0x377EB8FF),
        "signals/i_c": ("i_c [A]", 0x4DAF4AFF), "signals/speed_rpm": ("speed [rpm]", 0xFFFFFFFF),
        "features/omega": ("omega: speed, filtered", None), "features/domega": ("domega: speed rate", None),
        "features/i_rms_raw": ("i_rms raw", None), "features/i_rms": ("i_rms: filtered", None),
        "features/di_rms": ("di_rms: rms rate", None),
        "state/predicted": (f"predicted state ({STATE_AXIS})", 0xFFFFFFFF),
        "state/truth": (f"true state ({STATE_AXIS})", 0xF0E442FF),
        "truth/level": ("true level (0 none, 1 partial, 2 full)", 0xF0E442FF),
        "truth/beta_T": ("beta_T: thrust ratio", 0x56B4E9FF),
        "submergence/true": ("true h/R (simulator)", 0xF0E442FF),
        "commands/mode": ("drive mode (0 normal, 1 adverse)", MODE_COLORS["adverse"]),
        "latency/end_to_end_us": ("end to end latency [us]", None),
    }
    for h, name in zip(forecast_horizons, forecast_names(forecast_horizons)):
        lines[f"submergence/{name}"] = (f"h/R forecast {'now' if h == 0 else f'+{h:g} s'}", None)
    out = {}
    for key, (name, color) in lines.items():
        out[key] = rr.SeriesLines(names=name, colors=color) if color is not None else rr.SeriesLines(names=name)
    for s in (1, 2, 3, 4):
        out[f"state/p/{s}"] = rr.SeriesLines(names=f"p({STATE_SHORT[s]})", colors=STATE_COLORS[s])
    lanes = rr.StateConfiguration(values=[str(s) for s in (1, 2, 3, 4)], labels=[state_label(s) for s in (1, 2, 3, 4)],
                                  colors=np.array([STATE_COLORS[s] for s in (1, 2, 3, 4)], np.uint32))
    out["lanes/predicted"] = lanes
    out["lanes/truth"] = lanes
    out["lanes/mode"] = rr.StateConfiguration(values=list(MODE_COLORS), labels=list(MODE_COLORS),
                                              colors=np.array(list(MODE_COLORS.values()), np.uint32))
    return out
