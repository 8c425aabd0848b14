"""Who holds a training: the process recorded in ``train_runs.holder_pid`` / ``holder_host``.

One definition for the writer (a training refuses to take over a run whose holder lives) and
for ``fmae check`` (a run marked running whose holder is gone was killed).
"""

from __future__ import annotations

import os
import socket

from fmae_eval.files import process_alive


def this_holder() -> tuple[int, str]:
    """(PID, host name) of this process, as recorded when it starts a training."""
    return os.getpid(), socket.gethostname()


def holder_gone(pid: int | None, host: str | None) -> bool:
    """True when no holder is recorded or it was on this host and its process has ended.

    A holder on another host cannot be checked from here and counts as alive.
    """
    if pid is None:
        return True
    return host == socket.gethostname() and not process_alive(pid)
