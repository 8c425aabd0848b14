"""`transaction` and `registered`: the two context managers every writer uses."""

from __future__ import annotations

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
