"""`propvent router`: the Zenoh router the plant, the monitor and any watcher connect to, hosted in
Python (pip brings no zenohd), with user/password authentication and the access control of
configs/acl.json5 (docs/security.md). `--write-zenohd FILE` writes the same router as a complete
zenohd config instead of running it.
"""
from __future__ import annotations

import signal
import sys
import threading
from pathlib import Path

from propvent.core import config, net


def main(a) -> int:
    rt = config.load("runtime.toml")
    endpoint = a.listen or rt["zenoh"]["default_endpoint"]
    net.check_passwords(a.passwords)
    if a.write_zenohd:
        text = net.zenohd_json5(endpoint, a.passwords, a.prefix, a.acl)
        if a.write_zenohd == "-":
            sys.stdout.write(text)
        else:
            Path(a.write_zenohd).write_text(text)
            print(f"propvent router: wrote {a.write_zenohd}; run it with: zenohd -c {a.write_zenohd}")
        return 0
    conf = net.router_config(endpoint, a.passwords, a.prefix, a.zenoh_config, acl_file=a.acl)
    session = net.open_session(conf=conf)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    print(f"propvent router: listening on {endpoint}; users from {a.passwords}; access control "
          f"{a.acl or 'configs/acl.json5'} (prefix {a.prefix!r}); Ctrl-C stops", flush=True)
    try:
        if a.duration:
            stop.wait(a.duration)
        while not a.duration and not stop.wait(3600.0):
            pass
    finally:
        session.close()
    print("propvent router: stopped", flush=True)
    return 0
