"""`fmae sql`: run ad-hoc SQL or a named query of queries/ against an fmae database."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import duckdb
import typer
from rich.markup import escape

from fmae_eval.commands.common import console, err_console, fail, user_errors
from fmae_eval.commands.options import ReadDbOption
from fmae_eval.database.db import Database
from fmae_eval.errors import FmaeError, first_line
from fmae_eval.output import OutputFormat, emit
from fmae_eval.sql import load_query, query_parameters


def _parse_params(items: list[str]) -> dict[str, object]:
    """NAME=VALUE pairs; a VALUE written as a JSON array (e.g. '["cv","model"]') binds a list."""
    params: dict[str, object] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise FmaeError(f"--param {item!r}: expected NAME=VALUE")
        if value.lstrip().startswith("["):
            try:
                params[key] = json.loads(value)
            except json.JSONDecodeError as exc:
                raise FmaeError(f"--param {item!r}: a list value must be a JSON array ({exc.msg})") from None
        else:
            params[key] = value
    return params


def sql(
    db: ReadDbOption,
    query: Annotated[Optional[str], typer.Argument(help="SQL to run, e.g. \"select city, count(*) from scenarios group by city\".",
                                                   show_default=False)] = None,
    name: Annotated[Optional[str], typer.Option("--query", help="Run queries/NAME.sql instead of QUERY.")] = None,
    param: Annotated[list[str], typer.Option("--param", help="Bind $NAME in the query: --param NAME=VALUE (repeatable); "
                                             "a JSON array binds a list, e.g. --param 'runs=[\"cv\"]'.")] = [],
    fmt: Annotated[OutputFormat, typer.Option("--format", help="Output format.")] = OutputFormat.table,
    out: Annotated[Optional[Path], typer.Option(help="Write the result to this file instead of the terminal.",
                                                dir_okay=False)] = None,
    write: Annotated[bool, typer.Option("--write", help="Open the database for writing (default: read-only, "
                                        "so it runs beside other readers).")] = False,
) -> None:
    """Run SQL against an fmae database and print or save the result.

    The database is a plain DuckDB file: `duckdb fmae.duckdb` or `duckdb.connect("fmae.duckdb")`
    in Python open it too. Tables: scenarios, object_states, lane_segments, ingest_errors.
    """
    with user_errors(interrupted="the query was stopped; a single statement is undone whole"):
        if (query is None) == (name is None):
            raise FmaeError("give either a QUERY or --query NAME (see queries/)")
        text = load_query(name) if name is not None else query
        params = _parse_params(param)
        wanted = query_parameters(text) if name is not None else [k for k in params]
        missing = [p for p in wanted if p not in params]
        if missing:
            raise FmaeError(f"query {name} needs --param {' --param '.join(m + '=...' for m in missing)}")
        unknown = [p for p in params if p not in wanted]
        if unknown:
            raise FmaeError(f"query {name or 'QUERY'} has no parameter {', '.join('$' + u for u in unknown)}")
        database = Database(db)
        if out is not None:
            database.refuse_as_output(out)
        with database.connect(read_only=not write) as con:
            try:
                relation = con.sql(text, params=params or None)
                if relation is None:  # a statement with no result, e.g. DDL with --write
                    console.print("ok")
                    return
                result = relation.to_arrow_table()
            except duckdb.Error as exc:
                fail(f"query failed: {first_line(exc)}")
        emit(result, fmt, out, console, title=name)
        if out is not None:
            err_console.print(f"wrote {result.num_rows} rows to {escape(str(out))}")
