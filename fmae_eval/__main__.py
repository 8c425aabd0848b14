"""`python -m fmae_eval` and the `fmae` console script."""

from __future__ import annotations

import atexit
import os
import sys
import threading

from fmae_eval.openmp import passive_waiting
from fmae_eval.processes import die_with_parent_if_asked


def main() -> None:
    """`python -m fmae_eval`: runs the CLI; exits 130 if Ctrl-C lands while it imports. A torchrun
    rank, or a child fmae started, dies with its parent (fmae_eval.processes). OpenMP's threads wait
    passively unless the user chose otherwise (fmae_eval.openmp), set before torch loads."""
    passive_waiting()
    die_with_parent_if_asked()
    try:
        from fmae_eval.cli import app  # the imports take a moment: Ctrl-C may land here
    except KeyboardInterrupt:
        sys.stderr.write("error: interrupted (Ctrl-C) while starting; nothing was done\n")
        raise SystemExit(130) from None
    app(prog_name="fmae")


def run() -> None:
    """The `fmae` console script and `python -m fmae_eval`: ``main()``, then the process ends without
    tearing the interpreter down (see ``_leave``)."""
    try:
        main()
    except SystemExit as leaving:
        _leave(leaving.code)
    _leave(0)


def _leave(code: object) -> None:
    """Ends the process as ``sys.exit(code)`` would, less the interpreter's teardown.

    A finished command has closed its files and databases (every write is context-managed), so what
    the interpreter's finalisation still does is free memory: with torch imported that costs 0.5-1 s
    of CPU (measured: ``python -c 'import torch'`` 1.7-2.1 s against 1.2-1.4 s when it ends with
    ``os._exit``). What must still happen does: the threads' exit hooks and joins
    (``threading._shutdown``, as the interpreter runs them), the ``atexit`` functions (Ray, temporary
    folders' finalizers, multiprocessing), and stdout and stderr flushed."""
    if code is None:
        status = 0
    elif isinstance(code, int):
        status = code
    else:  # sys.exit("message"): printed to stderr, status 1
        sys.stderr.write(f"{code}\n")
        status = 1
    shutdown = getattr(threading, "_shutdown", None)
    if shutdown is not None:
        shutdown()
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe (`fmae ... | head`) or a closed stream
            pass
    os._exit(status)


if __name__ == "__main__":
    run()
