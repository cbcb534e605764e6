"""Bad command lines (issue 10 item 9): real `propvent` processes, exit code 2, one line, no traceback;
the demo checks its model and arguments before it starts anything; endpoints are parsed, not prefixes."""
import time

import pytest

from conftest import run_propvent
from propvent.core import net

BAD = [
    ("sim", "--rate", "0"), ("sim", "--rate", "-100"), ("sim", "--batch", "0"), ("sim", "--duration", "-5"),
    ("sim", "--thrusters", "0"), ("sim", "--thrusters", "-2"), ("sim", "--condition", "abc"),
    ("sim", "--condition", "wind=20,period"), ("sim", "--condition", "wind=20,period=0,hs=5"),
    ("monitor", "--thrusters", "0"), ("monitor", "--duration", "0"), ("bench", "--rates", "1000,-1"),
    ("drill", "--duration", "0"), ("demo", "--condition", "abc"), ("demo", "--duration", "-1"),
    ("sim", "--listen", "tcp/127.evil.example:7447"), ("sim", "--connect", "tcp/example.com:7447"),
    ("monitor", "--connect", "tls/192.0.2.1:7447"), ("demo", "--listen", "tcp/0.0.0.0:7447"),
    # issue 20 item 5: a key-expression wildcard as a thruster name (was a zenoh.ZError traceback), a batch
    # beyond what any receiver accepts ([wire] max_batch)
    ("sim", "--thruster", "po/d*"), ("monitor", "--thruster", "pod*"), ("sim", "--batch", "100000"),
]


def _one_line_error(r):
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    assert "Traceback" not in r.stderr and "Traceback" not in r.stdout, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip() and not ln.startswith("usage:") and not ln.startswith(" ")]
    assert len(lines) == 1 and "error" in lines[0], r.stderr


@pytest.mark.parametrize("args", BAD, ids=[" ".join(a) for a in BAD])
def test_bad_arguments_exit_2_with_one_line(args):
    _one_line_error(run_propvent(*args, timeout=60, check=False))


def test_corrupt_and_missing_models_are_named_in_one_line(tmp_path, small_model):
    bad = tmp_path / "corrupt.ubj"
    bad.write_bytes(b"\x00not a model" * 10)
    bad.with_suffix(".json").write_text(small_model.with_suffix(".json").read_text())
    r = run_propvent("monitor", "--model", str(bad), "--duration", "1", check=False)
    _one_line_error(r)
    assert "corrupt.ubj" in r.stderr
    for model in (str(bad), str(tmp_path / "missing.ubj")):
        t = time.monotonic()
        r = run_propvent("demo", "--model", model, "--duration", "5", check=False)
        took = time.monotonic() - t
        _one_line_error(r)
        assert model.split("/")[-1] in r.stderr and "propvent demo: plant" not in r.stdout   # nothing was started
        print(f"demo with {model.split('/')[-1]}: exit 2 after {took:.1f} s")


@pytest.mark.parametrize("ep, loop", [
    ("tcp/127.0.0.1:7447", True), ("tcp/127.8.9.10:1", True), ("tcp/[::1]:7447", True), ("tcp/localhost:7447", True),
    ("udp/127.0.0.1:7447#iface=lo", True), ("tcp/127.evil.example:7447", False), ("tcp/0.0.0.0:7447", False),
    ("tcp/[::]:7447", False), ("tcp/192.0.2.1:7447", False), ("tcp/127.0.0.1.example:7447", False),
    ("tcp/localhost.example:7447", False), ("unixsock-stream//tmp/zenoh.sock", True),
])
def test_loopback_is_parsed_not_prefixed(ep, loop):
    assert net.is_loopback(ep) is loop


def test_non_loopback_needs_tls_and_authentication(tmp_path):
    with pytest.raises(ValueError, match="plaintext"):
        net.zenoh_config(connect="tcp/192.0.2.1:7447")
    with pytest.raises(ValueError, match="authentication"):
        net.zenoh_config(connect="tls/192.0.2.1:7447")
    creds = net.make_credentials(tmp_path / "c")
    conf = net.zenoh_config(creds["monitor"], connect="tls/192.0.2.1:7447")   # checked only: nothing is opened
    assert conf is not None
    for bad in ("tcp/127.0.0.1", "nonsense", "tcp/127.0.0.1:99999"):
        with pytest.raises(ValueError):
            net.parse_endpoint(bad)


# --- issue 21 item 4: names and messages that say what is really wrong ---------------------------

def test_a_folder_or_a_non_model_file_given_as_model_is_named_as_such():
    r = run_propvent("monitor", "--model", "models", "--duration", "1", check=False)
    _one_line_error(r)
    assert "models is a folder, not a model" in r.stderr and "PROPVENT_MODELS" in r.stderr
    r = run_propvent("monitor", "--model", "README.md", "--duration", "1", check=False)
    _one_line_error(r)
    assert "README.md exists but is not a model file" in r.stderr and "not found" not in r.stderr


@pytest.mark.parametrize("extra", [(), ("--summary",)], ids=["viewer", "summary"])
def test_review_of_a_file_that_is_no_recording_says_so(extra):
    r = run_propvent("review", "README.md", *extra, check=False)
    _one_line_error(r)
    assert "README.md is not a Rerun recording" in r.stderr and "salvage" not in r.stderr


def test_a_port_in_use_names_the_endpoint(endpoint):
    holder = net.open_session(listen=endpoint)       # a real listener on the port
    try:
        for cmd in (("sim", "--duration", "1"), ("demo", "--duration", "3")):
            r = run_propvent(*cmd, "--listen", endpoint, check=False)
            _one_line_error(r)
            assert endpoint in r.stderr and "None" not in r.stderr, r.stderr
    finally:
        holder.close()


def test_a_missing_configs_folder_is_an_error():
    r = run_propvent("--configs", "/nonexistent", "sim", "--help", check=False)
    _one_line_error(r)
    assert "/nonexistent" in r.stderr


def test_a_partial_config_override_is_merged_key_by_key(tmp_path, monkeypatch):
    from propvent.core import config
    (tmp_path / "runtime.toml").write_text("[demo]\nduration = 7.0\n")
    r = run_propvent("--configs", str(tmp_path), "demo", "--help")
    assert "(default: 7.0)" in r.stdout and "Traceback" not in r.stderr
    monkeypatch.setenv("PROPVENT_CONFIGS", str(tmp_path))
    rt = config.load("runtime.toml")
    assert rt["demo"]["duration"] == 7.0 and rt["demo"]["condition"] and rt["zenoh"]["default_endpoint"]


def test_rerun_is_a_folder_and_json_a_path_in_every_command():
    from propvent.cli import build_parser
    sub = next(a for a in build_parser()._actions if a.dest == "cmd")
    jsons = reruns = 0
    for name, p in sub.choices.items():
        for act in p._actions:
            if "--json" in act.option_strings:
                jsons += 1
                assert act.nargs == "?" and act.const == "-" and act.metavar == "FILE", name
            if "--rerun" in act.option_strings:
                reruns += 1
                assert act.metavar == "DIR" and "folder" in act.help, name
    assert jsons == 3 and reruns == 2


# --- issue 21 item 5: commands write under runs/ unless told; only `make reports` writes reports/, models/ ---

WRITERS = ("drill", "bench-plant", "bench", "evaluate", "control-eval", "tune")


def test_default_outputs_are_run_folders_and_make_reports_names_its_own(tmp_path, monkeypatch):
    import re
    from conftest import ROOT
    from propvent.cli import build_parser
    from propvent.training.tune import default_model_target
    sub = next(a for a in build_parser()._actions if a.dest == "cmd")
    for name in WRITERS:
        out = next(a for a in sub.choices[name]._actions if a.dest == "out")
        assert out.default.startswith(f"runs/{name}"), (name, out.default)
    monkeypatch.delenv("PROPVENT_MODELS", raising=False)
    assert str(default_model_target("default")) == "runs/train/default.ubj"
    monkeypatch.setenv("PROPVENT_MODELS", str(tmp_path))
    assert default_model_target("default") == tmp_path / "default.ubj"
    make = open(f"{ROOT}/Makefile").read().split("\nreports:", 1)[1]
    lines = re.findall(r"propvent (\S+) ([^\n]*)", make)
    assert {c for c, _ in lines} >= set(WRITERS) | {"train"}
    for cmd, args in lines:
        if cmd in WRITERS or cmd == "train":
            assert re.search(r"--out (reports|models)(/|$| )", args), (cmd, args)


# --- issue 21 item 3: a summary says plainly when a run was not real time ------------------------

def test_an_overloaded_run_says_it_was_not_real_time():
    """The demo's summary from the figures of a loaded run (issue 21: latency p50 0.85 s, 38 fail-safes)
    and of a good one (reports/demo_summary.txt), through the demo's own formatter."""
    from propvent.demo import _summary_text
    from propvent.core import realtime
    mon = {"counts": {"samples": 60000, "lost": 0, "gaps": 0}, "bad": 0, "accuracy_vs_truth": 0.8, "samples_with_truth": 1,
           "switches": 3, "ineffective_switches": 0, "latency_us": {"p50": 850000, "p99": 4.5e6},
           "compute_us_per_sample": 100.0, "classifier_backend": "compiled"}
    loaded = {"samples": 60000, "lateness_us_p50": 850000.0, "lateness_us_p99": 4.5e6, "failsafes": 38}
    text = _summary_text(mon, loaded, None, 1000.0, load=[12.0, 9.0, 8.0])
    line = next(ln for ln in text.splitlines() if "real time" in ln)
    assert "NOT REAL TIME" in line and "850.0 ms late" in line and "38 fail-safe" in line
    assert "load average 12.0 / 9.0 / 8.0" in line and "overloaded machine, not the monitor" in line
    good = {"samples": 60000, "lateness_us_p50": 143.0, "lateness_us_p99": 900.0, "failsafes": 0}
    assert "real time         yes" in _summary_text(mon, good, None, 1000.0, load=[0.5, 0.5, 0.5])
    echo = [{"rate_hz": 1000.0, "receive": "block", "one_way_us": {"p50": 5000.0}, "lost": 0}]
    assert "24x its usual" in realtime.echo_evidence(echo)[0]
    assert realtime.echo_evidence([{**echo[0], "one_way_us": {"p50": 210.0}}]) == []


def test_the_markdown_table_helper():
    from propvent.core.markdown import table
    assert table(["a", "b"], [[1, "x|y"]], "lr") == "| a | b |\n|---|---:|\n| 1 | x\\|y |"

def test_credentials_layout(tmp_path):
    """`propvent credentials DIR --monitor ...`: the documented layout (docs/security.md), private files,
    per-monitor users bound to their thrusters in the router's ACL; a used folder is refused."""
    import json
    import stat
    d = tmp_path / "creds"
    r = run_propvent("credentials", str(d), "--monitor", "pod1", "--monitor", "pod2,pod3")
    assert "monitor2" in r.stdout
    assert stat.S_IMODE(d.stat().st_mode) == 0o700
    names = sorted(p.name for p in d.iterdir())
    assert names == ["acl.json5", "identities.json", "monitor1.json5", "monitor2.json5", "observer.json5",
                     "passwords.txt", "plant.json5"]
    assert all(stat.S_IMODE(p.stat().st_mode) == 0o600 for p in d.iterdir())
    users = json.loads((d / "identities.json").read_text())["users"]
    assert users["monitor2"] == {"role": "monitor", "thrusters": ["pod2", "pod3"], "config": "monitor2.json5"}
    assert [ln.split(":")[0] for ln in (d / "passwords.txt").read_text().split()] == list(users)
    acl = json.loads((d / "acl.json5").read_text())
    rule = {r["id"]: r for r in acl["rules"]}["monitor1_put"]
    assert rule["key_exprs"] == [f"propvent/fantasy/pod1/{t}" for t in ("cmd", "state", "heartbeat")]
    assert json.loads((d / "monitor1.json5").read_text())["transport"]["auth"]["usrpwd"]["user"] == "monitor1"
    r = run_propvent("credentials", str(d), check=False)
    assert r.returncode == 2 and "not an empty folder" in r.stderr
