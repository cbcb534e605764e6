"""Batched Rerun logging for the ventilation monitor (the writer). What a recording looks like (colours,
blueprint, series styles) is monitor/recording_layout.py; reading one back monitor/recording_read.py;
`propvent review` monitor/review.py.

Written against rerun-sdk 0.41 (pinned <0.42 in pyproject): the column API
(`RecordingStream.send_columns`, `rr.TimeColumn`, `rr.Scalars.columns`), the Arrow
metadata used by `send_record_batch`, `StateChange`/`StateConfiguration` and the state timeline
view (unstable in 0.41), recording properties, and the file reader `rerun.chunk.RrdReader` all
change between Rerun versions.

Why batching: `rr.log` of one scalar costs ~25-55 us here; at 1,000 samples/s x ~15
signals that is most of a core. Buffered rows cost ~8-20 us per row of 10 scalars with
one log_rows call per sample, 2-10 us with 100-sample calls (`python -m
propvent.monitor.bench_recording`); each flush is a 1-5 ms spike in the caller's loop.
Size: docs/recordings.md (measured per hour, with and without decimation).

Timelines: every row carries "seq" (sequence, the sample counter), "sim_time" (duration,
seconds of simulated or drive time) and "wall_time" (timestamp, UTC: when the monitor processed
the sample). Data sent as columns gets no `log_time`/`log_tick`; text events, state changes and
static styles are sent as columns or static rows too.

What a recording holds (the monitor's layout, docs/recordings.md): per thruster
`<vessel>/<thruster>/` signals, features, state (predicted, truth, p/1..4), truth (level, beta_T),
lanes (predicted / true state and drive mode as named state changes), commands, latency, input/bad,
events (TextLog); static SeriesLines give every series a name and the states one colour each
(STATE_COLORS); recording properties (`/__properties/<name>`) describe the run.

Segments: with `segment_s`, mode "save" writes one .rrd per `segment_s` seconds into a folder
(`runs/demo.rrd` -> `runs/demo/demo-<start>-<pid>-00000.rrd`, ...), every segment a complete file
of the same recording id. A killed writer leaves only its last segment without a footer: every
finished one passes `rerun rrd verify`, and at most `segment_s` of data is lost. Static styles,
the recording name and the properties are sent again into every segment (a few kB each), so one
segment opened alone still has named series and properties; the blueprint is in the first only.

"""
from __future__ import annotations

import os
import shutil
import sys
import time
import uuid
import warnings
from pathlib import Path

import numpy as np

from .recording_layout import default_blueprint, entity_path

MODES = ("save", "spawn", "connect")
TIMELINES = ("seq", "sim_time", "wall_time")
LAYOUT_FILE = "blueprint.rbl"     # the recording's layout, beside its segments (Recorder._save_layout)

_SCALARS_META = {  # what rr.Scalars.columns() attaches (checked against 0.41 chunks)
    "rerun:kind": "data",
    "rerun:component": "Scalars:scalars",
    "rerun:component_type": "rerun.components.Scalar",
    "rerun:archetype": "rerun.archetypes.Scalars",
}


class _Group:
    """Pending rows of the calls that logged the same key set: seq/t/wall once, values (K, n)."""

    __slots__ = ("keys", "seqs", "ts", "walls", "vals")

    def __init__(self, keys: tuple) -> None:
        self.keys = keys
        self.seqs: list[np.ndarray] = []
        self.ts: list[np.ndarray] = []
        self.walls: list[np.ndarray] = []
        self.vals: list[np.ndarray] = []


def _stack(columns: dict, n: int) -> np.ndarray:
    """Column values as a (K, n) float64 copy, with an error naming the bad column."""
    try:
        v = np.array([*columns.values()], dtype=np.float64)
    except (ValueError, TypeError):
        v = None  # ragged, or scalars mixed with arrays: slow path below
    if v is not None:
        if v.ndim == 1 and n == 1:
            return v.reshape(-1, 1)
        if v.ndim == 2 and v.shape[1] == n:
            return v
    rows = []
    for key, values in columns.items():
        a = np.asarray(values, dtype=np.float64)
        if a.ndim > 1 or a.size != n:
            raise ValueError(f"log_rows: column {key!r} has shape {a.shape}, expected {n} values "
                             f"(one per seq)")
        rows.append(a.reshape(n))
    return np.array(rows, dtype=np.float64).reshape(len(rows), n)


def _walls(wall_ns, n: int, what: str) -> np.ndarray:
    """Wall-clock stamps (int64 ns since the Unix epoch), one per row; None = now for every row."""
    if wall_ns is None:
        return np.full(n, time.time_ns(), np.int64)
    w = np.array(wall_ns, dtype=np.int64, ndmin=1).reshape(-1)
    if w.shape[0] == 1 and n > 1:
        return np.full(n, w[0], np.int64)
    if w.shape[0] != n:
        raise ValueError(f"{what}: seq has {n} rows but wall_ns has {w.shape[0]}")
    return w


class Recorder:
    """Batched Rerun logging. Buffers rows and flushes every `flush_every` rows (rows = samples
    passed to log_rows since the last flush).

    target: mode "save": the .rrd path; mode "spawn": "" or a port ("9876") for the spawned
    viewer; mode "connect": a gRPC URL such as "rerun+http://127.0.0.1:9876/proxy" ("" = the
    Rerun default URL). target None disables the recorder in every mode: all methods are no-ops.

    method: "columns" (default): one rr.send_columns (Scalars column, timelines seq, sim_time and
    wall_time) per entity per flush. "record_batch": all entities of a flush that share
    their rows go in one Arrow record batch (send_record_batch, one chunk per entity, the
    same data and schema in the file) -- ~1.2-1.7x less time per row in
    monitor/bench_recording.py (flushes ~2x cheaper), but relies on Rerun's Arrow metadata
    convention (rerun:kind / rerun:component ...), which may change between versions.

    blueprint: True = default_blueprint(prefix), None/False = none, or a rrb.Blueprint.
    name: the recording's name in the viewer (send_recording_name).

    Connect mode with nothing listening: the constructor blocks ~5 s (Rerun's sink switch),
    logging does not block (Rerun buffers), and close() takes ~11 s and warns that the data
    was dropped. Start the recorder before the 1 kHz loop and close it after.

    A dedicated RecordingStream is used (never the global one), so several recorders and
    tests do not interfere. Entity paths are prefix + "/" + key (prefix "thr1" ->
    "thr1/signals/i_a"). NaN values are dropped at flush (an entity with NaN gaps just has
    fewer rows); inf is kept.
    """

    def __init__(self, target: str | os.PathLike | None, mode: str = "save", app_id: str = "propvent",
                 recording_id: str | None = None, flush_every: int = 200, prefix: str = "",
                 blueprint=True, method: str = "columns", close_timeout_s: float = 10.0,
                 segment_s: float | None = None, name: str | None = None) -> None:
        if mode not in MODES:
            raise ValueError(f"Recorder mode must be one of {MODES}, got {mode!r}")
        if method not in ("columns", "record_batch"):
            raise ValueError(f"Recorder method must be 'columns' or 'record_batch', got {method!r}")
        if int(flush_every) < 1:
            raise ValueError(f"flush_every must be >= 1, got {flush_every}")
        self.mode = mode
        self.method = method
        self.target = None if target is None else str(target)
        self.flush_every = int(flush_every)
        self.close_timeout_s = float(close_timeout_s)
        self.prefix = prefix
        self.enabled = target is not None
        self.closed = False
        self._groups: dict[tuple, _Group] = {}
        self._paths: dict[str, str] = {}  # key -> entity path
        self._pending = 0                  # rows logged since the last flush
        self.values_sent = 0               # scalars handed to Rerun (NaN excluded)
        self.events_sent = 0
        self.recording_id = None
        self.rec = None
        self.segment_s = float(segment_s) if segment_s and mode == "save" else None
        self.segments: list[str] = []
        self._static: dict[str, object] = {}      # entity path -> static archetype (styles), again per segment
        self._props: dict[str, object] = {}       # property name -> rr.AnyValues, again per segment
        self._name = name
        if not self.enabled:
            return

        if mode == "spawn" and not _has_display():
            # the viewer would exit at once (winit: no DISPLAY) after ~12 s of waiting
            raise RuntimeError("Recorder mode 'spawn' needs a display (DISPLAY / WAYLAND_DISPLAY is not "
                               "set): use mode='save' with an .rrd path and `propvent review FILE.rrd --web`, "
                               "or mode='connect' to a viewer running elsewhere")
        import rerun as rr
        self._rr = rr
        self.recording_id = str(recording_id or uuid.uuid4())
        # Explicit recording_id: the default one is shared by the whole process (and its
        # multiprocessing children), which would merge several recorders into one recording.
        self.rec = rr.RecordingStream(app_id, recording_id=self.recording_id,
                                      make_default=False, make_thread_default=False)
        bp = self._bp = default_blueprint(prefix) if blueprint is True else (blueprint or None)
        self._app_id = app_id
        if self.segment_s:
            folder = segment_folder(self.target)
            folder.mkdir(parents=True, exist_ok=True)
            self.target = str(folder)
            self._seg_name = f"{folder.name}-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}"
            self.rec = None
            self._open_segment()
            self._save_layout()
        elif mode == "save":
            Path(self.target).parent.mkdir(parents=True, exist_ok=True)
            self.rec.save(self.target, default_blueprint=bp)
        elif mode == "spawn":
            # rr.spawn searches PATH for `rerun`, which misses the venv's bin when the venv
            # is not activated: pass the CLI next to sys.executable if there is one.
            cli = _rerun_cli()
            rr.spawn(port=int(self.target or 9876), default_blueprint=bp, recording=self.rec,
                     executable_path=cli[0] if len(cli) == 1 else None)
        else:
            self.rec.connect_grpc(self.target or None, default_blueprint=bp)
        if name:
            self.rec.send_recording_name(str(name))

    def _open_segment(self) -> None:
        """The next segment file. One RecordingStream for the whole recording, its file sink switched
        (rerun 0.41: the old file is finished with its footer), and the blueprint in the first segment
        only: a new stream per segment, or a blueprint sent with every segment, each kept ~1 MB inside
        Rerun (measured: the monitor's RSS grew 3.5 MB a minute with 20 s segments). `propvent review`
        opens all segments of a run together, so the first segment's blueprint applies. The static
        styles, name and properties are sent again, so each segment is self-contained (a few kB)."""
        path = Path(self.target) / f"{self._seg_name}-{len(self.segments):05d}.rrd"
        if self.rec is None:
            self.rec = self._rr.RecordingStream(self._app_id, recording_id=self.recording_id,
                                                make_default=False, make_thread_default=False)
        first = not self.segments
        self.rec.save(str(path), default_blueprint=None if self.segments else self._bp)
        self.segments.append(str(path))
        self._seg_t0 = time.monotonic()
        if not first:
            self._resend_static()

    def _save_layout(self) -> None:
        """The blueprint also as `blueprint.rbl` beside the segments, which `propvent review` opens after
        them: the viewer takes a blueprint file as the recording's active layout, while the one inside the
        first segment is only its default, and the web viewer sometimes laid out the data before that
        arrived (its automatic layout, 2 of 4 headless-Chromium runs: tests/test_browser.py)."""
        if self.segment_s and self._bp is not None:
            tmp = Path(self.target) / ".blueprint.rbl.tmp"
            self._bp.save(self._app_id, str(tmp))
            os.replace(tmp, Path(self.target) / LAYOUT_FILE)

    def _resend_static(self) -> None:
        if self._name:
            self.rec.send_recording_name(str(self._name))
        for path, arch in self._static.items():
            self.rec.log(path, arch, static=True)
        for pname, values in self._props.items():
            self.rec.send_property(pname, values)

    def _rotate(self) -> None:
        """Start the next segment every segment_s s."""
        if self.segment_s and time.monotonic() - self._seg_t0 >= self.segment_s:
            self._open_segment()

    def _path(self, key: str) -> str:
        p = self._paths.get(key)
        if p is None:
            p = self._paths[key] = entity_path(self.prefix, key)
        return p

    # ------------------------------------------------------------------ static data and properties
    def log_static(self, key: str, archetype) -> None:
        """A static archetype at prefix/key (a SeriesLines name and colour, a StateConfiguration):
        sent now and again at the start of every later segment."""
        if not self.enabled:
            return
        path = self._path(key)
        self._static[path] = archetype
        self.rec.log(path, archetype, static=True)

    def send_blueprint(self, blueprint) -> None:
        """Replace the viewer's layout (e.g. a tab for a thruster discovered while recording)."""
        if self.rec is not None and not self.closed:
            self.rec.send_blueprint(blueprint)
            self._bp = blueprint
            self._save_layout()

    def set_property(self, name: str, values: dict) -> None:
        """A recording property (shown by the viewer with the recording; `/__properties/<name>` in the
        file): {field: str | int | float | bool}; None values are left out. Sent now and into every
        later segment; setting a name again replaces it (latest wins)."""
        if not self.enabled:
            return
        clean = {str(k): v for k, v in values.items() if v is not None}
        if not clean:
            return
        arch = self._rr.AnyValues(**clean)
        self._props[name] = arch
        self.rec.send_property(name, arch)

    # ------------------------------------------------------------------ logging
    def log_rows(self, seq, t_sim, columns: dict, wall_ns=None) -> None:
        """Buffer scalar rows. seq: int sample numbers (1-D array, or one int), t_sim: seconds
        of simulated time (same length), wall_ns: UTC ns since the epoch when each row was
        measured or processed (same length, one value for all, or None = now), columns: {key:
        values of the same length (or one number per key for a single row)}; a key may be absent
        from some calls. Values are copied, so callers may reuse their arrays."""
        if not self.enabled:
            return
        if self.closed:
            raise RuntimeError("Recorder.log_rows after close()")
        seq = np.array(seq, dtype=np.int64, ndmin=1).reshape(-1)
        t = np.array(t_sim, dtype=np.float64, ndmin=1).reshape(-1)
        n = seq.shape[0]
        if t.shape[0] != n:
            raise ValueError(f"log_rows: seq has {n} rows but t_sim has {t.shape[0]}")
        if n == 0 or not columns:
            return
        w = _walls(wall_ns, n, "log_rows")
        vals = _stack(columns, n)
        keys = tuple(columns)
        g = self._groups.get(keys)
        if g is None:
            g = self._groups[keys] = _Group(keys)
        g.seqs.append(seq)
        g.ts.append(t)
        g.walls.append(w)
        g.vals.append(vals)
        self._pending += n
        if self._pending >= self.flush_every:
            self.flush()

    def log_event(self, seq: int, t_sim: float, path: str, text: str, level: str = "INFO",
                  wall_ns: int | None = None) -> None:
        """A text event (ventilation onset, switch, command, warning) at (seq, t_sim, wall_ns; None =
        now); sent at once (not buffered), as a one-row TextLog column on the same timelines."""
        self.log_events(path, [seq], [t_sim], [text], [level], None if wall_ns is None else [wall_ns])

    def log_events(self, path: str, seq, t_sim, texts, levels, wall_ns=None) -> None:
        """Several text events of one entity in one column (sent at once)."""
        if not self.enabled or not len(texts):
            return
        if self.closed:
            raise RuntimeError("Recorder.log_event after close()")
        self._rotate()
        levels = ["WARN" if str(lv).upper() == "WARNING" else str(lv).upper() for lv in levels]
        seq = np.array(seq, dtype=np.int64, ndmin=1).reshape(-1)
        rr = self._rr
        self.rec.send_columns(
            self._path(path),
            indexes=self._indexes(seq, _ns1(t_sim, seq.size), _walls(wall_ns, seq.size, "log_events")),
            columns=rr.TextLog.columns(text=[str(x) for x in texts], level=levels),
        )
        self.events_sent += len(texts)

    def log_states(self, key: str, seq, t_sim, states, wall_ns=None) -> None:
        """State changes (rr.StateChange: one row where the state changes, shown as a lane by the
        state timeline view; the labels and colours come from the entity's StateConfiguration)."""
        if not self.enabled or not len(states):
            return
        self._rotate()
        seq = np.array(seq, dtype=np.int64, ndmin=1).reshape(-1)
        self.rec.send_columns(self._path(key), indexes=self._indexes(seq, _ns1(t_sim, seq.size), _walls(wall_ns, seq.size, key)),
                              columns=self._rr.StateChange.columns(state=[str(s) for s in states]))

    def _indexes(self, seq: np.ndarray, ns: np.ndarray, wall: np.ndarray) -> list:
        rr = self._rr
        return [rr.TimeColumn("seq", sequence=seq), rr.TimeColumn("sim_time", duration=ns),
                rr.TimeColumn("wall_time", timestamp=wall.astype("datetime64[ns]"))]

    def _send_columns(self, key: str, indexes: list, v: np.ndarray) -> None:
        self.rec.send_columns(self._path(key), indexes=indexes, columns=self._rr.Scalars.columns(scalars=v))

    def _send_batch(self, keys: list[str], seq: np.ndarray, ns: np.ndarray, wall: np.ndarray,
                    vals: list[np.ndarray]) -> None:
        import pyarrow as pa
        fields = [pa.field("seq", pa.int64(), metadata={"rerun:kind": "index", "rerun:index_name": "seq"}),
                  pa.field("sim_time", pa.duration("ns"),
                           metadata={"rerun:kind": "index", "rerun:index_name": "sim_time"}),
                  pa.field("wall_time", pa.timestamp("ns"),
                           metadata={"rerun:kind": "index", "rerun:index_name": "wall_time"})]
        arrays = [pa.array(seq, pa.int64()), pa.array(ns, pa.duration("ns")),
                  pa.array(wall.astype("datetime64[ns]"), pa.timestamp("ns"))]
        for key, v in zip(keys, vals):
            ep = "/" + self._path(key)
            fields.append(pa.field(f"{ep}:Scalars:scalars", pa.float64(),
                                   metadata={**_SCALARS_META, "rerun:entity_path": ep}))
            arrays.append(pa.array(v, pa.float64()))
        batch = pa.RecordBatch.from_arrays(arrays, schema=pa.schema(fields))
        self.rec.send_record_batch(batch, index=list(TIMELINES))

    def flush(self) -> None:
        """Send everything buffered to Rerun (called automatically every flush_every rows)."""
        if not self.enabled or not self._pending:
            return
        self._rotate()
        groups, self._groups, self._pending = self._groups, {}, 0
        for g in groups.values():
            if len(g.seqs) == 1:
                seq, t, w, vals = g.seqs[0], g.ts[0], g.walls[0], g.vals[0]
            else:
                seq, t, w = np.concatenate(g.seqs), np.concatenate(g.ts), np.concatenate(g.walls)
                vals = np.concatenate(g.vals, axis=1)
            ns = _ns(t)
            nan = np.isnan(vals)
            has_nan = nan.any(axis=1)
            dense = [j for j in range(len(g.keys)) if not has_nan[j]]
            if self.method == "record_batch" and dense:
                self._send_batch([g.keys[j] for j in dense], seq, ns, w, [vals[j] for j in dense])
                self.values_sent += len(dense) * seq.size
                dense = []
            if dense:
                indexes = self._indexes(seq, ns, w)  # the same time columns for every dense entity
                for j in dense:
                    self._send_columns(g.keys[j], indexes, vals[j])
                self.values_sent += len(dense) * seq.size
            for j in np.flatnonzero(has_nan):
                keep = ~nan[j]
                if keep.any():
                    self._send_columns(g.keys[j], self._indexes(seq[keep], ns[keep], w[keep]), vals[j][keep])
                    self.values_sent += int(keep.sum())

    def close(self) -> None:
        """Flush the buffers, then flush and disconnect the stream: the .rrd is complete
        (footer written) and readable once this returns. Idempotent."""
        if not self.enabled or self.closed:
            self.closed = True
            return
        try:
            self.flush()
            try:
                self.rec.flush(timeout_sec=self.close_timeout_s)
            except RuntimeError as e:  # e.g. connect mode and the viewer/server is gone
                warnings.warn(f"Recorder.close: Rerun flush failed, data may be lost: {e}", RuntimeWarning,
                              stacklevel=2)
            self.rec.disconnect()
        finally:
            self.closed = True

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _ns1(t_seconds, n: int) -> np.ndarray:
    """_ns of one value or n values, always n of them (1-D)."""
    t = np.array(t_seconds, dtype=np.float64, ndmin=1).reshape(-1)
    if t.size != n:
        raise ValueError(f"{n} rows but {t.size} sim_time values")
    return _ns(t)


def _ns(t_seconds) -> np.ndarray:
    """Seconds -> timedelta64[ns], rounded (rr.TimeColumn truncates float seconds)."""
    return np.rint(np.asarray(t_seconds, dtype=np.float64) * 1e9).astype(np.int64).astype("timedelta64[ns]")


def _rerun_cli() -> list[str]:
    """The `rerun` CLI of this environment: next to sys.executable, else PATH, else -m."""
    exe = Path(sys.executable).parent / "rerun"
    if exe.exists():
        return [str(exe)]
    found = shutil.which("rerun")
    return [found] if found else [sys.executable, "-m", "rerun_cli"]


def _has_display() -> bool:
    if sys.platform.startswith("linux") or "bsd" in sys.platform:
        return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    return True


def segment_folder(target) -> Path:
    """Where the segments of recording `target` go: runs/demo.rrd -> runs/demo/."""
    p = Path(target)
    return p.with_suffix("") if p.suffix == ".rrd" else p
