"""Who holds a training: the process recorded in ``train_runs.holder_pid`` / ``holder_host``.

One definition for the writer (a training refuses to take over a run whose holder lives) and
for ``fmae check`` (a run marked running whose holder is gone was killed).
"""

from __future__ import annotations

import os
import re
import shlex
import socket
from pathlib import Path

from fmae_eval.files import process_alive

COMMAND_SHOWN_CHARS = 200  # a holder's command line is cut after this many characters
_CONTROL = re.compile(r"[\x00-\x1f\x7f]")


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


def process_command(pid: int) -> str | None:
    """How a user would recognise process `pid` of this host: `fmae ARGS` for an fmae command
    (`python -m fmae_eval ...`, the `fmae` console script, a torchrun rank of either), else its
    command line (cut at COMMAND_SHOWN_CHARS); None when it cannot be read (another host, no /proc)."""
    try:
        raw = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return None
    args = [os.fsdecode(a) for a in raw.split(b"\0") if a]
    if not args:
        return None
    rest: list[str] | None = None
    for i, arg in enumerate(args):
        if arg == "-m" and i + 1 < len(args) and args[i + 1] == "fmae_eval":
            rest = args[i + 2 :]
            break
        if Path(arg).name == "fmae" and (i == 0 or Path(args[0]).name.startswith("python")):
            rest = args[i + 1 :]
            break
    if rest is not None:
        shown = shlex.join(["fmae", *(rest[1:] if rest[:1] == ["--"] else rest)])
    else:
        shown = shlex.join(args)
    shown = _CONTROL.sub(lambda m: repr(m.group())[1:-1], shown)  # one line: `python -c` code may hold newlines
    return shown if len(shown) <= COMMAND_SHOWN_CHARS else shown[: COMMAND_SHOWN_CHARS - 3] + "..."
