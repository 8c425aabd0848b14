"""Reading a folder written by `fmae export parquet` (fmae_eval/exports/parquet.py, which describes
its layout): `open_export` gives a read-only DuckDB connection on which every table is a view over
its Parquet files, with the columns and types of the database, and the SQL constants and views
(`scenario_metrics`, ...) defined as on a read-only open of the database, so `fmae metrics`,
`fmae sql` and `fmae check` run on an export as on the file.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import duckdb

from fmae_eval.database.schema import define_sql_objects
from fmae_eval.errors import FmaeError, first_line

MANIFEST = "_fmae_export.json"
FORMAT = 1


def is_export(path: Path) -> bool:
    """Whether `path` is a folder holding an fmae export manifest."""
    return Path(path).is_dir() and (Path(path) / MANIFEST).is_file()


def quote_name(name: str) -> str:
    """`name` as a double-quoted SQL identifier."""
    return '"' + name.replace('"', '""') + '"'


def sql_literal(text: str) -> str:
    """`text` as a single-quoted SQL string literal."""
    return "'" + text.replace("'", "''") + "'"


def read_manifest(folder: Path) -> dict[str, Any]:
    """The export's manifest; raises FmaeError if unreadable or of another format."""
    try:
        manifest = json.loads((Path(folder) / MANIFEST).read_text())
    except (OSError, ValueError) as exc:
        raise FmaeError(f"{folder}: not a readable fmae Parquet export ({exc}); export it again") from None
    if manifest.get("format") != FORMAT:
        raise FmaeError(f"{folder}: an export of format {manifest.get('format')}, this fmae reads {FORMAT}; "
                        "export it again with this fmae")
    return manifest


def _view_sql(folder: Path, table: str, spec: dict[str, Any]) -> str:
    columns: list[tuple[str, str]] = [tuple(c) for c in spec["columns"]]
    partition_by = spec["partition_by"]
    if spec["rows"] == 0:
        typed = ", ".join(f"null::{kind} as {quote_name(name)}" for name, kind in columns)
        return f"select {typed} where false"
    picked = ", ".join(f"{quote_name(name)}::{kind} as {quote_name(name)}" if name in partition_by else quote_name(name)
                       for name, kind in columns)
    files = sql_literal(str(folder / table / ("**/*.parquet" if partition_by else "*.parquet")))
    options = ""
    if partition_by:
        hive_types = ", ".join(f"{sql_literal(c)}: varchar" for c in partition_by)
        options = f", hive_partitioning = true, hive_types = {{{hive_types}}}"
    return f"select {picked} from read_parquet({files}{options})"


def open_export(folder: Path, external_access: bool = True) -> duckdb.DuckDBPyConnection:
    """A read-only connection on the export in `folder`: its tables as views, the SQL constants and
    views defined. With ``external_access=False`` SQL can read nothing but the export's folder."""
    folder = Path(folder).resolve()
    manifest = read_manifest(folder)
    con = duckdb.connect(":memory:")
    try:
        for table, spec in manifest["tables"].items():
            con.execute(f"create view {quote_name(table)} as {_view_sql(folder, table, spec)}")
        define_sql_objects(con, temporary=True)
        con.execute(f"set allowed_directories = [{sql_literal(str(folder) + os.sep)}]")
        if not external_access:
            con.execute("set enable_external_access = false")
        con.execute("set lock_configuration = true")
    except duckdb.Error as exc:
        con.close()
        raise FmaeError(f"{folder}: cannot read the export: {first_line(exc)}; export it again") from None
    except BaseException:
        con.close()
        raise
    return con
