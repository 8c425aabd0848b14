"""What went wrong, recorded: `IngestFailure` rows of the ingest_errors table (every input path
and every run store records its rejections there), and the database write failures that stop a run."""

from __future__ import annotations

import contextlib
import datetime as dt
from collections.abc import Sequence
from dataclasses import dataclass

import duckdb
import pyarrow as pa

from fmae_eval.errors import FmaeError


@dataclass(frozen=True)
class IngestFailure:
    """One rejected input, a row of ingest_errors: the source, the scenario if known, the stage and the error."""
    source_uri: str
    scenario_id: str | None
    stage: str
    error: str


def one_line(exc: BaseException) -> str:
    """An exception as one line: its type and the first line of its message."""
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__


class DatabaseWriteFailed(FmaeError):
    """Writing failed because of the database or its storage, not because of the data written.

    `committed`: scenarios of the batch that were committed before it failed (one at a time).
    """

    def __init__(self, message: str, committed: int = 0) -> None:
        super().__init__(message)
        self.committed = committed


# what DuckDB says when the storage, not the data, is at fault (DuckDB raises some of these as
# TransactionException, e.g. "Failed to commit: Could not write file ...: No space left on device")
_STORAGE_FAILURE_TEXTS = (
    "no space left",
    "disk full",
    "could not write",
    "could not read",
    "failed to commit",
    "database has been invalidated",
    "i/o error",
    "input/output error",
)


def is_storage_failure(exc: BaseException) -> bool:
    """Whether a DuckDB error is about the database or its disk rather than about the rows written."""
    if isinstance(exc, (duckdb.IOException, duckdb.FatalException)):
        return True
    text = str(exc).lower()
    return isinstance(exc, duckdb.Error) and any(t in text for t in _STORAGE_FAILURE_TEXTS)


def storage_failure(exc: BaseException, doing: str, committed: int = 0) -> DatabaseWriteFailed:
    """A DatabaseWriteFailed for a storage error while `doing`, after `committed` scenarios were committed."""
    return DatabaseWriteFailed(f"{doing} failed: {one_line(exc)}", committed)


_ERRORS_VIEW = "_fmae_ingest_errors"
_ERROR_COLUMNS = ("source_uri", "scenario_id", "stage", "error")


def _text_column(values: list) -> pa.Array:
    try:
        return pa.array(values, pa.string())
    except (UnicodeEncodeError, pa.ArrowException):  # a file name that is not UTF-8, shown escaped
        return pa.array(
            [v if v is None else v.encode("utf-8", "backslashreplace").decode("utf-8") for v in values], pa.string()
        )


def record_failures(con: duckdb.DuckDBPyConnection, failures: Sequence[IngestFailure]) -> None:
    """Appends `failures` to ingest_errors in one insert (one statement, so whole or not at all).

    Raises DatabaseWriteFailed when the database cannot be written.
    """
    if not failures:
        return
    now = dt.datetime.now()
    rows = pa.table(
        {c: _text_column([getattr(f, c) for f in failures]) for c in _ERROR_COLUMNS}
        | {"at": pa.array([now] * len(failures), pa.timestamp("us"))}
    )
    con.register(_ERRORS_VIEW, rows)
    try:
        con.execute(
            f'insert into ingest_errors (source_uri, scenario_id, stage, error, "at") '
            f'select source_uri, scenario_id, stage, error, "at" from {_ERRORS_VIEW}'
        )
    except duckdb.Error as exc:
        if is_storage_failure(exc):
            raise storage_failure(exc, f"recording {len(failures)} ingest errors") from exc
        raise
    finally:
        with contextlib.suppress(duckdb.Error):
            con.unregister(_ERRORS_VIEW)
