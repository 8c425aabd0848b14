"""Every process fmae starts dies with its parent (issue 22, the class of #11): a child armed by
`fmae_eval.processes` is gone within a few seconds of its parent's SIGKILL, through the kernel
(PR_SET_PDEATHSIG) and, where that is missing, through the watchdog thread alone."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from fmae_eval import processes
from tests.helpers import REPO_ROOT

GONE_WITHIN_S = 5.0

# the child: arms itself as `python -m fmae_eval` does, says so, and would live ten minutes
CHILD = """
import os, sys, time
from fmae_eval import processes
if sys.argv[1] == "watchdog":
    processes.PR_SET_PDEATHSIG = 0  # not an option prctl knows: only the watchdog thread is left
processes.die_with_parent_if_asked()
print(os.getpid(), os.environ.get(processes.PARENT_ENV), flush=True)
time.sleep(600)
"""
# the parent: starts the child with child_environment (as fmae's demo and feature packer do) and waits
PARENT = """
import subprocess, sys
from fmae_eval import processes
child = subprocess.Popen([sys.executable, "-c", sys.argv[1], sys.argv[2]], env=processes.child_environment())
child.wait()
"""


def alive(pid: int) -> bool:
    """Whether `pid` runs (a zombie, dead but not yet reaped by its new parent, does not)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def wait_gone(pids: list[int], seconds: float) -> list[int]:
    """The pids still alive after waiting up to `seconds` for them to end."""
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline and any(alive(p) for p in pids):
        time.sleep(0.05)
    return [p for p in pids if alive(p)]


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc to see the orphan")
@pytest.mark.parametrize("how", ["pdeathsig", "watchdog"])
def test_a_child_dies_with_its_killed_parent(how: str) -> None:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO_ROOT), os.environ.get("PYTHONPATH", "")]))
    env.pop(processes.PARENT_ENV, None)
    parent = subprocess.Popen([sys.executable, "-c", PARENT, CHILD, how], stdout=subprocess.PIPE, text=True, env=env)
    child = 0
    try:
        assert parent.stdout is not None
        line = parent.stdout.readline().split()
        child = int(line[0])
        assert line[1] == "None"  # the variable is taken: the child's own children would not inherit it
        assert alive(child)
        parent.send_signal(signal.SIGKILL)
        parent.wait()
        assert wait_gone([child], GONE_WITHIN_S) == [], f"the child outlived its parent by {GONE_WITHIN_S} s"
    finally:
        parent.kill()
        parent.wait()
        if child and alive(child):
            os.kill(child, signal.SIGKILL)


def test_a_child_whose_parent_is_already_gone_dies_at_once() -> None:
    """The parent named in the variable is not this process's parent (it died before the child armed)."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO_ROOT), os.environ.get("PYTHONPATH", "")]))
    env[processes.PARENT_ENV] = "1" if os.getpid() != 1 else "2"
    started = time.monotonic()
    result = subprocess.run([sys.executable, "-c", CHILD, "pdeathsig"], env=env, capture_output=True, timeout=60)
    assert result.returncode == -signal.SIGKILL and result.stdout == b""
    assert time.monotonic() - started < 30


def test_a_process_a_user_started_is_not_armed(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(processes.PARENT_ENV, raising=False)
    monkeypatch.delenv(processes.TORCHRUN_ENV, raising=False)
    processes.die_with_parent_if_asked()
    assert processes._armed_in != os.getpid()
