"""A database as a whole: `check` its invariants, `merge` part databases into it, `export_parquet`
every table of it; what `fmae check`, `fmae merge` and `fmae export parquet` run."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import duckdb

from fmae_eval.database.db import Database
from fmae_eval.errors import FmaeError

if TYPE_CHECKING:
    from fmae_eval.check import Violation
    from fmae_eval.database.merge import PartResult


def _database(db: str | Path | Database) -> Database:
    return db if isinstance(db, Database) else Database(db)


def check(db: str | Path | Database) -> tuple[list["Violation"], int]:
    """`fmae check`: the violations of `db`'s invariants (empty when consistent) and how many checks ran.

    Read-only; raises FmaeError when the database cannot be opened."""
    from fmae_eval.check import check_database

    with _database(db).require().reader() as con:
        return check_database(con)


def check_descriptions() -> list[tuple[str, str]]:
    """(name, what it checks) of every invariant `check` verifies, in the order it runs them."""
    from fmae_eval.check import descriptions

    return descriptions()


def merge(parts: Sequence[str | Path], db: str | Path | Database) -> list["PartResult"]:
    """`fmae merge`: the part databases `parts` into `db` (created if new), one transaction per part;
    one result per part (merged, skipped as merged before, or refused with the reason)."""
    from fmae_eval.check import implausible
    from fmae_eval.database.merge import merge as merge_parts

    def vet(part: Path) -> str | None:
        # what the run store and the ingest writer refuse must not arrive by a merge either; a part
        # this cannot read (another schema version, a view over a file) the merge refuses itself
        try:
            with Database(part).reader() as con:
                found = implausible(con)
        except (FmaeError, duckdb.Error):
            return None
        if not found:
            return None
        return (f"it holds values fmae does not store ({found[0].check}: {found[0].detail}; `fmae check --db "
                f"{part}` lists them all)")

    return merge_parts([Path(p) for p in parts], _database(db), vet)


def export_parquet(db: str | Path | Database, out: str | Path, *, replace: bool = False) -> dict[str, Any]:
    """`fmae export parquet`: every table of `db` as hive-partitioned Parquet in the folder `out`,
    written beside it and renamed into place when complete; returns the export's manifest.

    An existing `out` is replaced only with `replace`, and only when it holds nothing but an earlier
    export (what its manifest lists) and not the database: only those entries are removed."""
    from fmae_eval.exports.parquet import write_export

    database = _database(db).require()
    out = Path(out)
    database.refuse_as_output(out)
    # the export's COPY writes beside `out` (then renamed into place): the one folder it may write
    with database.reader(folders=[out.resolve().parent]) as con:
        versions = sorted(r[0] for r in con.execute("select version from schema_version").fetchall())
        return write_export(con, out, versions, replace, protected=(database.path, database.wal_path))
