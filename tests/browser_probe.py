"""Probe the web viewer by hand, the way tests/test_browser.py reads it, without its ~8 min per try.

One recording served and one headless Chromium kept open (its DevTools port on loopback), then any number
of quick looks at the same page (each a few seconds):

    .venv/bin/python tests/browser_probe.py serve runs/demo      # review --web + Chromium; Ctrl-C or SIGTERM stops both
    .venv/bin/python tests/browser_probe.py state                # the viewer's state report (views, ranges)
    .venv/bin/python tests/browser_probe.py tree [TEXT]          # AccessKit nodes (role, label, value, bounds)
    .venv/bin/python tests/browser_probe.py click LABEL          # click the button labelled LABEL
    .venv/bin/python tests/browser_probe.py rows                 # the selection panel's Rows (or None)
    .venv/bin/python tests/browser_probe.py shot FILE.png        # the page's screenshot

Make a recording first (`propvent demo --duration 20 --condition 12 --rerun runs/demo`). `serve` is as heavy
as the test (software GL on every core): on a shared machine run it under the same lock as other heavy jobs.
PROPVENT_CHROMIUM and PROPVENT_PROBE_PORT (default 9333) as for the test.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import test_browser as tb  # noqa: E402  (its decoders, Viewer, panes, labelled_value)

CDP = int(os.environ.get("PROPVENT_PROBE_PORT", "9333"))


def serve(rec: str) -> int:
    from propvent.core import net
    review = subprocess.Popen([sys.executable, "-m", "propvent.cli", "review", rec, "--web", "--web-port",
                               str(net.free_port()), "--grpc-port", str(net.free_port())],
                              stdout=subprocess.PIPE, text=True, start_new_session=True)
    url = None
    for line in review.stdout:
        print(line, end="")
        if line.strip().startswith("open http"):
            url = line.split()[1]
            break
    if url is None:
        return 1
    profile = tempfile.mkdtemp(prefix="propvent-probe-")
    w, h = tb.VIEWPORT["width"], tb.VIEWPORT["height"]
    chromium = subprocess.Popen([tb.CHROMIUM, "--headless", *tb.CHROMIUM_ARGS, f"--user-data-dir={profile}",
                                 "--remote-debugging-address=127.0.0.1", f"--remote-debugging-port={CDP}",
                                 f"--window-size={w},{h}", url], stderr=subprocess.DEVNULL)
    print(f"Chromium on {url}, DevTools on 127.0.0.1:{CDP}; Ctrl-C (or SIGTERM) stops it and the review",
          flush=True)

    def stop(*_):
        raise KeyboardInterrupt
    for sig in (signal.SIGINT, signal.SIGTERM):      # SIGINT too: a background job inherits it ignored
        signal.signal(sig, stop)
    try:
        while chromium.poll() is None and review.poll() is None:
            time.sleep(1)
    except KeyboardInterrupt:
        pass
    finally:
        for p in (chromium, review):
            if p.poll() is None:
                p.send_signal(signal.SIGINT if p is review else signal.SIGTERM)
                try:
                    p.wait(20)
                except subprocess.TimeoutExpired:
                    p.kill()
        shutil.rmtree(profile, ignore_errors=True)
    return 0


def main(argv: list[str]) -> int:
    if not argv:
        print(__doc__)
        return 2
    if argv[0] == "serve":
        return serve(argv[1])
    from playwright.sync_api import sync_playwright
    with sync_playwright() as pw:
        browser = pw.chromium.connect_over_cdp(f"http://127.0.0.1:{CDP}", timeout=60_000)
        page = [p for c in browser.contexts for p in c.pages if p.url.startswith("http")][-1]
        v = tb.Viewer(page)
        cmd = argv[0]
        if cmd == "state":
            print(json.dumps(v.state(), indent=1, default=str))
        elif cmd == "tree":
            tree = v.tree()
            for n in tree:
                if len(argv) < 2 or argv[1] in f"{n['label']} {n['value']} {n['role']}":
                    print(n["role"], repr(n["label"]), repr(n["value"]),
                          [round(c) for c in n["bounds"]] if n["bounds"] else None)
            print(f"{len(tree)} nodes; panes {sorted(tb.panes(tree))}")
        elif cmd == "click":
            tb.click(page, v.tree(), argv[1])
        elif cmd == "rows":
            print(tb.labelled_value(v.tree(), "Rows"))
        elif cmd == "shot":
            v.screenshot(Path(argv[1]))
        else:
            print(__doc__)
            return 2
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
