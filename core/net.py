"""Zenoh sessions for propvent: multicast scouting off, endpoints checked, sessions closed explicitly;
publishers with the wire encoding and the right QoS; throw-away credentials and the access-control
router config (docs/security.md).

Endpoint rule: plaintext endpoints must be on loopback (addresses are parsed: 127.0.0.0/8, ::1 or
the name localhost; any other name is not loopback). A non-loopback endpoint is allowed only over
TLS (tls/ or quic/) with authentication configured (user/password or mutual TLS) in the Zenoh
config; anything else is refused with a one-line reason.
"""
from __future__ import annotations

import ipaddress
import json
import math
import os
import secrets
import socket
import sys
import time
from pathlib import Path

import zenoh

from . import config

SECURE_PROTOCOLS = ("tls", "quic")
LOCAL_PROTOCOLS = ("unixsock-stream", "unixpipe", "vsock")   # never leave the machine
ROLES = ("monitor", "plant", "observer")


def free_port() -> int:
    """A free TCP port on 127.0.0.1 (tests and the demo pick one so runs can sit side by side)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def parse_endpoint(endpoint: str) -> tuple[str, str, int | None]:
    """'tcp/127.0.0.1:7447' -> ('tcp', '127.0.0.1', 7447); '[::1]' brackets stripped; metadata after
    '?' or '#' ignored. ValueError for anything that is not proto/host:port."""
    text = str(endpoint).strip()
    if "/" not in text:
        raise ValueError(f"endpoint {endpoint!r} is not PROTOCOL/ADDRESS (e.g. tcp/127.0.0.1:7447)")
    proto, addr = text.split("/", 1)
    addr = addr.split("?", 1)[0].split("#", 1)[0]
    if proto in LOCAL_PROTOCOLS:
        return proto, addr, None
    if addr.startswith("["):
        host, sep, port = addr[1:].partition("]")
        port = port[1:] if port.startswith(":") else ""
    else:
        host, sep, port = addr.rpartition(":")
        if not sep:
            raise ValueError(f"endpoint {endpoint!r} has no port (e.g. tcp/127.0.0.1:7447)")
    if not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"endpoint {endpoint!r}: expected HOST:PORT with a port 0..65535")
    return proto, host, int(port)


def is_loopback(endpoint: str) -> bool:
    proto, host, _ = parse_endpoint(endpoint)
    if proto in LOCAL_PROTOCOLS:
        return True
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False   # a host name other than localhost: it may resolve anywhere


def _auth_configured(conf: zenoh.Config) -> bool:
    try:
        up = json.loads(conf.get_json("transport/auth/usrpwd"))
        tls = json.loads(conf.get_json("transport/link/tls"))
    except Exception:
        return False
    return bool((up.get("user") and up.get("password")) or up.get("dictionary_file") or tls.get("enable_mtls"))


def check_endpoint(endpoint: str, conf: zenoh.Config | None = None) -> str:
    """The endpoint rule above; returns the endpoint or raises ValueError with a one-line reason."""
    if is_loopback(endpoint):
        return endpoint
    proto = parse_endpoint(endpoint)[0]
    if proto not in SECURE_PROTOCOLS:
        raise ValueError(f"endpoint {endpoint!r} is not on loopback and {proto}/ is plaintext: use tls/ with "
                         f"authentication configured (docs/security.md), or tcp/127.0.0.1:PORT")
    if conf is None or not _auth_configured(conf):
        raise ValueError(f"endpoint {endpoint!r} is not on loopback: configure authentication (user/password or "
                         f"mutual TLS) in your --zenoh-config (docs/security.md)")
    return endpoint


def check_loopback(endpoint: str) -> str:
    """Refuse endpoints that are not on loopback (parsed addresses, not text prefixes)."""
    if not is_loopback(endpoint):
        raise ValueError(f"endpoint {endpoint!r} is not on loopback; use tcp/127.0.0.1:PORT")
    return endpoint


def _endpoints(conf: zenoh.Config, what: str) -> list[str]:
    try:
        v = json.loads(conf.get_json(f"{what}/endpoints"))
    except Exception:
        return []
    if isinstance(v, dict):   # per-mode lists
        return [e for lst in v.values() if isinstance(lst, list) for e in lst]
    return list(v) if isinstance(v, list) else []


def zenoh_config(config_file: str | None = None, listen: str | None = None, connect: str | None = None,
                 mode: str | None = None, usrpwd: dict | None = None) -> zenoh.Config:
    """Load configs/zenoh.json5 (or the user's config_file, respected except for what follows), then
    force multicast and gossip scouting off, and use exactly the given endpoint (listen on it, or
    connect to it and listen nowhere). A session that only connects is a client, so the session it
    connects to (a peer or a router) routes its data to every other client on that endpoint. Every
    endpoint of the result is checked by `check_endpoint`."""
    path = config_file or str(config.config_path(config.load("runtime.toml")["zenoh"]["config"]))
    try:
        conf = zenoh.Config.from_file(path)
    except Exception as e:
        raise ValueError(f"{path}: not a valid Zenoh config ({str(e).splitlines()[0][:200]}); see configs/zenoh.json5") from None
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    mode = mode or ("client" if connect and not listen else None)
    if mode:
        conf.insert_json5("mode", json.dumps(mode))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps([listen]))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps([connect]))
        if not listen:
            conf.insert_json5("listen/endpoints", "[]")
    if usrpwd:                   # authentication set by the caller (the router's dictionary), before the check
        conf.insert_json5("transport/auth/usrpwd", json.dumps(usrpwd))
    for ep in _endpoints(conf, "listen") + _endpoints(conf, "connect"):
        check_endpoint(ep, conf)
    return conf


# How long a connecting session keeps trying, for the whole process: set by `--connect-retry S` /
# `--wait-forever` (propvent/options.py) over what the caller passes (configs/runtime.toml connect_retry).
_CONNECT_RETRY: float | None = None
WAIT_LINE_S = 3.0     # s, a "waiting for ..." line this often while a connection is not up [est]


def set_connect_retry(seconds: float | None) -> None:
    """Process-wide patience of connecting sessions (math.inf: until one connects); None: the callers'."""
    global _CONNECT_RETRY
    _CONNECT_RETRY = seconds


def _say(text: str) -> None:
    print(f"propvent: {text}", file=sys.stderr, flush=True)


def diagnose(endpoint: str, config_file: str | None, conf: zenoh.Config) -> tuple[str, str]:
    """Why a connection to `endpoint` failed: ("absent", text) when nothing accepts a TCP connection
    there, ("refused", text) when something does but the Zenoh session was not opened. Zenoh 1.10.2
    raises the same "Unable to connect to any of [...]" for both (its reason, e.g. "Invalid password",
    is only in the router's log and the client's WARN log), so a plain TCP connect tells them apart."""
    proto, host, port = parse_endpoint(endpoint)
    if proto not in ("tcp", "tls", "ws") or port is None:
        return "absent", "not reachable yet"
    try:
        with socket.create_connection((host, port), timeout=1.0):
            pass
    except ConnectionRefusedError:
        return "absent", "no router yet, nothing listens there"
    except OSError as e:
        return "absent", f"no answer ({e.strerror or e})"
    what = "credentials" + (" and TLS certificates" if proto == "tls" else "")
    if _auth_configured(conf):
        return "refused", f"refused: a router answers but did not accept this session: check the {what} in {config_file}"
    return "refused", ("refused: a router answers but did not accept this session, and this process has no credentials: "
                       "pass --zenoh-config FILE with the user and password the router knows")


def open_session(config_file=None, listen=None, connect=None, mode=None, retry_s: float = 30.0,
                 conf: zenoh.Config | None = None, say=_say) -> zenoh.Session:
    """Open a session. A connecting session keeps trying for `retry_s` s (or the process-wide
    `set_connect_retry`), since the process it connects to may still be starting or restarting,
    with a line from `say` every WAIT_LINE_S s saying what it waits for (`diagnose`), then a
    ConnectionError naming the endpoint and the cause. conf: an already built config (the router's).

    The retrying itself is Zenoh's (connect/timeout_ms for a window of WAIT_LINE_S, its connect/retry
    periods from configs/zenoh.json5, exit_on_failure); this loop only cuts it into windows, because
    Zenoh 1.10.2 reports nothing while it retries and the same error for an absent router and a refused
    password."""
    conf = conf if conf is not None else zenoh_config(config_file, listen, connect, mode)
    connects = [] if _endpoints(conf, "listen") else _endpoints(conf, "connect")
    if not connects:
        try:
            return zenoh.open(conf)
        except zenoh.ZError as e:
            eps = ", ".join(_endpoints(conf, "listen")) or "its endpoints"
            raise ConnectionError(f"Zenoh could not listen on {eps}: is the port already in use? "
                                  f"Pick another with --listen tcp/127.0.0.1:PORT ({str(e).splitlines()[0][:200]})") from None
    patience = _CONNECT_RETRY if _CONNECT_RETRY is not None else float(retry_s)
    text = str(conf)                # a fresh config per window (zenoh.open may take ownership of one)
    t0 = time.monotonic()
    while True:
        window = max(0.0, min(WAIT_LINE_S, patience - (time.monotonic() - t0)))
        c = zenoh.Config.from_json5(text)
        c.insert_json5("connect/timeout_ms", str(int(window * 1000)))
        c.insert_json5("connect/exit_on_failure", "true")
        try:
            return zenoh.open(c)
        except zenoh.ZError:
            pass
        waited = time.monotonic() - t0
        kind, why = diagnose(connects[0], config_file, conf)
        if waited >= patience:
            more = ("" if math.isinf(patience) else f" within {patience:g} s")
            fix = ("" if kind == "refused" else "; start it first (propvent router ...), or wait longer with "
                   "--connect-retry S / --wait-forever")
            raise ConnectionError(f"Zenoh could not connect to {connects[0]}{more}: {why}{fix}")
        limit = "until it connects" if math.isinf(patience) else f"of {patience:g} s"
        say(f"waiting for {connects[0]}: {why} ({waited:.0f} s {limit})")
        if window == 0.0:
            time.sleep(0.2)


# --- publishers: the wire encoding on every put, QoS by purpose ------------------------------------

def publisher(session: zenoh.Session, key_expr: str, kind: str = "data"):
    """kind "data" (samples, truth): default priority, blocking congestion control (no silent drops
    after a VM stall, docs/sources.md 2); "control" (commands): real-time priority, blocking, express (sent
    at once, not batched); "heartbeat": real-time priority, dropped where a link is congested: a
    heartbeat is worth nothing late and the next one follows in 40 ms, while a blocking one waited in the
    router behind a subscriber that stopped reading (up to [zenoh] router_block_close) and the plant fell
    back (the drill's slow-subscriber fail-safes, issue 20 item 4). Batched, not express: an express
    message takes a whole batch, a link's queue holds 2 batches per priority and a message that waits
    1 ms for room is dropped (Zenoh 1.10 defaults, transport/link/tx/queue), so of the K heartbeats of
    one beat the 3rd and later were lost whenever the sending thread was not scheduled within 1 ms: under
    two busy loops 2-3 % of pod3's and pod4's heartbeats, none of pod1's and pod2's, and none batched
    (`python -m propvent.bench_heartbeat`, docs/results.md "The loaded host"); "telemetry" (the monitor's state): dropped when the link is
    congested, so a subscriber that stops reading can never stall the monitor's loop and silence its
    heartbeat (measured: a state subscriber paused ~1 s by its own garbage collector blocked the
    monitor's puts that long and the plant fell back)."""
    enc = zenoh.Encoding(config_encoding())
    if kind == "control":
        return session.declare_publisher(key_expr, encoding=enc, priority=zenoh.Priority.REAL_TIME,
                                         congestion_control=zenoh.CongestionControl.BLOCK, express=True)
    if kind == "heartbeat":      # batched, not express: see the docstring
        return session.declare_publisher(key_expr, encoding=enc, priority=zenoh.Priority.REAL_TIME,
                                         congestion_control=zenoh.CongestionControl.DROP)
    if kind == "telemetry":
        return session.declare_publisher(key_expr, encoding=enc, congestion_control=zenoh.CongestionControl.DROP)
    if kind != "data":
        raise ValueError(f"publisher kind must be data, control, heartbeat or telemetry, not {kind!r}")
    return session.declare_publisher(key_expr, encoding=enc, congestion_control=zenoh.CongestionControl.BLOCK)


def config_encoding() -> str:
    from . import wire
    return wire.ENCODING


# --- credentials and the access-control router -------------------------------------------------------

def make_credentials(folder, roles=ROLES, base_config: str | None = None, monitors=None, vessel: str | None = None,
                     prefix: str | None = None) -> dict:
    """Throw-away users with random passwords in `folder` (created 0700), every file 0600 (docs/security.md,
    "Credentials layout"):
    - passwords.txt: the router's dictionary, user:password lines;
    - <user>.json5: one client config per user, holding that user's credentials, built on base_config
      (default configs/zenoh.json5);
    - acl.json5: the router's access control (configs/acl.json5 for the role users, plus one rule set per
      per-monitor user, bound to its thrusters' keys);
    - identities.json: user -> role, thrusters ("*": all) and config file.
    roles: the role users (monitor: every thruster; plant; observer). monitors: thruster sets, one
    per-monitor user each (monitor1, monitor2, ... in order), which may command, beat and declare its
    liveliness token only on propvent/<vessel>/<thruster>/... of its own thrusters; with them, no
    user `monitor` (for every thruster) is written.
    Returns {user: path of its client config, "dictionary": path, "acl": path, "identities": path}."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    os.chmod(folder, 0o700)
    rt = config.load("runtime.toml")
    base = str(base_config or config.config_path(rt["zenoh"]["config"]))
    vessel, prefix = vessel or rt["topics"]["vessel"], prefix or rt["topics"]["prefix"]
    users = {role: {"role": role, "thrusters": "*"} for role in roles if not (monitors and role == "monitor")}
    from . import wire
    for i, names in enumerate(monitors or [], 1):
        names = list(names)
        if not names or not all(wire.valid_thruster_name(n) for n in names):
            raise ValueError(f"monitor {i}: thrusters are names like pod1 (got {names!r})")
        users[f"monitor{i}"] = {"role": "monitor", "thrusters": names}
    out, lines = {}, []
    for user, ident in users.items():
        pw = secrets.token_urlsafe(24)
        lines.append(f"{user}:{pw}")
        conf = zenoh.Config.from_file(base)
        conf.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": pw}))
        path = folder / f"{user}.json5"
        full = json.loads(str(conf))      # the whole config as JSON (valid JSON5), the base's settings kept,
        full.pop("id", None)              # but no fixed Zenoh id: every session that uses the file draws its own
        _write_private(path, json.dumps(full, indent=1))
        out[user] = str(path)
        ident["config"] = path.name
    dic = folder / "passwords.txt"
    _write_private(dic, "\n".join(lines) + "\n")
    out["dictionary"] = str(dic)
    acl = folder / "acl.json5"
    _write_private(acl, json.dumps(acl_rules(prefix, vessel, {u: i["thrusters"] for u, i in users.items()
                                                               if u not in ROLES}, list(users)), indent=1))
    out["acl"] = str(acl)
    idf = folder / "identities.json"
    _write_private(idf, json.dumps({"prefix": prefix, "vessel": vessel, "dictionary": dic.name, "acl": acl.name,
                                    "users": users}, indent=1))
    out["identities"] = str(idf)
    return out


def acl_rules(prefix: str, vessel: str, monitors: dict, everyone: list[str]) -> dict:
    """configs/acl.json5 (the role users) plus, per per-monitor user, rules allowing its puts (cmd, state,
    heartbeat) and its liveliness token only on its own thrusters' keys; every user may watch."""
    from . import wire
    acl = json.loads(_json5_to_json("access_control", acl_json5(prefix)))
    for user, names in monitors.items():
        keys = [wire.key(prefix, vessel, n, t) for n in names for t in ("cmd", "state", "heartbeat")]
        acl["rules"] += [
            {"id": f"{user}_put", "messages": ["put"], "flows": ["ingress"], "permission": "allow", "key_exprs": keys},
            {"id": f"{user}_token", "messages": ["liveliness_token"], "flows": ["ingress"], "permission": "allow",
             "key_exprs": [wire.key(prefix, vessel, n, "alive") + "/monitor/*" for n in names]}]
        acl["subjects"].append({"id": user, "usernames": [user]})
        acl["policies"].append({"rules": [f"{user}_put", f"{user}_token"], "subjects": [user]})
    for subj in acl["subjects"]:
        if subj["id"] == "anyone":
            subj["usernames"] = sorted(set(subj["usernames"]) | set(everyone))
    return acl


def _json5_to_json(path: str, text: str) -> str:
    """JSON5 text -> JSON, parsed by Zenoh's own config reader (no JSON5 library needed)."""
    conf = zenoh.Config()
    conf.insert_json5(path, text)
    return conf.get_json(path)


def _write_private(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)


def acl_json5(prefix: str, acl_file: str | None = None) -> str:
    """configs/acl.json5 (or the caller's acl_file) with its PREFIX placeholder replaced by the topic prefix."""
    if acl_file:
        try:
            return Path(acl_file).read_text().replace("PREFIX", prefix)
        except OSError as e:
            raise FileNotFoundError(f"access-control file {acl_file}: {e.strerror}; see configs/acl.json5") from None
    name = config.load("runtime.toml")["zenoh"]["acl"]
    return config.config_path(name).read_text().replace("PREFIX", prefix)


def check_passwords(path) -> None:
    """A router's user/password dictionary must exist and hold user:password lines (else Zenoh's error is opaque)."""
    try:
        lines = [ln for ln in Path(path).read_text().splitlines() if ln.strip()]
    except (OSError, UnicodeDecodeError) as e:
        raise FileNotFoundError(f"passwords file {path}: {getattr(e, 'strerror', None) or e}; it holds one "
                                f"user:password line per user (the demo writes one: docs/security.md)") from None
    bad = [i + 1 for i, ln in enumerate(lines) if ":" not in ln or not ln.split(":", 1)[0] or not ln.split(":", 1)[1]]
    if not lines or bad:
        raise ValueError(f"passwords file {path}: " + (f"line {bad[0]} is not user:password" if bad else "no user in it")
                         + "; it holds one user:password line per user")


def router_settings(listen: str, dictionary_file: str | None, prefix: str, acl_file: str | None = None) -> dict:
    """What makes a propvent router, as Zenoh config entries (key path -> JSON5 text): the block
    timeout and, with a dictionary, authentication and access control. One source for the Python
    router (`router_config`) and the zenohd file (`zenohd_json5`)."""
    # a client that stops reading (a slow or hostile subscriber) blocks the router's forwarding of
    # blocking-congestion messages to everyone; close its link after this long instead of 5 s
    wait_us = int(float(config.load("runtime.toml")["zenoh"]["router_block_close"]) * 1e6)
    out = {"transport/link/tx/queue/congestion_control/block/wait_before_close": str(wait_us)}
    if dictionary_file:
        out["access_control"] = acl_json5(prefix, acl_file)
    return out


def router_config(listen: str, dictionary_file: str | None, prefix: str, config_file: str | None = None,
                  acl_file: str | None = None) -> zenoh.Config:
    """A router on `listen` that authenticates every client against `dictionary_file` and enforces
    configs/acl.json5 or acl_file (only the monitor may put commands, only the plant samples and truth).
    With dictionary_file None: no authentication, no access control (plaintext loopback tests)."""
    conf = zenoh_config(config_file, listen=listen, mode="router",
                        usrpwd={"dictionary_file": str(dictionary_file)} if dictionary_file else None)
    for k, v in router_settings(listen, dictionary_file, prefix, acl_file).items():
        conf.insert_json5(k, v)
    return conf


def zenohd_json5(listen: str, dictionary_file: str, prefix: str, acl_file: str | None = None) -> str:
    """A complete zenohd config for the same router (`zenohd -c FILE`): the placeholder replaced,
    multicast scouting off, the dictionary path absolute."""
    check_endpoint(listen, zenoh_config(None, usrpwd={"dictionary_file": str(dictionary_file)}))
    doc = {"mode": "router", "listen": {"endpoints": [listen]},
           "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
           "transport": {"auth": {"usrpwd": {"dictionary_file": str(Path(dictionary_file).resolve())}}}}
    for k, v in router_settings(listen, dictionary_file, prefix, acl_file).items():
        node = doc
        *path, last = k.split("/")
        for part in path:
            node = node.setdefault(part, {})
        scratch = zenoh.Config()         # Zenoh's own JSON5 parser (the ACL file has comments)
        scratch.insert_json5(k, v)
        node[last] = json.loads(scratch.get_json(k))
    head = (f"// zenohd config of a propvent router (written by `propvent router --write-zenohd`): listens on {listen},\n"
            f"// authenticates against {dictionary_file}, enforces the access control of configs/acl.json5 for the\n"
            f"// key prefix {prefix!r}. Run: zenohd -c THIS_FILE (docs/security.md)\n")
    return head + json.dumps(doc, indent=2) + "\n"
