"""`fmae check`: verify a database's invariants."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape
from typer.core import TyperCommand

from fmae_eval.commands.common import console, err_console, user_errors

EXIT_VIOLATIONS = 1
SUMMARY = "Verify the invariants every fmae writer keeps; one line per violation on stdout."


def _help() -> str:
    from fmae_eval import api

    listed = "\n".join(f"- `{name}`: {text}" for name, text in api.check_descriptions())
    return (f"{SUMMARY}\n\n"
            "Read-only, so it runs beside other readers. Exit codes: 0 consistent; 1 violations found; "
            f"2 the database could not be opened.\n\nChecks:\n\n{listed}")


class CheckCommand(TyperCommand):
    """`fmae check` as a click command whose `--help` lists the checks, asked of the API only when the
    help is shown (so the checks' module is not imported to start every command); the command list of
    `fmae --help` shows `SUMMARY`, the help's first paragraph."""

    @property
    def help(self) -> str:
        """The full `--help` text: `_help()`."""
        return _help()

    @help.setter
    def help(self, value: str | None) -> None:
        """Typer gives the callback's docstring; the help is `_help()` instead."""

    @property
    def short_help(self) -> str:
        """The line of `fmae --help`'s command list."""
        return SUMMARY

    @short_help.setter
    def short_help(self, value: str | None) -> None:
        """Typer gives None; the line is `SUMMARY`."""


def check(
    db: Annotated[Path, typer.Option("--db", help="The fmae DuckDB file to check.", dir_okay=False)],
) -> None:
    """Prints each violation of `db`'s invariants; exit 1 if any. (`--help` shows `_help()`: see CheckCommand.)"""
    from fmae_eval import api

    with user_errors(interrupted="nothing was changed (fmae check only reads)"):
        violations, checks = api.check(db)
    for violation in violations:
        console.print(escape(violation.line()), highlight=False, soft_wrap=True)
    if violations:
        err_console.print(f"{len(violations)} violation(s) in {escape(str(db))}", highlight=False)
        raise typer.Exit(EXIT_VIOLATIONS)
    err_console.print(f"ok: {checks} checks passed on {escape(str(db))}", highlight=False)
