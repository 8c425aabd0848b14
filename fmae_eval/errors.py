"""Errors the CLI turns into one-line messages (exit code 2 unless the error class says otherwise)."""

from __future__ import annotations


class FmaeError(Exception):
    """A problem the user can act on: the message names the file and what to do."""

    exit_code: int = 2  # the CLI's exit code for it: bad input, a locked or foreign database


def first_line(exc: BaseException) -> str:
    """The first non-empty line of an exception's message (DuckDB's carry context below it)."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__
