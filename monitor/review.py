"""`propvent review PATH [--summary | --web]` (`cmd_review`, registered in propvent/cli.py): PATH is a
recording, a folder of segments, or one segment (then all segments of its run are shown); the
summary (monitor/recording_read.py), Rerun's web viewer (`serve_web`) or the native viewer."""
from __future__ import annotations

import argparse
import os
import re
import signal
import subprocess
import sys
import threading
import time
import urllib.parse
from pathlib import Path

from .recording import _has_display, _rerun_cli
from .recording_read import format_summary, layout_file, recording_files, summarize_files


_WEB_URL = re.compile(r"Hosting a web-viewer at (\S+) - connect at (\S+)")


def serve_web(files, bind: str, web_port: int, grpc_port: int, memory_limit: str,
              out=sys.stdout, err=sys.stderr, url_timeout: float = 60.0) -> int:
    """`rerun FILES --serve-web`: Rerun's web viewer over HTTP and its gRPC server, bound to `bind`,
    serving the recordings; prints the URL to open, then runs until SIGINT / SIGTERM."""
    cmd = _rerun_cli() + [str(f) for f in files] + [
        "--serve-web", "--bind", bind, "--web-viewer-port", str(web_port), "--port", str(grpc_port),
        "--server-memory-limit", memory_limit]
    try:
        # the child's SIGINT back to default: a shell starts background jobs with SIGINT ignored, and
        # the viewer would inherit that and never stop on our forwarded Ctrl-C
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                text=True, errors="replace",
                                preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    except OSError as e:
        print(f"propvent review: error: cannot start the web viewer ({' '.join(cmd)}): {e}", file=err)
        return 1
    found = threading.Event()
    url: dict = {}
    tail: list[str] = []

    def read():
        for line in proc.stderr:
            m = _WEB_URL.search(line)
            if m and not found.is_set():
                url["web"], url["open"] = m.group(1), m.group(2)
                found.set()
            elif " ERROR " in line or " WARN " in line:
                print(f"rerun: {line.rstrip()}", file=err, flush=True)
            tail[:] = (tail + [line.rstrip()])[-20:]
        found.set()
    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    stop = {"sig": False, "at": None}

    def on_signal(*_):
        stop["sig"] = True
        stop["at"] = stop["at"] or time.monotonic()
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        found.wait(url_timeout)
        if "open" not in url:
            if proc.poll() is None:
                proc.terminate()
            proc.wait(timeout=30)
            print("propvent review: error: the Rerun web viewer did not start:\n  " + "\n  ".join(tail), file=err)
            return 1
        web = urllib.parse.urlsplit(url["web"])
        ports = [web.port] + [int(p) for p in re.findall(r"%3A(\d+)", url["open"])]
        tunnel = " ".join(f"-L {p}:127.0.0.1:{p}" for p in dict.fromkeys(ports) if p)
        print(f"propvent review: Rerun web viewer serving {len(files)} file(s)\n"
              f"  open {url['open']}\n"
              f"  from another machine: ssh {tunnel} <this host>, then open the same URL there"
              + ("" if bind.startswith("127.") or bind in ("localhost", "::1") else
                 f"\n  (bound to {bind}: replace localhost in the URL with this machine's address)")
              + "\n  Ctrl-C stops it.", file=out, flush=True)
        while proc.poll() is None:
            try:
                proc.wait(timeout=0.5)
            except subprocess.TimeoutExpired:
                if stop["at"] is not None and time.monotonic() - stop["at"] > 3.0:
                    proc.terminate()      # did not stop on SIGINT within 3 s: SIGTERM (then SIGKILL below)
                    try:
                        proc.wait(timeout=3.0)
                    except subprocess.TimeoutExpired:
                        proc.kill()
        return 0 if stop["sig"] or proc.returncode == 0 else 1
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def _looks_like_rrd(path) -> bool:
    """An .rrd file begins with Rerun's FourCC "RRF" + version (an empty one is a writer killed at once)."""
    try:
        with open(path, "rb") as f:
            head = f.read(3)
    except OSError:
        return False
    return head in (b"", b"RRF")


def cmd_review(args: argparse.Namespace) -> int:
    path = Path(args.file)
    files = recording_files(path)
    if not files:
        what = "holds no .rrd file" if path.is_dir() else "not found"
        print(f"propvent review: error: recording {path} {what}: give the folder `propvent monitor --rerun DIR` "
              f"wrote, or one of its .rrd segments", file=sys.stderr)
        return 2
    foreign = [f for f in files if not _looks_like_rrd(f)]
    if foreign:
        print(f"propvent review: error: {foreign[0]} is not a Rerun recording (an .rrd file starts with \"RRF\"); "
              f"give the folder `propvent monitor --rerun DIR` wrote, or one of its .rrd segments", file=sys.stderr)
        return 2
    if args.summary:
        try:
            s = summarize_files(files)
        except ValueError as e:
            s = None
            why = str(e)
        for f, why in (s["unreadable"] if s else [(str(files[0]), why)]):
            print(f"propvent review: cannot read {f}: {why}\n  If its writer was killed (no footer), salvage the "
                  f"complete part with: rerun rrd merge --continue-on-error {f} -o {Path(f).with_suffix('.fixed.rrd')}",
                  file=sys.stderr)
        if s is None:
            return 2
        try:
            print(format_summary(s, max_events=getattr(args, "max_events", 0) or 0))
            if len(files) > 1:
                print(f"{len(s['files'])} of {len(files)} segments read")
            sys.stdout.flush()
        except BrokenPipeError:      # `... --summary | head`: the reader has what it wanted
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    if getattr(args, "web", False):
        # the layout file last: the viewer makes it the recording's active blueprint
        return serve_web(files + layout_file(path), args.bind, args.web_port, args.grpc_port, args.server_memory_limit)
    if not _has_display():
        print(f"propvent review: no display (DISPLAY / WAYLAND_DISPLAY not set), so the native Rerun "
              f"viewer cannot open here.\n  Serve it to a browser: propvent review {path} --web\n"
              f"  or print what it holds: propvent review {path} --summary", file=sys.stderr)
        return 1
    cmd = _rerun_cli() + [str(f) for f in files + layout_file(path)]
    try:
        return subprocess.call(cmd)
    except OSError as e:
        print(f"propvent review: error: cannot start the viewer ({' '.join(cmd)}): {e}", file=sys.stderr)
        return 1
