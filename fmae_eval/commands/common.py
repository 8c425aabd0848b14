"""What every command shares: the consoles, and turning errors into one line (options: commands/options.py)."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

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
    err_console.print(f"[bold red]error:[/] {message}", highlight=False, markup=True, soft_wrap=True)
    raise typer.Exit(code)


@contextmanager
def user_errors() -> Iterator[None]:
    """FmaeError raised inside becomes `error: <message>` on stderr and its exit code (2 for most)."""
    try:
        yield
    except FmaeError as exc:
        fail(str(exc).replace("[", r"\["), exc.exit_code)
