"""`sql`: ad-hoc SQL, or a named query of queries/, over an fmae database; what `fmae sql` runs."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import duckdb
import pyarrow as pa

from fmae_eval.database.db import Database
from fmae_eval.errors import FmaeError, first_line
from fmae_eval.sql import load_query, query_parameters

# Statements that write a file wherever the connection may reach (COPY ... TO, EXPORT DATABASE) or
# open another database (ATTACH, which with `write` creates one): refused when `allow_dirs` lets the
# query reach a folder, which is for reading. Without it DuckDB itself refuses them (the
# connection is closed: fmae_eval/database/sandbox.py).
_WRITES_FILES = {duckdb.StatementType.COPY: "COPY", duckdb.StatementType.EXPORT: "EXPORT",
                 duckdb.StatementType.ATTACH: "ATTACH"}


def _refuse_file_writes(con: duckdb.DuckDBPyConnection, text: str) -> None:
    try:
        statements = con.extract_statements(text)
    except duckdb.Error as exc:
        raise FmaeError(f"query failed: {first_line(exc)}") from None
    for statement in statements:
        kind = _WRITES_FILES.get(statement.type)
        if kind is not None:
            raise FmaeError(f"query refused: {kind} statements do not run with --allow-dir, which lets a query read "
                            "the files of a folder, not write them; read them with read_parquet, read_csv, ...")


def sql(db: str | Path | Database, query: str | None = None, *, name: str | None = None,
        params: Mapping[str, object] | None = None, write: bool = False,
        allow_dirs: Sequence[str | Path] = ()) -> pa.Table | None:
    """The result of `query` (or of queries/`name`.sql) over `db`, `$NAME` bound from `params`; None
    for a statement with no result (DDL with ``write=True``).

    Read-only unless `write`. Either way the query reaches nothing but the database: no other
    file is read or written, no URL, no extension installed or loaded (DuckDB's own settings,
    locked: fmae_eval/database/sandbox.py), except that it may read the files under the folders
    `allow_dirs` (COPY, EXPORT and ATTACH are then refused). A named query must get exactly its
    parameters; ad-hoc SQL binds what it is given. Raises FmaeError naming the missing or unknown
    parameters, or DuckDB's first line.
    """
    if (query is None) == (name is None):
        raise FmaeError("give either a QUERY or --query NAME (see queries/)")
    text = load_query(name) if name is not None else query
    assert text is not None
    params = dict(params or {})
    wanted = query_parameters(text) if name is not None else list(params)
    missing = [p for p in wanted if p not in params]
    if missing:
        raise FmaeError(f"query {name} needs --param {' --param '.join(m + '=...' for m in missing)}")
    unknown = [p for p in params if p not in wanted]
    if unknown:
        raise FmaeError(f"query {name or 'QUERY'} has no parameter {', '.join('$' + u for u in unknown)}")
    folders = [Path(d) for d in allow_dirs]
    for folder in folders:
        if not folder.is_dir():
            raise FmaeError(f"--allow-dir {folder}: not a folder; give an existing folder whose files the query reads")
    database = db if isinstance(db, Database) else Database(db)
    with database.connect(read_only=not write, closed=True, folders=folders) as con:
        if folders:
            _refuse_file_writes(con, text)
        try:
            relation = con.sql(text, params=params or None)
            return None if relation is None else relation.to_arrow_table()
        except duckdb.PermissionException as exc:
            hint = "" if folders else " (--allow-dir DIR lets it read the files under DIR)"
            raise FmaeError(f"query refused: {first_line(exc)}; fmae sql reaches only the database{hint}") from exc
        except duckdb.Error as exc:
            raise FmaeError(f"query failed: {first_line(exc)}") from exc


# what `fmae runs` lists: one row per run of the `runs` table, oldest first
_RUNS_LISTING = (
    "select run, task, kind, num_modes, num_scenarios, date_trunc('second', created_at) as created_at, checkpoint_path "
    "from runs "
    "where $task is null or task = $task order by created_at, run"
)


def runs(db: str | Path | Database, *, task: str | None = None) -> pa.Table:
    """The prediction runs of `db` (`fmae runs`), oldest first: run, task, kind (checkpoint, cv,
    submission, ensemble, ...), num_modes, num_scenarios (integers), created_at (to the second) and
    checkpoint_path
    (the checkpoint or imported file; null for a baseline). `task`: only the runs of that task."""
    database = db if isinstance(db, Database) else Database(db)
    with database.reader() as con:
        return con.sql(_RUNS_LISTING, params={"task": task}).to_arrow_table()
