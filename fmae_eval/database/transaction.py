"""`transaction` and `registered`: the two context managers every writer uses; `scoped_settings`: DuckDB settings
for the length of a block (a bulk writer's)."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from contextlib import contextmanager

import duckdb
import pyarrow as pa


@contextmanager
def transaction(con: duckdb.DuckDBPyConnection) -> Iterator[duckdb.DuckDBPyConnection]:
    """begin ... commit, or rollback on any exception (which is re-raised unchanged).

    When the rollback itself fails (the transaction was already aborted, e.g. by a full
    disk), the original error is what propagates, never "cannot rollback".
    """
    con.execute("begin transaction")
    try:
        yield con
        con.execute("commit")
    except BaseException:
        try:
            con.execute("rollback")
        except duckdb.Error:
            pass
        raise


@contextmanager
def registered(con: duckdb.DuckDBPyConnection, **tables: pa.Table) -> Iterator[duckdb.DuckDBPyConnection]:
    """Arrow tables visible to SQL under the given names for the length of the block."""
    names = []
    try:
        for name, table in tables.items():
            con.register(name, table)
            names.append(name)
        yield con
    finally:
        for name in names:
            try:
                con.unregister(name)
            except duckdb.Error:
                pass


@contextmanager
def scoped_settings(con: duckdb.DuckDBPyConnection, values: dict[str, str]) -> Iterator[duckdb.DuckDBPyConnection]:
    """DuckDB's settings `values` (name: value) for the length of the block, then each restored to what it
    was (the connection may go on to other work). On the way out of a failure a restore that fails too (a
    database DuckDB invalidated refuses even this) is passed over: the failure is what the user must see."""
    previous = {name: con.execute("select current_setting(?)", [name]).fetchall()[0][0] for name in values}

    def restore() -> None:
        for name, value in previous.items():
            con.execute(f"set {name} = {_literal(value)}")

    for name, value in values.items():
        con.execute(f"set {name} = {_literal(value)}")
    try:
        yield con
    except BaseException:
        with contextlib.suppress(Exception):
            restore()
        raise
    restore()


def _literal(value: object) -> str:
    """A SQL string literal of `value` (the names are fmae's; values such as --memory-limit are the user's)."""
    return "'" + str(value).replace("'", "''") + "'"
