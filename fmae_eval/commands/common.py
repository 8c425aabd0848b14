"""What every command shares: the consoles, and turning errors into one line (options: commands/options.py)."""

from __future__ import annotations

import contextlib
import signal
from collections.abc import Iterator
from contextlib import contextmanager

import duckdb
import typer
from rich.console import Console

from fmae_eval.errors import FmaeError
from fmae_eval.stopping import Stopped, StopRequest, stop_on_signals, stopped_by

# Messages are markup for their styling only: every piece of data in one goes through
# rich.markup.escape, so a run name like "[/bold]" prints as it is. soft_wrap keeps a result
# line whole when stdout is a pipe.
console = Console(soft_wrap=True)
err_console = Console(stderr=True, soft_wrap=True)

EXIT_USAGE = 2  # bad input, a locked or foreign database, nothing to do


def fail(message: str, code: int = EXIT_USAGE) -> None:
    """Prints "error: `message`" on stderr and exits with `code`."""
    err_console.print(f"[bold red]error:[/] {message}", highlight=False, markup=True, soft_wrap=True)
    raise typer.Exit(code)


def _interrupted(exc: BaseException) -> bool:
    """Ctrl-C, also when DuckDB turned it into an error of its own mid-query."""
    if isinstance(exc, (KeyboardInterrupt, duckdb.InterruptException)):
        return True
    return isinstance(exc, RuntimeError) and str(exc).strip() == "Query interrupted"


def _stop_behind(exc: BaseException, request: StopRequest) -> Stopped | None:
    """The stop `exc` is (or was caused by): SIGTERM, Ctrl-C, or Ctrl-C as DuckDB reports it mid-query."""
    stopped = stopped_by(exc, request)
    if stopped is None and _interrupted(exc):
        return Stopped(signal.SIGINT)
    return stopped


@contextmanager
def user_errors(interrupted: str | None = None) -> Iterator[None]:
    """FmaeError raised inside becomes `error: <message>` on stderr and its exit code (2 for most).

    With `interrupted` (what a stop leaves, e.g. "nothing was written"), Ctrl-C or SIGTERM inside
    becomes that one line ("interrupted (Ctrl-C): ..." or "stopped by SIGTERM: ...") and exit code
    130 or 143, instead of a traceback or a silent death by the signal (a scheduler's SIGTERM leaves
    the command's temporary files to its cleanup, as Ctrl-C does). Commands that stop in their own
    way (ingest, features build, train) leave it out.
    """
    # SIGTERM raises Stopped inside; Ctrl-C stays Python's KeyboardInterrupt
    with stop_on_signals((signal.SIGTERM,)) if interrupted is not None else contextlib.nullcontext(StopRequest()) \
            as request:
        try:
            yield
        except BaseException as exc:
            stopped = _stop_behind(exc, request) if interrupted is not None else None
            if stopped is not None:
                fail(f"{stopped.how}: {interrupted}", stopped.exit_code)
            if isinstance(exc, FmaeError):
                fail(str(exc).replace("[", r"\["), exc.exit_code)
            raise
