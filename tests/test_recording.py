"""propvent.monitor.recording (batched Rerun logging), propvent.monitor.recording_read (reading .rrd files back), propvent.monitor.review (`propvent review`)."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from propvent.monitor.recording import Recorder
from propvent.monitor.recording_read import format_summary, summarize
from propvent.cli import main as propvent_main

RERUN_CLI = Path(sys.executable).parent / "rerun"
N = 2000
DENSE = ["signals/i_a", "signals/speed_rpm", "features/rms", "state/predicted"]
EVENTS = [(10, "commands/events", "mode -> 2", "INFO"),
          (500, "commands/events", "mode -> 3", "INFO"),
          (1234, "warnings", "malformed message: missing field 'seq'", "WARN")]


def _write(path: Path, method: str, prefix: str = "") -> None:
    seq = np.arange(N)
    t = seq * 1e-3
    rng = np.random.default_rng(1)
    data = {k: rng.standard_normal(N) for k in DENSE}
    with Recorder(path, flush_every=200, prefix=prefix, method=method,
                  recording_id=f"test-{method}-{prefix}") as rec:
        i = 0
        for step in [1] * 150 + [7] * 50 + [100] * 16:  # single-row calls, odd blocks, big blocks
            rec.log_rows(seq[i:i + step], t[i:i + step], {k: v[i:i + step] for k, v in data.items()})
            i += step
        rec.log_rows(seq[i:], t[i:], {k: v[i:] for k, v in data.items()})
        # truth arrives late, in its own calls, with its own seqs (50 samples later)
        for j in range(0, N, 100):
            s = np.arange(j, j + 100) + 50
            rec.log_rows(s, s * 1e-3, {"state/truth": (s // 500 % 4 + 1).astype(float)})
        for s, path_, text, level in EVENTS:
            rec.log_event(s, s * 1e-3, path_, text, level=level)


@pytest.fixture(scope="module", params=["columns", "record_batch"])
def recording(request, tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("rrd") / f"rec_{request.param}.rrd"
    _write(path, request.param)
    return path


def test_rrd_verify_cli(recording):
    assert RERUN_CLI.exists(), f"rerun CLI not found next to {sys.executable}"
    r = subprocess.run([str(RERUN_CLI), "rrd", "verify", str(recording)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr


def test_summarize_entities_rows_ranges(recording):
    s = summarize(recording)
    ents = s["entities"]
    expected = {"/" + k for k in DENSE} | {"/state/truth", "/commands/events", "/warnings"}
    assert set(ents) == expected
    for k in DENSE:
        e = ents["/" + k]
        assert e["rows"] == N
        assert e["seq"] == (0, N - 1)
        assert e["sim_time"] == pytest.approx((0.0, (N - 1) * 1e-3))
        assert e["components"] == ["Scalars:scalars"]
    assert ents["/state/truth"]["rows"] == N
    assert ents["/state/truth"]["seq"] == (50, N + 49)
    assert ents["/commands/events"]["rows"] == 2
    assert ents["/warnings"]["rows"] == 1
    assert "TextLog:text" in ents["/warnings"]["components"]
    assert s["seq"] == (0, N + 49)
    assert s["total_rows"] == 5 * N + 3
    assert s["application_id"] == "propvent"
    text = format_summary(s)
    assert "/state/truth" in text and str(N) in text


def test_blueprint_is_stored(recording):
    from rerun.chunk import RrdReader
    assert RrdReader(recording).blueprints(), "default blueprint missing from the .rrd"


def test_disabled_recorder_is_noop(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    rec = Recorder(None)
    assert not rec.enabled and rec.rec is None
    rec.log_rows(np.arange(5), np.arange(5) * 1e-3, {"signals/i_a": np.ones(5)})
    rec.log_rows(1, 0.001, {"signals/i_a": [1.0, 2.0, 3.0]})  # not even validated
    rec.log_event(0, 0.0, "commands/events", "hello")
    rec.flush()
    rec.close()
    rec.close()
    assert rec.values_sent == 0
    assert list(tmp_path.iterdir()) == []


def test_nan_dropped_and_length_checked(tmp_path):
    path = tmp_path / "nan.rrd"
    rec = Recorder(path, flush_every=50)
    v = np.arange(100.0)
    v[::4] = np.nan
    rec.log_rows(np.arange(100), np.arange(100) * 1e-3, {"state/truth": v, "signals/i_a": np.ones(100)})
    with pytest.raises(ValueError, match="signals/i_b"):
        rec.log_rows(np.arange(3), np.arange(3) * 1e-3, {"signals/i_b": np.ones(2)})
    rec.close()
    ents = summarize(path)["entities"]
    assert ents["/state/truth"]["rows"] == 75
    assert ents["/signals/i_a"]["rows"] == 100


def test_two_recorders_do_not_mix(tmp_path):
    a = Recorder(tmp_path / "a.rrd", prefix="thr1")
    b = Recorder(tmp_path / "b.rrd", prefix="thr2")
    for r in (a, b):
        r.log_rows(np.arange(10), np.arange(10) * 1e-3, {"signals/i_a": np.ones(10)})
    a.close()
    b.close()
    assert set(summarize(tmp_path / "a.rrd")["entities"]) == {"/thr1/signals/i_a"}
    assert set(summarize(tmp_path / "b.rrd")["entities"]) == {"/thr2/signals/i_a"}


def test_review_cli(recording, tmp_path, capsys, monkeypatch):
    assert propvent_main(["review", str(recording), "--summary"]) == 0
    out = capsys.readouterr().out
    assert "/signals/i_a" in out and "2000" in out

    missing = tmp_path / "nope.rrd"
    assert propvent_main(["review", str(missing)]) == 2
    assert str(missing) in capsys.readouterr().err

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    if sys.platform.startswith("linux"):
        assert propvent_main(["review", str(recording)]) != 0
        assert "--summary" in capsys.readouterr().err


def test_review_of_a_truncated_recording_says_why_in_one_line(recording, tmp_path):
    """Issue 20 item 5: Rerun's no-footer warning used to print with a stray source line."""
    data = recording.read_bytes()
    torn = 0
    # two cuts 8 bytes apart: a cut that happens to fall between two messages leaves a readable prefix,
    # but two cuts that close cannot both do so
    for cut in (len(data) // 2, len(data) // 2 + 8):
        bad = tmp_path / f"cut{cut}.rrd"
        bad.write_bytes(data[:cut])
        r = subprocess.run([sys.executable, "-m", "propvent.cli", "review", str(bad), "--summary"], capture_output=True,
                           text=True, timeout=120)
        if r.returncode == 0:
            continue
        torn += 1
        assert r.returncode == 2
        lines = r.stderr.splitlines()
        assert len(lines) == 2 and lines[0].startswith("propvent review: cannot read") and "salvage" in lines[1], r.stderr
    assert torn >= 1


def test_spawn_without_display_fails_fast(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    if sys.platform.startswith("linux"):
        with pytest.raises(RuntimeError, match="display"):
            Recorder("", mode="spawn")
    with pytest.raises(ValueError, match="mode"):
        Recorder("x.rrd", mode="bogus")


def test_review_is_a_cli_subcommand(recording, capsys):
    assert propvent_main(["review", str(recording), "--summary"]) == 0
    assert "/state/truth" in capsys.readouterr().out


def test_segments_each_verify_and_review_shows_them_all(tmp_path, capsys):
    """A killed writer loses only its last segment: every finished one is a complete .rrd."""
    import time as _time
    from propvent.monitor.recording_read import recording_files
    rec = Recorder(tmp_path / "seg.rrd", flush_every=10, segment_s=0.2)
    for i in range(6):
        rec.log_rows(np.arange(i * 10, i * 10 + 10), np.arange(10) * 1e-3, {"signals/i_a": np.ones(10)})
        _time.sleep(0.25)
    rec.close()
    files = recording_files(tmp_path / "seg.rrd")
    assert len(files) >= 3 and rec.target == str(tmp_path / "seg")
    assert recording_files(files[1]) == files == recording_files(tmp_path / "seg")
    for f in files:
        assert subprocess.run([str(RERUN_CLI), "rrd", "verify", str(f)], capture_output=True).returncode == 0
    assert propvent_main(["review", str(files[0]), "--summary"]) == 0
    out = capsys.readouterr().out
    assert f"({len(files)} segments)" in out and f"{len(files)} of {len(files)} segments read" in out
    # the layout beside the segments, a blueprint file the viewer opens after them (review passes it last)
    from propvent.monitor.recording_read import layout_file
    assert layout_file(files[0]) == [tmp_path / "seg" / "blueprint.rbl"]
    assert (tmp_path / "seg" / "blueprint.rbl").read_bytes()[:3] == b"RRF"


def test_review_web_serves_the_segments_and_their_layout(tmp_path):
    """`propvent review DIR --web` as a real process: Rerun's web viewer serves the recording's segments
    and its blueprint.rbl (started, its URL printed, stopped by SIGINT with exit 0). The browser side is
    tests/test_browser.py (`make browser-test`)."""
    import signal
    import time as _time
    from conftest import ROOT, propvent_cmd
    from propvent.core import net
    rec = Recorder(tmp_path / "web.rrd", flush_every=10, segment_s=5.0)
    rec.log_rows(np.arange(10), np.arange(10) * 1e-3, {"signals/i_a": np.ones(10)})
    rec.close()
    assert (tmp_path / "web" / "blueprint.rbl").is_file()
    proc = subprocess.Popen(propvent_cmd("review", str(tmp_path / "web"), "--web", "--web-port", str(net.free_port()),
                                         "--grpc-port", str(net.free_port())),
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        lines, end = [""], _time.monotonic() + 60
        while _time.monotonic() < end and "open http" not in lines[-1]:
            lines.append(proc.stdout.readline())
            if not lines[-1] and proc.poll() is not None:
                break
        assert "open http" in lines[-1], proc.stderr.read() if proc.poll() is not None else lines
        assert any("serving 2 file(s)" in ln for ln in lines), lines     # one segment and the layout
    finally:
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
