"""Database files as an older fmae made them, rewritten from a file of this one with the older
schema's own migrations: what the tests of migrations open."""

from __future__ import annotations

from pathlib import Path

import duckdb

from fmae_eval import sql

GROUND_TRUTH_MIGRATION = 40  # schemas/040_ground_truth.sql: one table replaces the two below
OLD_GROUND_TRUTH = {22: "focal_ground_truth", 26: "scored_ground_truth"}  # their migrations


def before_one_ground_truth_table(db: Path) -> None:
    """Rewrites `db` as an fmae before migration 040 left it: the tables focal_ground_truth and
    scored_ground_truth (made by their own migrations' DDL) holding the rows of today's views of
    those names, no ground_truth table, no view or macro of this fmae, 040 not recorded."""
    texts = {m.version: m.text for m in sql.migrations()}
    con = duckdb.connect(str(db))
    try:
        assert con.execute("select count(*) from schema_version where version = ?",
                           [GROUND_TRUTH_MIGRATION]).fetchall() == [(1,)]
        for table in OLD_GROUND_TRUTH.values():
            con.execute(f"create temporary table old_{table} as select * from {table}")
        for (view,) in con.execute("select view_name from duckdb_views() where not internal and not temporary"
                                   ).fetchall():
            con.execute(f"drop view {view}")
        con.execute("drop macro table if exists metric_rows")
        con.execute("drop table ground_truth")
        for version, table in OLD_GROUND_TRUTH.items():
            con.execute(texts[version])
            con.execute(f"insert into {table} select * from old_{table}")
        con.execute("delete from schema_version where version = ?", [GROUND_TRUTH_MIGRATION])
    finally:
        con.close()
