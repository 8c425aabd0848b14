"""`fmae check`: verify a database's invariants."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape

from fmae_eval.check import descriptions
from fmae_eval.commands.common import console, err_console, user_errors

EXIT_VIOLATIONS = 1


def _help() -> str:
    listed = "\n".join(f"- `{name}`: {text}" for name, text in descriptions())
    return ("Verify the invariants every fmae writer keeps; one line per violation on stdout.\n\n"
            "Read-only, so it runs beside other readers. Exit codes: 0 consistent; 1 violations found; "
            f"2 the database could not be opened.\n\nChecks:\n\n{listed}")


def check(
    db: Annotated[Path, typer.Option("--db", help="The fmae DuckDB file to check.", dir_okay=False)],
) -> None:
    """Prints each violation of `db`'s invariants; exit 1 if any. (`--help` shows `_help()`, assigned below.)"""
    from fmae_eval import api

    with user_errors(interrupted="nothing was changed (fmae check only reads)"):
        violations, checks = api.check(db)
    for violation in violations:
        console.print(escape(violation.line()), highlight=False, soft_wrap=True)
    if violations:
        err_console.print(f"{len(violations)} violation(s) in {escape(str(db))}", highlight=False)
        raise typer.Exit(EXIT_VIOLATIONS)
    err_console.print(f"ok: {checks} checks passed on {escape(str(db))}", highlight=False)


check.__doc__ = _help()
