"""How fmae opens every DuckDB connection: `open_duckdb`, the one place its settings are made.

Every connection has DuckDB's Python replacement scans off (``python_enable_replacements``: a
table name never resolves to a Python variable of the caller, say a list named ``runs``) and no
extension is installed or loaded behind a query's back (``autoinstall_known_extensions``,
``autoload_known_extensions``).

A *closed* connection is the one that runs SQL fmae did not write or reads files it did not
write: a read-only open of a database, a Parquet export folder, `fmae sql` (``--write``
included), a `--where` predicate, the parts `fmae merge` attaches. External access is off
(``enable_external_access``: no file, URL or extension is read or written, no ATTACH, COPY or
INSTALL) except the `folders` and `files` named (``allowed_directories`` / ``allowed_paths``),
and the configuration is locked (``lock_configuration``), so no statement can turn any of it
back on. All of it is set before the caller runs anything on the connection.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import duckdb

from fmae_eval.errors import FmaeError

ALWAYS: dict[str, bool] = {
    "python_enable_replacements": False,
    "autoinstall_known_extensions": False,
    "autoload_known_extensions": False,
}
"""The settings of every fmae connection."""


def _folder_prefix(folder: Path) -> str:
    """`folder` as an allowed_directories entry: absolute, with a trailing separator (``/a/b`` alone would
    also allow ``/a/bc``)."""
    return str(Path(folder).resolve()).rstrip(os.sep) + os.sep


def open_duckdb(path: str, *, read_only: bool, closed: bool, folders: Sequence[Path] = (),
                files: Sequence[Path] = ()) -> duckdb.DuckDBPyConnection:
    """A DuckDB connection on `path` (a database file or ``:memory:``) with fmae's settings.

    `closed`: external access off but for `folders` (and everything under them) and `files`,
    the configuration locked. Raises duckdb.Error as `duckdb.connect` does.
    """
    if not closed:
        return duckdb.connect(path, read_only=read_only, config=dict(ALWAYS))
    if not folders and not files:  # all of it at the open, before DuckDB reads anything
        return duckdb.connect(path, read_only=read_only,
                              config={**ALWAYS, "enable_external_access": False, "lock_configuration": True})
    # DuckDB takes the allowed folders and files only on an open database and before external
    # access is turned off: these four statements are the first the connection runs
    con = duckdb.connect(path, read_only=read_only, config=dict(ALWAYS))
    try:
        con.execute("set allowed_directories = ?", [[_folder_prefix(f) for f in folders]])
        con.execute("set allowed_paths = ?", [[str(Path(f).resolve()) for f in files]])
        con.execute("set enable_external_access = false")
        con.execute("set lock_configuration = true")
    except BaseException:
        con.close()
        raise
    return con


def execute_one(con: duckdb.DuckDBPyConnection, text: str, what: str) -> duckdb.DuckDBPyConnection:
    """`con.execute(text)` for SQL fmae composes from what it read (`what`, named in the error): refused
    unless `text` is exactly one statement, so a value that ends a statement and starts another never runs."""
    if len(con.extract_statements(text)) != 1:
        raise FmaeError(f"{what}: refused, its SQL is not one statement; nothing was run")
    return con.execute(text)
