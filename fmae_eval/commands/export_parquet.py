"""`fmae export parquet`: every table as hive-partitioned Parquet, for engines that read object storage."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape

from fmae_eval.commands.common import console, user_errors
from fmae_eval.commands.options import DbOption


def export_parquet(
    db: DbOption,
    out: Annotated[Path, typer.Option("--out", help="The folder to write (must not exist, or be an earlier export "
                                      "with --replace).", file_okay=False)],
    replace: Annotated[bool, typer.Option("--replace", help="Replace an earlier export in --out: only the entries "
                                          "its manifest lists are removed, and a folder holding anything else (or "
                                          "the database) is refused.")] = False,
) -> None:
    """Write every table of the database as Parquet files in OUT, hive-partitioned.

    scenarios, object_states, lane_segments and scenario_features are
    partitioned by the scenario's split and city (`object_states/split=val/city=austin/...`),
    predictions by run, the other tables are one file each; `_fmae_export.json` lists every table's
    columns and types. Spark, Trino, polars or DuckDB read the folder as it is (local or copied to
    object storage), and `fmae metrics --db OUT` / `fmae sql --db OUT` run on it read-only. The
    export is one snapshot of the database, written beside OUT and renamed into place when complete.
    """
    from fmae_eval import api

    with user_errors():
        manifest = api.export_parquet(db, out, replace=replace)
    rows = sum(t["rows"] for t in manifest["tables"].values())
    console.print(f"exported {len(manifest['tables'])} tables ({rows} rows) of {escape(str(db))} to "
                  f"{escape(str(out))}", highlight=False)
