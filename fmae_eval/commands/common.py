"""What every command shares: the consoles, and turning errors into one line (options: commands/options.py)."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import duckdb
import typer
from rich.console import Console

from fmae_eval.errors import FmaeError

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


EXIT_INTERRUPTED = 130  # the shell's convention after SIGINT


def _interrupted(exc: BaseException) -> bool:
    """Ctrl-C, also when DuckDB turned it into an error of its own mid-query."""
    if isinstance(exc, (KeyboardInterrupt, duckdb.InterruptException)):
        return True
    return isinstance(exc, RuntimeError) and str(exc).strip() == "Query interrupted"


@contextmanager
def user_errors(interrupted: str | None = None) -> Iterator[None]:
    """FmaeError raised inside becomes `error: <message>` on stderr and its exit code (2 for most).

    With `interrupted` (what Ctrl-C leaves, e.g. "nothing was written"), Ctrl-C inside becomes
    that one line and exit code 130 instead of a traceback. Commands that stop in their own way
    (ingest, features build, train) leave it out.
    """
    try:
        yield
    except FmaeError as exc:
        fail(str(exc).replace("[", r"\["), exc.exit_code)
    except (KeyboardInterrupt, Exception) as exc:
        if interrupted is None or not _interrupted(exc):
            raise
        fail(f"interrupted (Ctrl-C): {interrupted}", EXIT_INTERRUPTED)
