"""The per-row errors of stored forecasts (ade_m / fde_m), kept true to the current ground truth."""

from __future__ import annotations

import duckdb

from fmae_eval.database.schema import rescore_rows
from fmae_eval.tasks import TASKS


def rescore_predictions(con: duckdb.DuckDBPyConnection, scenarios_relation: str) -> None:
    """Recomputes ade_m / fde_m of every stored forecast of the scenarios in `scenarios_relation`
    (a relation with a scenario_id column) against the current ground truth: each task's
    predictions table against its view of the ground truth (predictions against focal_ground_truth,
    joint_predictions against scored_ground_truth), by `rescore_rows`.

    Ingest calls it inside the transaction that replaces those scenarios' ground truth.
    """
    for task in TASKS.values():
        rescore_rows(con, task, scenarios_relation)
