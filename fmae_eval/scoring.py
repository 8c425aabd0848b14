"""The per-row errors of stored forecasts (ade_m / fde_m), kept true to the current ground truth."""

from __future__ import annotations

import duckdb

from fmae_eval import sql
from fmae_eval.tasks import TASKS


def rescore_predictions(con: duckdb.DuckDBPyConnection, scenarios_relation: str) -> None:
    """Recomputes ade_m / fde_m of every stored forecast of the scenarios in `scenarios_relation`
    (a relation with a scenario_id column) against the current ground truth: predictions against
    focal_ground_truth, joint_predictions against scored_ground_truth.

    Ingest calls it inside the transaction that replaces those scenarios' ground truth.
    """
    for task in TASKS.values():
        table, fragment = task.predictions_table, task.error_fragment
        con.execute(f"""
            create or replace temporary table staged_predictions as
            select run, scenario_id, track_id, mode, probability, x, y
            from {table} where scenario_id in (select scenario_id from {scenarios_relation})
        """)
        try:
            con.execute(f"""
                update {table} p set ade_m = e.ade_m, fde_m = e.fde_m
                from ({sql.internal(fragment)}) e
                where p.run = e.run and p.scenario_id = e.scenario_id and p.track_id = e.track_id
                  and p.mode = e.mode
            """)
        finally:
            con.execute("drop table if exists staged_predictions")
