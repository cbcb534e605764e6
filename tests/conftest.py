import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture
def endpoint():
    from propvent import net
    return f"tcp/127.0.0.1:{net.free_port()}"


def propvent_cmd(*args):
    """The real console entry point, run as its own process with this interpreter."""
    return [sys.executable, "-m", "propvent.cli", *args]


def run_propvent(*args, timeout=120, check=True):
    r = subprocess.run(propvent_cmd(*args), capture_output=True, text=True, timeout=timeout, cwd=ROOT)
    if check and r.returncode != 0:
        raise AssertionError(f"propvent {' '.join(args)} failed ({r.returncode}):\n{r.stdout}\n{r.stderr}")
    return r
