"""`sql`: ad-hoc SQL, or a named query of queries/, over an fmae database; what `fmae sql` runs."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import duckdb
import pyarrow as pa

from fmae_eval.database.db import Database
from fmae_eval.errors import FmaeError, first_line
from fmae_eval.sql import load_query, query_parameters


def sql(db: str | Path | Database, query: str | None = None, *, name: str | None = None,
        params: Mapping[str, object] | None = None, write: bool = False) -> pa.Table | None:
    """The result of `query` (or of queries/`name`.sql) over `db`, `$NAME` bound from `params`; None
    for a statement with no result (DDL with ``write=True``).

    Read-only unless `write`. A named query must get exactly its parameters; ad-hoc SQL binds what
    it is given. Raises FmaeError naming the missing or unknown parameters, or DuckDB's first line.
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
    database = db if isinstance(db, Database) else Database(db)
    with database.connect(read_only=not write) as con:
        try:
            relation = con.sql(text, params=params or None)
            return None if relation is None else relation.to_arrow_table()
        except duckdb.Error as exc:
            raise FmaeError(f"query failed: {first_line(exc)}") from exc
