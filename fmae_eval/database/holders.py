"""Who holds a training: the process recorded in ``train_runs.holder_pid`` / ``holder_host``.

One definition for the writer (a training refuses to take over a run whose holder lives) and
for ``fmae check`` (a run marked running whose holder is gone was killed).
"""

from __future__ import annotations

import os
import socket
from pathlib import Path


def this_holder() -> tuple[int, str]:
    """(PID, host name) of this process, as recorded when it starts a training."""
    return os.getpid(), socket.gethostname()


def process_alive(pid: int) -> bool:
    """Whether a process with this PID runs on this host (one of another user counts; a zombie,
    which has exited and only waits for its parent to read its status, does not)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        return stat[stat.rindex(")") + 2 :].split(" ", 1)[0] != "Z"
    except (OSError, ValueError):
        return True


def holder_gone(pid: int | None, host: str | None) -> bool:
    """True when no holder is recorded or it was on this host and its process has ended.

    A holder on another host cannot be checked from here and counts as alive.
    """
    if pid is None:
        return True
    return host == socket.gethostname() and not process_alive(pid)
