"""Reading Rerun recordings back (no viewer, no screen): one .rrd or the segments of a run summarized
(entities, rows, timelines, properties, the text events), and the summary as text (`propvent review
--summary`). The writer is monitor/recording.py."""
from __future__ import annotations

import datetime as _dt
import os
import re
import warnings
from pathlib import Path

from .recording import LAYOUT_FILE, TIMELINES, segment_folder


def _thruster_of(entity: str) -> str:
    """'/fantasy/pod1/commands/events' -> 'fantasy/pod1' (the monitor's entity root)."""
    parts = entity.strip("/").split("/")
    for tail in (("commands", "events"), ("events",)):
        if len(parts) >= len(tail) and tuple(parts[-len(tail):]) == tail:
            return "/".join(parts[:-len(tail)])
    return "/".join(parts[:-1])


def _first(v):
    return v[0] if isinstance(v, list) and len(v) == 1 else v


def summarize(path: str | os.PathLike) -> dict:
    """Read an .rrd back (no viewer, no screen) with rerun.chunk.RrdReader.

    Returns {"path", "application_id", "recording_id", "name", "num_chunks", "total_rows",
    "seq": (min, max) | None, "sim_time": (min_s, max_s) | None, "wall_time": (min_ns, max_ns) | None,
    "timelines": [names], "properties": {name: {field: value}},
    "entities": {entity_path: {"rows", "chunks", "components", "seq", "sim_time", "wall_time",
                               "static": [static components], "names": [series / state labels]}},
    "events": [{"seq", "sim_time", "wall_time", "entity", "thruster", "level", "text"}]}
    for the first recording store; the blueprint store is left out and the /__properties
    entities are read into "properties". Entity paths start with "/".
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"recording file not found: {path}")
    import pyarrow.compute as pc
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    recs = reader.recordings()
    if not recs:
        raise ValueError(f"{path}: no recording store in this file")
    store = recs[0]
    entities: dict[str, dict] = {}
    props: dict[str, dict] = {}
    events: list[dict] = []
    timelines: set[str] = set()
    num_chunks = 0

    def widen(old, lo, hi):
        return (lo, hi) if old is None else (min(old[0], lo), max(old[1], hi))

    def entity(ep):
        return entities.setdefault(ep, {"rows": 0, "chunks": 0, "components": set(), "seq": None,
                                        "sim_time": None, "wall_time": None, "static": set(), "names": []})

    for chunk in reader.stream(store=store):
        ep = chunk.entity_path
        rb = chunk.to_record_batch()
        data_cols = [n for n in rb.schema.names if n not in TIMELINES and n not in ("log_time", "log_tick")
                     and not n.startswith("rerun.controls")]
        if ep.startswith("/__properties"):
            name = ep[len("/__properties"):].strip("/") or "recording"
            d = props.setdefault(name, {})
            for n in data_cols:
                vals = [v for v in rb.column(n).to_pylist() if v is not None]
                if vals:
                    d[n.split(":", 1)[-1] if name == "recording" else n] = _first(vals[-1])
            continue
        num_chunks += 1
        e = entity(ep)
        e["chunks"] += 1
        if chunk.is_static:
            e["static"].update(data_cols)
            for n in ("SeriesLines:names", "StateConfiguration:labels"):
                if n in data_cols:
                    vals = [v for v in rb.column(n).to_pylist() if v]
                    if vals:
                        e["names"] = list(vals[-1])
            continue
        e["rows"] += chunk.num_rows
        e["components"].update(data_cols)
        if chunk.num_rows == 0:
            continue
        names = set(rb.schema.names)
        timelines.update(names & set(TIMELINES))
        if "seq" in names:
            mm = pc.min_max(rb.column("seq"))
            e["seq"] = widen(e["seq"], int(mm["min"].as_py()), int(mm["max"].as_py()))
        if "sim_time" in names:
            mm = pc.min_max(rb.column("sim_time").cast("int64"))  # duration[ns]
            e["sim_time"] = widen(e["sim_time"], mm["min"].as_py() / 1e9, mm["max"].as_py() / 1e9)
        if "wall_time" in names:
            mm = pc.min_max(rb.column("wall_time").cast("int64"))  # timestamp[ns]
            e["wall_time"] = widen(e["wall_time"], int(mm["min"].as_py()), int(mm["max"].as_py()))
        if "TextLog:text" in names:
            n = rb.num_rows
            col = {k: (rb.column(k).cast("int64").to_pylist() if k in names else [None] * n) for k in TIMELINES}
            texts = rb.column("TextLog:text").to_pylist()
            levels = rb.column("TextLog:level").to_pylist() if "TextLog:level" in names else [None] * n
            for i in range(n):
                events.append({"seq": col["seq"][i],
                               "sim_time": None if col["sim_time"][i] is None else col["sim_time"][i] / 1e9,
                               "wall_time": col["wall_time"][i], "entity": ep, "thruster": _thruster_of(ep),
                               "level": _first(levels[i]) or "", "text": " ".join(texts[i] or [])})

    span = dict.fromkeys(TIMELINES)      # each timeline's range over every entity
    for e in entities.values():
        e["components"] = sorted(e["components"])
        e["static"] = sorted(e["static"])
        for k in TIMELINES:
            if e[k] is not None:
                span[k] = widen(span[k], *e[k])
    rec_props = props.pop("recording", {})
    return {
        "path": str(path),
        "files": [str(path)],
        "application_id": store.application_id,
        "recording_id": store.recording_id,
        "name": rec_props.get("name"),
        "num_chunks": num_chunks,
        "total_rows": sum(e["rows"] for e in entities.values()),
        **span,
        "timelines": [t for t in TIMELINES if t in timelines],
        "properties": dict(sorted(props.items())),
        "entities": dict(sorted(entities.items())),
        "events": _sort_events(events),
    }


def _sort_events(events: list[dict]) -> list[dict]:
    """Wall clock first (one order across stream restarts and thrusters), then sim time and seq."""
    big = float("inf")
    return sorted(events, key=lambda ev: (big if ev["wall_time"] is None else ev["wall_time"],
                                          big if ev["sim_time"] is None else ev["sim_time"],
                                          -1 if ev["seq"] is None else ev["seq"], ev["thruster"]))


def summarize_files(files) -> dict:
    """summarize() of every file (the segments of one run) merged into one: rows and chunks added,
    ranges widened, events and properties of all segments (a later segment's property wins).
    Unreadable files are listed in "unreadable" as (path, reason); ValueError if none was read."""
    files = [Path(f) for f in files]
    parts, bad = [], []
    for f in files:
        # Rerun's own warnings (a file without footer) would print with a stray source line: they become
        # part of the reason a file could not be read, one line, or are dropped when it was read
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                parts.append(summarize(f))
            except Exception as e:  # corrupt / not an .rrd / truncated
                why = str(e).splitlines()[0][:200] if str(e) else type(e).__name__
                notes = [str(w.message).split(". ")[0][:160] for w in caught]
                bad.append((str(f), why + "".join(f" ({n})" for n in notes)))
    if not parts:
        raise ValueError("no readable recording: " + "; ".join(f"{f}: {why}" for f, why in bad))

    def widen(a, b):
        if a is None or b is None:
            return a if b is None else b
        return (min(a[0], b[0]), max(a[1], b[1]))

    out = dict(parts[0])
    out["files"] = [p["path"] for p in parts]
    out["path"] = str(files[0].parent) if len(files) > 1 else str(files[0])
    out["unreadable"] = bad
    ents: dict[str, dict] = {}
    props: dict[str, dict] = {}
    events: list[dict] = []
    tl: set[str] = set()
    for p in parts:
        for ep, e in p["entities"].items():
            m = ents.get(ep)
            if m is None:
                ents[ep] = {**e, "components": list(e["components"]), "static": list(e["static"])}
                continue
            m["rows"] += e["rows"]
            m["chunks"] += e["chunks"]
            m["components"] = sorted(set(m["components"]) | set(e["components"]))
            m["static"] = sorted(set(m["static"]) | set(e["static"]))
            m["names"] = e["names"] or m["names"]
            for k in TIMELINES:
                m[k] = widen(m[k], e[k])
        for name, d in p["properties"].items():
            props.setdefault(name, {}).update(d)
        events += p["events"]
        tl.update(p["timelines"])
        for k in TIMELINES:
            out[k] = widen(out[k], p[k])     # out starts as parts[0]: widening it by itself changes nothing
        out["name"] = out["name"] or p["name"]
    out["entities"] = dict(sorted(ents.items()))
    out["properties"] = dict(sorted(props.items()))
    out["events"] = _sort_events(events)
    out["timelines"] = [t for t in TIMELINES if t in tl]
    out["num_chunks"] = sum(p["num_chunks"] for p in parts)
    out["total_rows"] = sum(e["rows"] for e in ents.values())
    return out


def _utc(ns) -> str:
    if ns is None:
        return "-"
    return _dt.datetime.fromtimestamp(ns / 1e9, _dt.timezone.utc).strftime("%Y-%m-%d %H:%M:%S.%f")[:-3]


def format_events(events: list[dict], limit: int = 0) -> list[str]:
    """The events as lines: wall clock (UTC), sim time, seq, thruster, level, text."""
    if not events:
        return ["  events: none"]
    shown = events if not limit or limit >= len(events) else events[:limit]
    lines = [f"  events ({len(events)}):",
             f"    {'wall_time (UTC)':<23}  {'sim_time':>10}  {'seq':>9}  {'thruster':<14}  {'level':<5}  text"]
    for ev in shown:
        sim = "-" if ev["sim_time"] is None else f"{ev['sim_time']:.3f} s"
        seq = "-" if ev["seq"] is None else str(ev["seq"])
        lines.append(f"    {_utc(ev['wall_time']):<23}  {sim:>10}  {seq:>9}  {ev['thruster'] or '-':<14}  "
                     f"{ev['level']:<5}  {ev['text']}")
    if len(shown) < len(events):
        lines.append(f"    ... {len(events) - len(shown)} more (--max-events 0 lists all)")
    return lines


def format_summary(s: dict, max_events: int = 0) -> str:
    """The summary as readable text: header, properties, entity table, then the events."""
    def rng(r, fmt):
        return "-" if r is None else f"{fmt(r[0])} .. {fmt(r[1])}"

    files = s.get("files", [s["path"]])
    head = f"recording {s['path']}" + (f"  ({len(files)} segments)" if len(files) > 1 else "")
    lines = [
        head,
        f"  name {s.get('name') or '-'}",
        f"  application_id {s['application_id']}, recording_id {s['recording_id']}",
        f"  {len(s['entities'])} entities, {s['total_rows']} rows in {s['num_chunks']} chunks",
        f"  timelines {', '.join(s.get('timelines') or []) or '-'}: seq {rng(s['seq'], str)}, "
        f"sim_time {rng(s['sim_time'], lambda x: f'{x:.3f} s')}, wall_time {rng(s.get('wall_time'), _utc)} UTC",
    ]
    if s.get("properties"):
        lines.append("  properties:")
        for name, d in s["properties"].items():
            lines.append(f"    {name}: " + ", ".join(f"{k}={v}" for k, v in d.items()))
    lines.append("")
    width = max([len(ep) for ep in s["entities"]] + [6])
    lines.append(f"  {'entity':<{width}}  {'rows':>8}  {'seq range':>17}  {'sim_time range (s)':>21}  components  [name]")
    for ep, e in s["entities"].items():
        label = f"  [{'; '.join(e['names'])}]" if e.get("names") else ""
        lines.append(f"  {ep:<{width}}  {e['rows']:>8}  {rng(e['seq'], str):>17}  "
                     f"{rng(e['sim_time'], lambda x: f'{x:.3f}'):>21}  {', '.join(e['components']) or '-'}{label}")
    lines.append("")
    lines += format_events(s.get("events", []), max_events)
    return "\n".join(lines)


_SEGMENT = re.compile(r"^(?P<run>.+)-(?P<i>\d{5})\.rrd$")


def layout_file(path) -> list[Path]:
    """The recording's blueprint file beside its segments ([] if it has none: an older recording)."""
    files = recording_files(path)
    f = files[0].parent / LAYOUT_FILE if files else None
    return [f] if f is not None and f.is_file() else []


def recording_files(path) -> list[Path]:
    """The .rrd files PATH stands for: a folder (all its .rrd, in order), one segment (all segments
    of the same run), a plain recording, or the target a segmented recorder was given."""
    p = Path(path)
    if not p.exists() and segment_folder(p).is_dir():
        p = segment_folder(p)
    if p.is_dir():
        return sorted(p.glob("*.rrd"))
    if not p.is_file():
        return []
    m = _SEGMENT.match(p.name)
    if m:
        return sorted(p.parent.glob(f"{glob_escape(m['run'])}-[0-9][0-9][0-9][0-9][0-9].rrd"))
    return [p]


def glob_escape(text: str) -> str:
    return re.sub(r"([*?\[])", r"[\1]", text)
