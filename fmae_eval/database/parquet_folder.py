"""Reading a folder written by `fmae export parquet` (fmae_eval/exports/parquet.py, which describes
its layout): `open_export` gives a read-only DuckDB connection on which every table is a view over
its Parquet files, with the columns and types of the database, and the SQL constants and views
(`scenario_metrics`, ...) defined as on a read-only open of the database, so `fmae metrics`,
`fmae sql` and `fmae check` run on an export as on the file.
"""

from __future__ import annotations

import functools
import json
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import duckdb

from fmae_eval.database.sandbox import execute_one, open_duckdb
from fmae_eval.database.schema import apply_schema, define_sql_objects
from fmae_eval.errors import FmaeError, first_line
from fmae_eval.files import read_regular

MANIFEST = "_fmae_export.json"
FORMAT = 1
MANIFEST_MAX_BYTES = 16 * 1024 * 1024  # a manifest is a few kB per table


def is_export(path: Path) -> bool:
    """Whether `path` is a folder holding an fmae export manifest."""
    return Path(path).is_dir() and os.path.lexists(Path(path) / MANIFEST)  # read_manifest judges what it is


def quote_name(name: str) -> str:
    """`name` as a double-quoted SQL identifier."""
    return '"' + name.replace('"', '""') + '"'


def sql_literal(text: str) -> str:
    """`text` as a single-quoted SQL string literal."""
    return "'" + text.replace("'", "''") + "'"


def read_manifest(folder: Path) -> dict[str, Any]:
    """The export's manifest; raises FmaeError if unreadable or of another format."""
    path = Path(folder) / MANIFEST
    try:
        if path.is_symlink():  # an export holds no links (see _check_regular)
            raise FmaeError(f"{path}: is a link; an export holds only folders and regular files: export it again "
                            "with `fmae export parquet`")
        manifest = json.loads(read_regular(path, MANIFEST_MAX_BYTES, "an export manifest"))
    except (OSError, ValueError) as exc:
        raise FmaeError(f"{folder}: not a readable fmae Parquet export ({exc}); export it again") from None
    if not isinstance(manifest, dict):
        raise FmaeError(f"{folder / MANIFEST}: not an fmae export manifest (a JSON object); export it again")
    if manifest.get("format") != FORMAT:
        raise FmaeError(f"{folder}: an export of format {manifest.get('format')}, this fmae reads {FORMAT}; "
                        "export it again with this fmae")
    versions = manifest.get("schema_versions", [])
    if not isinstance(versions, list) or not all(isinstance(v, int) and not isinstance(v, bool) for v in versions):
        raise FmaeError(f"{folder / MANIFEST}: its schema_versions are not a list of numbers; export it again")
    return manifest


_IDENTIFIER = re.compile(r"[A-Za-z_][A-Za-z0-9_]{0,62}")
"""A table or column name a manifest may give (every fmae table and column is one)."""
SCALAR_TYPES: frozenset[str] = frozenset({
    "BOOLEAN", "TINYINT", "SMALLINT", "INTEGER", "BIGINT", "HUGEINT", "UTINYINT", "USMALLINT", "UINTEGER",
    "UBIGINT", "FLOAT", "DOUBLE", "VARCHAR", "BLOB", "JSON", "UUID", "DATE", "TIME", "TIMESTAMP",
    "TIMESTAMP WITH TIME ZONE", "INTERVAL",
})
"""The DuckDB type names a manifest's column may have; besides them: T[], T[N] and MAP(K, V) of allowed types."""
_ARRAY = re.compile(r"(.+)\[([0-9]{0,6})\]")
_MAP = re.compile(r"MAP\((.+)\)")
_DECIMAL = re.compile(r"DECIMAL\(([0-9]{1,2}), ?([0-9]{1,2})\)")


def column_type(text: object) -> str | None:
    """The allowed DuckDB type `text` names, rebuilt from its parts (so nothing else of `text` reaches
    SQL), or None when it is not one of SCALAR_TYPES, T[], T[N], MAP(K, V) or DECIMAL(P, S)."""
    if not isinstance(text, str) or len(text) > 200:
        return None
    text = text.strip()
    array = _ARRAY.fullmatch(text)
    if array is not None:
        inner = column_type(array.group(1))
        return None if inner is None else f"{inner}[{int(array.group(2)) if array.group(2) else ''}]"
    decimal = _DECIMAL.fullmatch(text)
    if decimal is not None:
        return f"DECIMAL({int(decimal.group(1))}, {int(decimal.group(2))})"
    mapped = _MAP.fullmatch(text)
    if mapped is not None:
        body, depth = mapped.group(1), 0
        for at, char in enumerate(body):
            depth += {"(": 1, "[": 1, ")": -1, "]": -1}.get(char, 0)
            if char == "," and depth == 0:
                key, value = column_type(body[:at]), column_type(body[at + 1:])
                return None if key is None or value is None else f"MAP({key}, {value})"
        return None
    return text if text in SCALAR_TYPES else None


@functools.lru_cache(maxsize=1)
def known_tables() -> dict[str, dict[str, str]]:
    """Every table of this fmae's schema: its columns and their DuckDB types (an empty database made
    in memory, once per process)."""
    con = open_duckdb(":memory:", read_only=False, closed=True)
    try:
        apply_schema(con)
        rows = con.execute("select table_name, column_name, data_type from information_schema.columns c "
                           "join information_schema.tables t using (table_catalog, table_schema, table_name) "
                           "where table_schema = 'main' and table_type = 'BASE TABLE' "
                           "order by table_name, ordinal_position").fetchall()
    finally:
        con.close()
    tables: dict[str, dict[str, str]] = {}
    for table, column, kind in rows:
        tables.setdefault(table, {})[column] = kind
    return tables


@dataclass(frozen=True)
class ExportTable:
    """One table of a manifest, validated: names known to fmae's schema, types rebuilt from the allowed ones."""
    name: str
    columns: tuple[tuple[str, str], ...]  # (name, type)
    rows: int
    partition_by: tuple[str, ...]


def _name(value: object) -> str | None:
    return value if isinstance(value, str) and _IDENTIFIER.fullmatch(value) else None


def _shown(value: object) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def export_tables(folder: Path, manifest: dict[str, Any]) -> list[ExportTable]:
    """The manifest's tables, each checked against this fmae's schema; FmaeError naming the manifest,
    the table and what is wrong, and saying to export again. Nothing from the manifest reaches SQL
    unless it is a known table or column name or an allowed type."""
    where = Path(folder) / MANIFEST
    known = known_tables()
    tables = manifest.get("tables")
    if not isinstance(tables, dict):
        raise FmaeError(f"{where}: has no table list; export it again with `fmae export parquet`")
    checked = []
    for table, spec in tables.items():
        if _name(table) is None or table not in known:
            raise FmaeError(f"{where}: names a table {_shown(table)} that is not an fmae table; export it again "
                            "with `fmae export parquet`")
        if not isinstance(spec, dict) or not isinstance(spec.get("columns"), list) \
                or not isinstance(spec.get("partition_by", []), list):
            raise FmaeError(f"{where}: table {table} has no column list; export it again with `fmae export parquet`")
        rows = spec.get("rows")
        if not isinstance(rows, int) or isinstance(rows, bool) or rows < 0:
            raise FmaeError(f"{where}: table {table} has no row count; export it again with `fmae export parquet`")
        columns = []
        for column in spec["columns"]:
            name, kind = (column[0], column[1]) if isinstance(column, list) and len(column) == 2 else (None, None)
            if _name(name) is None or name not in known[table]:
                raise FmaeError(f"{where}: table {table} has a column {_shown(name)} that fmae's {table} has not; "
                                "export it again with `fmae export parquet`")
            allowed = column_type(kind)
            if allowed is None:
                raise FmaeError(f"{where}: column {table}.{name} has the type {_shown(kind)}, not a type fmae "
                                "writes; export it again with `fmae export parquet`")
            columns.append((name, allowed))
        partition_by = spec.get("partition_by", [])
        # a partition column is a column of the table, or of scenarios (split, city) added to it
        allowed_partitions = set(known[table]) | set(known.get("scenarios", {}))
        for name in partition_by:
            if _name(name) is None or name not in allowed_partitions:
                raise FmaeError(f"{where}: table {table} is partitioned by {_shown(name)}, not an fmae column; "
                                "export it again with `fmae export parquet`")
        checked.append(ExportTable(table, tuple(columns), rows, tuple(partition_by)))
    missing = sorted(set(known) - {t.name for t in checked})
    if missing:
        raise FmaeError(f"{where}: lists no table {', '.join(missing)}; the export is incomplete or made by an "
                        "older fmae: export it again with `fmae export parquet`")
    return checked


def _files(folder: Path, table: ExportTable) -> str:
    return str(folder / table.name / ("**/*.parquet" if table.partition_by else "*.parquet"))


def _view_sql(folder: Path, table: ExportTable) -> str:
    if table.rows == 0:
        typed = ", ".join(f"null::{kind} as {quote_name(name)}" for name, kind in table.columns)
        return f"select {typed} where false"
    picked = ", ".join(f"{quote_name(name)}::{kind} as {quote_name(name)}" if name in table.partition_by
                       else quote_name(name) for name, kind in table.columns)
    options = ""
    if table.partition_by:
        hive_types = ", ".join(f"{sql_literal(c)}: varchar" for c in table.partition_by)
        options = f", hive_partitioning = true, hive_types = {{{hive_types}}}"
    return f"select {picked} from read_parquet({sql_literal(_files(folder, table))}{options})"


def _check_files(con: duckdb.DuckDBPyConnection, folder: Path, table: ExportTable) -> None:
    """Every Parquet file of `table` has a readable footer and together they hold the manifest's rows
    (a truncated, missing or extra file is found here, not halfway through a query)."""
    if table.rows == 0:
        return
    where = folder / table.name
    try:
        files, rows = con.execute("select count(*), coalesce(sum(num_rows), 0) from parquet_file_metadata(?)",
                                  [_files(folder, table)]).fetchall()[0]
    except duckdb.Error as exc:
        raise FmaeError(f"{where}: a Parquet file of the export is unreadable ({first_line(exc)}); the export is "
                        "damaged or incomplete: export it again with `fmae export parquet`") from None
    if rows != table.rows:
        raise FmaeError(f"{where}: its {files} Parquet files hold {rows} rows, the manifest says {table.rows}; the "
                        "export is damaged or incomplete: export it again with `fmae export parquet`")


def _check_regular(folder: Path) -> None:
    """Every entry of the export is a folder or a regular file, none a link: a link could point the
    views at a file outside the folder, and a FIFO or device would hang or flood the reads."""
    for root, dirs, names in os.walk(folder):
        for name in [*dirs, *names]:
            path = Path(root) / name
            if path.is_symlink() or not (path.is_dir() or path.is_file()):
                what = "a link" if path.is_symlink() else "not a regular file"
                raise FmaeError(f"{path}: is {what}; an export holds only folders and regular files: export it "
                                "again with `fmae export parquet`")


def open_export(folder: Path, folders: Sequence[Path] = (), files: Sequence[Path] = ()) -> duckdb.DuckDBPyConnection:
    """A read-only connection on the export in `folder`: its tables as views, the SQL constants and
    views defined. The connection is closed (sandbox.py) before anything runs on it: its SQL reads
    nothing but the export's folder, `folders` and `files`."""
    folder = Path(folder).resolve()
    tables = export_tables(folder, read_manifest(folder))
    _check_regular(folder)
    con = open_duckdb(":memory:", read_only=False, closed=True, folders=[folder, *folders], files=files)
    try:
        for table in tables:
            _check_files(con, folder, table)
            execute_one(con, f"create view {quote_name(table.name)} as {_view_sql(folder, table)}",
                        f"{folder / MANIFEST}: table {table.name}")
        define_sql_objects(con, temporary=True)
    except duckdb.Error as exc:
        con.close()
        raise FmaeError(f"{folder}: cannot read the export: {first_line(exc)}; export it again") from None
    except BaseException:
        con.close()
        raise
    return con
