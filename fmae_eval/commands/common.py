"""What every command shares: consoles, the --db option, and turning errors into one line."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from fmae_eval.errors import FmaeError

console = Console()
err_console = Console(stderr=True)

EXIT_USAGE = 2  # bad input, a locked or foreign database, nothing to do

DbOption = Annotated[
    Path,
    typer.Option("--db", help="The fmae DuckDB file (fmae ingest creates it; any command brings its schema "
                 "up to date).", dir_okay=False),
]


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
