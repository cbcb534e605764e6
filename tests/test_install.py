"""Issue 12: the wheel carries its configs and the default model; installed into a fresh venv (no
checkout on its path), `propvent demo` runs from an empty directory.

The venv gets the wheel itself with --no-deps; its dependencies come from this test's own
environment through a path entry (no network). The checkout's editable install is not visible there:
a path entry does not run that directory's .pth files, so `import propvent` can only find the wheel."""
import json
import os
import shutil
import subprocess
import sys
import sysconfig
import venv
from pathlib import Path

import pytest

from propvent.core import net

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("install")
    wheels = tmp / "wheels"
    had_build = (ROOT / "build").exists()
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w",
                        str(wheels), str(ROOT)], capture_output=True, text=True, timeout=300)
    if not had_build:           # setuptools builds in the checkout: leave it as it was
        shutil.rmtree(ROOT / "build", ignore_errors=True)
    assert r.returncode == 0, r.stderr[-2000:]
    wheel = next(wheels.glob("propvent-*.whl"))
    env_dir = tmp / "venv"
    venv.EnvBuilder(with_pip=False).create(env_dir)
    py = env_dir / "bin" / "python"
    site = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          capture_output=True, text=True, check=True).stdout.strip()
    (Path(site) / "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    r = subprocess.run([sys.executable, "-m", "pip", "--python", str(py), "install", "--no-deps", "-q", str(wheel)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    empty = tmp / "empty"
    empty.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith("PROPVENT_") and k != "PYTHONPATH"}
    return py, env_dir / "bin" / "propvent", empty, env


def test_the_wheel_holds_configs_and_model_and_not_the_checkout(installed):
    py, _, empty, env = installed
    r = subprocess.run([str(py), "-c", "import propvent.core.config as c, propvent, json; "
                        "print(json.dumps([propvent.__file__, str(c.packaged_configs_dir()), str(c.models_dir())]))"],
                       cwd=empty, env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    paths = json.loads(r.stdout)
    assert all(str(ROOT) not in p for p in paths), paths      # from the wheel, not the checkout
    assert (Path(paths[1]) / "runtime.toml").is_file() and (Path(paths[2]) / "default.ubj").is_file()


def test_demo_runs_from_an_empty_directory(installed):
    py, exe, empty, env = installed
    for args in (["--version"], ["sim", "--help"]):
        r = subprocess.run([str(exe), *args], cwd=empty, env=env, capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr
    r = subprocess.run([str(py), "-m", "propvent", "--version"], cwd=empty, env=env, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0 and r.stdout.strip(), r.stderr
    tmp = empty.parent / "tmp"        # the system's temporary folder, for this demo
    tmp.mkdir()
    r = subprocess.run([str(exe), "demo", "--duration", "3", "--listen", f"tcp/127.0.0.1:{net.free_port()}"], cwd=empty,
                       env={**env, "TMPDIR": str(tmp)}, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, (r.stdout[-2000:], r.stderr[-3000:])
    assert "propvent demo summary" in r.stdout and "3000 received" in r.stdout
    assert (empty / "runs" / "demo").is_dir()          # outputs relative to the working directory
    assert str(tmp) in r.stdout and not list(tmp.iterdir())   # its credentials were there, and died with it
