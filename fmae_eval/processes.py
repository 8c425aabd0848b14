"""Every process fmae starts dies with its parent, however the parent ends (SIGKILL included).

A torchrun rank, a reader process of `fmae ingest`, the feature-pack writer of training, a step of
`make demo`: each calls `die_with_parent()` as it starts. On Linux the kernel then kills it the
moment its parent exits (prctl PR_SET_PDEATHSIG with SIGKILL); everywhere, a watchdog thread
checks every PARENT_POLL_S seconds whether the process was re-parented (its parent's PID is no
longer its parent's) and kills it then, which also covers a parent that died before the request
was made. The process is killed, not asked to stop: an orphaned torchrun rank sits in C++
(TCPStore retries, a collective) where no Python signal handler runs, and what fmae writes
survives a kill (a checkpoint is replaced by a rename, a run is written in one transaction, and
the staging and spill folders of a dead process are removed by the next run).

A child started with `child_environment()` arms itself as `python -m fmae_eval` (or a module
that calls `die_with_parent_if_asked()`) starts: the variable it finds names the PID of the
parent it must outlive no longer. A torchrun rank arms itself when torchrun's variables are there
(`under_torchrun()`), with the parent it has when it starts: the torchrun agent.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import sys
import threading
import time
from collections.abc import Mapping

PR_SET_PDEATHSIG = 1  # linux/prctl.h
PARENT_POLL_S = 0.5  # the watchdog looks at its parent's PID this often
PARENT_ENV = "FMAE_PARENT_PID"  # set by child_environment: the PID of the process that started the child
TORCHRUN_ENV = "TORCHELASTIC_RUN_ID"  # set by torchrun's agent for every rank it starts
EXIT_PARENT_GONE = 1  # where no SIGKILL exists: the exit code of a process whose parent died

_armed_in: int | None = None  # the PID of the process that armed itself (a forked child inherits the value)


def _die() -> None:
    """Ends this process at once (SIGKILL where there is one: nothing is run on the way out)."""
    if hasattr(signal, "SIGKILL"):
        os.kill(os.getpid(), signal.SIGKILL)
    os._exit(EXIT_PARENT_GONE)


def _watch(parent_pid: int) -> None:
    while os.getppid() == parent_pid:
        time.sleep(PARENT_POLL_S)
    _die()


def die_with_parent(parent_pid: int | None = None) -> None:
    """Makes this process die when `parent_pid` (default: its parent now) is no longer its parent.

    Linux kills it with SIGKILL when the parent exits (PR_SET_PDEATHSIG, which follows the thread
    that started the process: start children from a thread that lives as long as they should);
    a daemon thread notices a changed parent anywhere else. A second call in the same process
    does nothing; a process whose parent is already gone dies here."""
    global _armed_in
    if _armed_in == os.getpid():
        return
    _armed_in = os.getpid()
    parent = os.getppid() if parent_pid is None else parent_pid
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
    if os.getppid() != parent:  # the parent died before the request took effect
        _die()
    threading.Thread(target=_watch, args=(parent,), name="fmae-parent-watchdog", daemon=True).start()


def child_environment(env: Mapping[str, str] | None = None) -> dict[str, str]:
    """`env` (default: this process's environment) for a child that is to die with this process:
    the child calls `die_with_parent_if_asked()` as it starts (`python -m fmae_eval` does)."""
    return {**(os.environ if env is None else env), PARENT_ENV: str(os.getpid())}


def under_torchrun() -> bool:
    """Whether torchrun's agent started this process (its variables are set)."""
    return TORCHRUN_ENV in os.environ


def die_with_parent_if_asked() -> None:
    """Arms `die_with_parent` when this process was started with `child_environment()` (the
    variable is removed, so that this process's own children do not take it for theirs) or by
    torchrun; otherwise, a process a user started, does nothing."""
    asked = os.environ.pop(PARENT_ENV, None)
    if asked is not None and asked.isdigit():
        die_with_parent(int(asked))
    elif under_torchrun():
        die_with_parent()
