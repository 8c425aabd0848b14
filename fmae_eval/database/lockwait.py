"""Opening the database while another process may hold it for a moment: retry, then give up.

DuckDB lets one process write a file or many read it, never both, and a connection's lock is
taken when it opens. Long jobs (predict, training) therefore open the file only for short
spans and, when it is held, wait for up to ``wait_s`` seconds before the lock error goes up.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager

import duckdb

from fmae_eval.database.db import Database, DatabaseLockedError

LOCK_WAIT_S = 60.0  # default wait for a writer (or the readers) of the database to finish
RETRY_PAUSE_S = 0.2


@contextmanager
def waiting_connection(db: Database, *, read_only: bool, wait_s: float = LOCK_WAIT_S,
                       pause_s: float = RETRY_PAUSE_S, sql_objects: bool = True) -> Iterator[duckdb.DuckDBPyConnection]:
    """`db.reader()` / `db.writer()`, retrying the open for up to `wait_s` seconds while the file is
    locked by another process; then the `DatabaseLockedError` naming the holder. `sql_objects`: as
    `Database.connect`'s."""
    deadline = time.monotonic() + wait_s
    while True:
        try:
            con = db.connect(read_only=read_only, sql_objects=sql_objects)
            break
        except DatabaseLockedError:
            if time.monotonic() >= deadline:
                raise
            time.sleep(pause_s)
    try:
        yield con
    finally:
        con.close()
