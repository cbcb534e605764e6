"""Issue 21 item 8: `propvent review --web` reviewed in a real browser.

`make browser-test` runs this file (it installs the [browser] extra, Playwright; the browser is
Debian's `chromium`, which it does not install: `apt-get install chromium`). `make test` does not: pyproject's
addopts deselect the `browser` marker, and without Playwright or the browser every test here skips, naming
what is missing. Software rendering is slow (the viewer takes about 2 minutes to show a 20 s recording on
2 cores), so the timeouts are generous: PROPVENT_BROWSER_TIMEOUT seconds (default 600) for the page.

A 20 s `propvent demo` (condition 12: full ventilation at 1.3 s and 12.4 s, one switch to adverse) is served
with `propvent review DIR --web` on free ports and opened in headless Chromium with software GL
(ANGLE on SwiftShader). The Rerun 0.41 web viewer draws everything into one canvas, so there is no DOM text;
what it does expose, and what the tests read:

- `window._handle.viewer_state()`: the viewer's own report (`GetViewerStateResponse` of its Viewer Control
  API, protobuf, decoded here field by field): the open recording with the range of each timeline, and the
  views of its current blueprint with their names, classes, origins, whether visible, and the warnings or
  errors each reported when last drawn.
- `window._handle.inspect(GetTree)`: egui's AccessKit tree of the last frame drawn (the `egui_inspection`
  protocol, MessagePack): every widget the viewer laid out with its role, label and bounds, e.g. one `pane`
  per view, labelled with the view's name, and the events table's cells.
- the page's screenshot (pixels), cropped to the panes' bounds from that tree.

Checked: the viewer received the whole recording (its `seq` timeline ends at the recording's last sample, and
the selection panel counts at least the rows the .rrd files hold: a timeline's range is complete long before
the chunks in between have arrived);
its blueprint holds exactly the views propvent.monitor.recording.thruster_blueprint defines (name, class, origin), all
visible, none reporting an error; each of them is laid out as a pane of at least 100 x 100 points inside the
page and its pixels are not blank; the state lanes are drawn in the states' colours (the true lane in none and
full ventilation, the drive mode lane in normal and adverse); the events table shows its columns and the
recording's first event; a click on the selection panel's toggle opens it on the recording, listing its
properties (run, model, software, summary: headings, keys, values). Not checked: the curves' shapes, and any text painted into a plot (axis labels, legends, lane labels),
which the viewer does not expose and which only OCR could read.
"""
from __future__ import annotations

import importlib.util
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import pytest

from conftest import ROOT, propvent_cmd

CHROMIUM = os.environ.get("PROPVENT_CHROMIUM", "/usr/bin/chromium")
TIMEOUT = float(os.environ.get("PROPVENT_BROWSER_TIMEOUT", "600"))
# where to keep the last screenshot (docs/review_web.png was made this way); default: the test's tmp folder
SHOT = os.environ.get("PROPVENT_BROWSER_SHOT")
DURATION_S = 20
VIEWPORT = {"width": 1600, "height": 900}
# as root in a container: no sandbox; no GPU: software GL (ANGLE on SwiftShader); no network but loopback
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--use-gl=angle", "--use-angle=swiftshader",
                 "--enable-unsafe-swiftshader", "--disable-quic", "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync"]

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(importlib.util.find_spec("playwright") is None,
                       reason="needs Playwright: `make browser-test` installs the [browser] extra"),
    pytest.mark.skipif(not os.access(CHROMIUM, os.X_OK),
                       reason=f"needs Chromium at {CHROMIUM} (`apt-get install chromium`, or PROPVENT_CHROMIUM=PATH)"),
]


# --- the two encodings the viewer answers in -----------------------------------------------------------------

def _varint(b: bytes, i: int) -> tuple[int, int]:
    r = s = 0
    while True:
        c = b[i]
        i += 1
        r |= (c & 0x7F) << s
        s += 7
        if c < 0x80:
            return r, i


def pb_fields(b: bytes) -> list[tuple[int, object]]:
    """One protobuf message's fields in order, as (number, int | bytes): the wire format, no schema."""
    i, out = 0, []
    while i < len(b):
        key, i = _varint(b, i)
        kind = key & 7
        if kind == 0:
            v, i = _varint(b, i)
        elif kind == 2:
            n, i = _varint(b, i)
            v, i = b[i:i + n], i + n
        elif kind in (1, 5):
            n = 8 if kind == 1 else 4
            v, i = b[i:i + n], i + n
        else:
            raise ValueError(f"protobuf wire type {kind} at byte {i}")
        out.append((key >> 3, v))
    return out


def _pb(b: bytes, number: int) -> list:
    return [v for n, v in pb_fields(b) if n == number]


def decode_viewer_state(b: bytes) -> dict:
    """The parts of Rerun 0.41's `GetViewerStateResponse` (rerun/v1alpha1/viewer_control.proto) used here:
    2 active_store_id; 3 recordings {1 store_id, 2 timelines {1 timeline {1 name}, 3 time_range {1 min, 2 max}}};
    5 views {1 view_id, 2 class, 3 name, 4 origin, 5 visible, 6 reports {1 severity, 2 summary}}; 6 version."""
    def text(v):
        return v.decode() if isinstance(v, bytes) else v
    recordings = []
    for rec in _pb(b, 3):
        ranges = {}
        for tl in _pb(rec, 2):
            name = text(_pb(_pb(tl, 1)[0], 1)[0])
            rng = _pb(tl, 3)
            ranges[name] = (dict(pb_fields(rng[0])).get(1, 0), dict(pb_fields(rng[0])).get(2, 0)) if rng else None
        recordings.append({"store_id": text(_pb(rec, 1)[0]), "ranges": ranges})
    views = []
    for v in _pb(b, 5):
        f = dict(pb_fields(v))
        views.append({"id": text(f.get(1, b"")), "class": text(f.get(2, b"")), "name": text(f.get(3, b"")),
                      "origin": text(f.get(4, b"")), "visible": bool(f.get(5, 0)),
                      "reports": [(text(dict(pb_fields(r)).get(1, b"")), text(dict(pb_fields(r)).get(2, b"")))
                                  for r in _pb(v, 6)]})
    return {"active": text((_pb(b, 2) or [None])[0]), "recordings": recordings, "views": views,
            "version": text((_pb(b, 6) or [None])[0])}


def decode_tree(b: bytes) -> list[dict]:
    """egui_inspection's `Response::Tree {step, pixels_per_point, accesskit}` (MessagePack, structs as arrays):
    the AccessKit nodes as {role, label, value, bounds (x0, y0, x1, y1 in points)}."""
    import msgpack
    reply = msgpack.unpackb(b, strict_map_key=False)
    if "Tree" not in reply:
        raise AssertionError(f"egui_inspection answered {str(reply)[:300]}")
    _, ppp, update = reply["Tree"]
    nodes = []
    for _, node in (update or [[]])[0]:
        role, props = node[0], node[-1]
        nodes.append({"role": role, "label": props.get("label"), "value": props.get("value"),
                      "bounds": props.get("bounds"), "ppp": ppp})
    return nodes


# --- the recording, the server, the browser -------------------------------------------------------------------

@pytest.fixture(scope="module")
def demo_recording(tmp_path_factory):
    from propvent.core import net
    from propvent.monitor.recording_read import recording_files, summarize_files
    out = tmp_path_factory.mktemp("browser")
    rec = out / "demo"
    r = subprocess.run(propvent_cmd("demo", "--duration", str(DURATION_S), "--condition", "12",
                                    "--listen", f"tcp/127.0.0.1:{net.free_port()}", "--rerun", str(rec)),
                       capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
    summary = summarize_files(recording_files(rec))
    assert any("full ventilation onset" in e["text"] for e in summary["events"]), "the demo had no full ventilation"
    assert "summary" in summary["properties"], f"the monitor did not close its recording (no summary property):\n{r.stdout}"
    return rec, summary


@pytest.fixture(scope="module")
def web_url(demo_recording):
    """`propvent review DIR --web` on free ports, as a user runs it; stopped with SIGINT (Ctrl-C) at the end."""
    from propvent.core import net
    rec, _ = demo_recording
    proc = subprocess.Popen(propvent_cmd("review", str(rec), "--web", "--web-port", str(net.free_port()),
                                         "--grpc-port", str(net.free_port())),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                            start_new_session=True)
    lines: list[str] = []
    found = threading.Event()

    def read():
        for line in proc.stdout:
            lines.append(line)
            if line.strip().startswith("open http"):
                found.set()
        found.set()
    threading.Thread(target=read, daemon=True).start()
    try:
        found.wait(120)
        urls = [ln.split()[1] for ln in lines if ln.strip().startswith("open http")]
        assert urls, f"propvent review --web printed no URL:\n{''.join(lines)}\n{proc.stderr.read() if proc.poll() is not None else ''}"
        yield urls[0]
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)      # its own session: the review and its rerun child
                proc.wait()
        assert proc.returncode == 0, f"propvent review --web exited {proc.returncode} on SIGINT"


class Viewer:
    def __init__(self, page):
        self.page = page

    def state(self) -> dict:
        return decode_viewer_state(bytes(self.page.evaluate("() => Array.from(window._handle.viewer_state())")))

    def tree(self) -> list[dict]:
        import msgpack
        return decode_tree(bytes(self.page.evaluate(
            "async (b) => Array.from(await window._handle.inspect(new Uint8Array(b)))", list(msgpack.packb("GetTree")))))

    def screenshot(self, path: Path):
        from PIL import Image
        self.page.screenshot(path=str(path), timeout=300_000)
        return Image.open(path).convert("RGB")


def expected_views(thruster: str = "fantasy/pod1") -> list:
    import rerun.blueprint as rrb
    from propvent.monitor.recording_layout import thruster_blueprint

    def walk(c):
        for x in getattr(c, "contents", None) or []:
            yield from ([x] if isinstance(x, rrb.View) else walk(x))
    return list(walk(thruster_blueprint(thruster)))


def click(page, tree: list[dict], label: str) -> None:
    """A mouse click in the middle of the button the tree labels `label`."""
    hits = [n["bounds"] for n in tree if n["role"] == "button" and n["label"] == label and n["bounds"]]
    assert hits, f"no button {label!r} in the viewer"
    x0, y0, x1, y1 = hits[0]
    page.mouse.click((x0 + x1) / 2, (y0 + y1) / 2)


def text_of(node: dict) -> str | None:
    """A node's text: in the viewer's AccessKit tree (rerun 0.41) a label's text is its `value`, a button's its `label`."""
    return node["label"] or node["value"]


def labelled_value(tree: list[dict], name: str) -> int | None:
    """The number on the row the selection panel labels `name` (e.g. `Rows  380 150`), or None: the
    nearest label right of the one reading `name`, on its line."""
    heads = [n["bounds"] for n in tree if n["role"] == "label" and text_of(n) == name and n["bounds"]]
    if not heads:
        return None
    y = (heads[0][1] + heads[0][3]) / 2
    values = sorted((n for n in tree if n["role"] == "label" and n["bounds"] and n["bounds"][0] > heads[0][2]
                     and n["bounds"][1] <= y <= n["bounds"][3]), key=lambda n: n["bounds"][0])
    digits = "".join(ch for ch in (text_of(values[0]) or "") if ch.isdigit()) if values else ""
    return int(digits) if digits else None


def panes(tree: list[dict]) -> dict:
    return {n["label"]: n["bounds"] for n in tree if n["role"] == "pane" and n["label"] and n["bounds"]}


@pytest.fixture(scope="module")
def viewer(web_url, demo_recording, tmp_path_factory):
    """The page opened and waited on until the viewer has laid out every view; the selection panel opened by a
    click on its toggle and waited on until it counts every row of the recording: its tree and a screenshot
    (PROPVENT_BROWSER_SHOT: where to keep that one); the panel closed again: the default layout's tree and
    screenshot."""
    from playwright.sync_api import sync_playwright
    _, summary = demo_recording
    last_seq = summary["seq"][1]
    names = {v.name for v in expected_views()}
    profile = tempfile.mkdtemp(prefix="propvent-chromium-")      # a fresh profile each run
    shot = Path(SHOT) if SHOT else tmp_path_factory.mktemp("shot") / "review_web.png"
    t0 = time.monotonic()
    try:
        with sync_playwright() as pw:
            ctx = pw.chromium.launch_persistent_context(
                profile, executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS, viewport=VIEWPORT,
                color_scheme="light", timeout=120_000)
            try:
                page = ctx.pages[0] if ctx.pages else ctx.new_page()
                errors: list[str] = []
                page.on("pageerror", lambda e: errors.append(str(e)))
                page.goto(web_url, timeout=120_000)
                page.wait_for_function("() => !!window._handle", timeout=TIMEOUT * 1000)
                v = Viewer(page)
                state = tree = None
                while time.monotonic() - t0 < TIMEOUT:             # the recording arrives, then the layout
                    assert not page.evaluate("() => window._handle.has_panicked()"), \
                        page.evaluate("() => window._handle.panic_message()")
                    state = v.state()
                    seq = [r["ranges"].get("seq") for r in state["recordings"] if r["ranges"].get("seq")]
                    if seq and seq[0][1] >= last_seq:
                        tree = v.tree()          # servicing it paints a frame
                        if names <= set(panes(tree)):
                            break
                    time.sleep(5)
                else:
                    pytest.fail(f"after {TIMEOUT:.0f} s the viewer has not laid out the recording: state {state}, "
                                f"panes {sorted(panes(tree)) if tree else None}; page errors {errors}")
                # as a user would: open the selection panel (a click on its toggle, found in the tree), where
                # the viewer shows the recording's size and properties; wait there until it holds every row
                # (a timeline's range is complete long before the chunks in between have arrived)
                if "Selection panel" not in panes(tree):   # the recording's layout may show it already
                    click(page, tree, "Selection panel toggle")
                rows = None
                while time.monotonic() - t0 < TIMEOUT:
                    selected = v.tree()
                    rows = labelled_value(selected, "Rows")
                    if rows is not None and rows >= summary["total_rows"]:
                        break
                    time.sleep(5)
                else:
                    open_ = "Selection panel" in panes(selected)
                    shown = sorted({text_of(n) for n in selected if n["role"] == "label" and text_of(n)
                                    and open_ and n["bounds"] and n["bounds"][0] >= panes(selected)["Selection panel"][0]})
                    pytest.fail(f"after {TIMEOUT:.0f} s the viewer holds {rows} of the recording's "
                                f"{summary['total_rows']} rows (selection panel {'open, showing ' + str(shown[:40]) if open_ else 'closed'}); "
                                f"page errors {errors}")
                loaded = time.monotonic() - t0
                time.sleep(5)
                selected = v.tree()
                with_panel = v.screenshot(shot)
                click(page, selected, "Selection panel toggle")    # closed again: the default layout
                while time.monotonic() - t0 < TIMEOUT:
                    tree = v.tree()
                    if "Selection panel" not in panes(tree):
                        break
                    time.sleep(5)
                time.sleep(5)
                tree = v.tree()
                image = v.screenshot(shot.with_name("default_layout.png"))
                print(f"\nviewer holds the {DURATION_S} s recording ({rows} rows) after {loaded:.0f} s; "
                      f"screenshot {shot}; done after {time.monotonic() - t0:.0f} s", file=sys.stderr)
                yield {"viewer": v, "state": v.state(), "tree": tree, "image": image, "selected": selected,
                       "with_panel": with_panel, "loaded_s": loaded, "rows": rows}
            finally:
                ctx.close()
    finally:
        shutil.rmtree(profile, ignore_errors=True)


# --- the checks ------------------------------------------------------------------------------------------------

def test_the_viewer_holds_the_whole_recording(viewer, demo_recording):
    state = viewer["state"]
    _, summary = demo_recording
    assert state["version"] == "0.41.0"
    recs = [r for r in state["recordings"] if summary["recording_id"] in r["store_id"]]
    assert len(recs) == 1 and state["active"] == recs[0]["store_id"], state
    assert recs[0]["ranges"]["seq"] == tuple(summary["seq"])
    assert viewer["rows"] >= summary["total_rows"]


def test_the_blueprints_views_are_the_current_ones(viewer):
    state = viewer["state"]
    want = {(v.name, type(v).__name__.removesuffix("View"), str(v.origin)) for v in expected_views()}
    got = {(v["name"], v["class"], v["origin"]) for v in state["views"]}
    assert got == want
    assert all(v["visible"] for v in state["views"]), [v["name"] for v in state["views"] if not v["visible"]]
    assert not [(v["name"], r) for v in state["views"] for r in v["reports"] if r[0] == "error"]


def _crop(image, bounds, ppp, inset=4):
    x0, y0, x1, y1 = (round(c * ppp) for c in bounds)
    return image.crop((x0 + inset, y0 + inset, x1 - inset, y1 - inset))


def test_every_view_is_laid_out_and_drawn(viewer):
    tree, image = viewer["tree"], viewer["image"]
    laid_out = panes(tree)
    ppp = tree[0]["ppp"]
    for view in expected_views():
        x0, y0, x1, y1 = laid_out[view.name]
        assert x1 - x0 >= 100 and y1 - y0 >= 100, (view.name, laid_out[view.name])
        assert 0 <= x0 and 0 <= y0 and x1 * ppp <= image.width and y1 * ppp <= image.height, (view.name, laid_out[view.name])
        colours = _crop(image, laid_out[view.name], ppp).getcolors(maxcolors=1 << 20)
        assert len(colours) >= 16, f"view {view.name!r} is blank: {len(colours)} colours"
    # the tab of each view carries its name too (a `button`), in the layout's three columns
    tabs = {n["label"] for n in tree if n["role"] == "button"}
    assert {v.name for v in expected_views()} <= tabs


def _lane_pixels(image, hex_colour: str, tolerance: float = 0.04) -> int:
    """Pixels of `hex_colour` as the viewer paints a lane: the colour lightened toward white by some alpha
    a in [0, 0.4] (the light theme draws lanes at ~22 % towards white), each channel agreeing on a."""
    c = tuple(int(hex_colour[i:i + 2], 16) for i in (1, 3, 5))
    n = 0
    for (count, p) in image.getcolors(maxcolors=1 << 20):
        alphas = [(p[k] - c[k]) / (255 - c[k]) for k in range(3) if c[k] < 250]
        if alphas and min(alphas) >= -0.02 and max(alphas) <= 0.4 and max(alphas) - min(alphas) <= tolerance \
                and all(abs(p[k] - c[k]) <= 3 for k in range(3) if c[k] >= 250):
            n += count
    return n


def test_the_state_lanes_show_the_ventilation_and_the_switch(viewer):
    from propvent.core.constants import MODE_COLORS, STATE_COLORS
    tree, image = viewer["tree"], viewer["image"]
    lanes = _crop(image, panes(tree)["states: predicted, true, drive mode"], tree[0]["ppp"])
    found = {name: _lane_pixels(lanes, colour) for name, colour in
             [("state 1 none", STATE_COLORS[1]), ("state 3 full", STATE_COLORS[3]),
              ("mode normal", MODE_COLORS["normal"]), ("mode adverse", MODE_COLORS["adverse"])]}
    assert all(n >= 30 for n in found.values()), f"pixels per lane colour in the lanes view: {found}"


def test_the_events_table_shows_the_recordings_events(viewer, demo_recording):
    tree = viewer["tree"]
    _, summary = demo_recording
    table = panes(tree)["events"]
    inside = [n for n in tree if n["bounds"] and n["role"] == "label"
              and table[0] <= n["bounds"][0] < table[2] and table[1] <= n["bounds"][1] < table[3]]
    texts = {text_of(n) for n in inside}
    assert {"Entity path", "Level", "Body"} <= texts, texts
    first = summary["events"][0]
    assert first["text"] in texts and first["level"] in texts, (first, texts)


def test_the_selection_panel_shows_the_recordings_properties(viewer, demo_recording):
    """The properties the monitor wrote (run, model, software, summary), as the selection panel lists them:
    a heading per group, a row per key, string values quoted."""
    _, summary = demo_recording
    nodes = viewer["selected"]
    panel = {n["label"]: n["bounds"] for n in nodes if n["role"] == "pane"}.get("Selection panel")
    assert panel, "no selection panel"
    inside = [n for n in nodes if n["bounds"] and n["bounds"][0] >= panel[0] - 1]
    texts = {text_of(n) for n in inside}
    assert {"PROPERTIES", "Run", "Model", "Software", "Summary"} <= texts, sorted(t for t in texts if t)
    props = summary["properties"]
    keys = {k for group in ("run", "summary") for k in props[group]}
    assert keys <= texts, sorted(keys - texts)
    run = props["run"]
    assert {f'"{run[k]}"' for k in ("condition", "sea", "strategy", "duration_s", "source")} <= texts
