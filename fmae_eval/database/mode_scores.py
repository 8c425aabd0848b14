"""The per-mode scores a run store writes with each forecast row, beyond ade_m / fde_m: what the metric
families read of each mode (schemas/047_mode_scores.sql), computed once from the x / y arrays as the rows
are written, again when a re-ingest replaces their scenarios, filled in for an older file's rows by
migration 047, and compared with a fresh computation by `fmae check` (mode_scores_current).

Each score is one `ModeScore`: its column of the task's predictions table and the write-time macro that
computes it (schemas/macros/), with the parameters it is computed at. A task lists the scores its
predictions table stores (`Task.mode_scores`); the one function `score_modes` writes them all.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import duckdb

from fmae_eval.constants import (
    AV2_MAP_LATERAL_THRESHOLDS_M,
    AV2_MAP_LONGITUDINAL_THRESHOLDS_M,
    WOMD_SPEED_SCALE_BOUNDS_MPS,
    WOMD_SPEED_SCALES,
)
from fmae_eval.tasks import Task
from fmae_eval.vocabulary import AV2_COLLISION_THRESHOLD_M, DEFAULT_FOOTPRINT_RADIUS_M, FOOTPRINT_RADII_M, map_horizons

SCORED_MODES = "_fmae_scored_modes"
"""The relation a score's macro reads: the rows being scored (run, scenario_id, track_id, mode, probability,
fde_m, x, y), every mode of their scenarios, staged from the predictions table after their errors."""


@dataclass(frozen=True)
class ModeScore:
    """One per-mode score: `column` of the predictions table, computed by `macro` (a table macro
    of schemas/macros/ called as macro('SCORED_MODES', 'TRUTH_VIEW', $param, ...) with `parameters` in
    order, giving run, scenario_id, track_id, mode and `value` for every row with ground truth), and what
    it says (`description`, for `fmae check`)."""

    column: str
    macro: str
    value: str
    parameters: Callable[[], dict[str, object]]
    description: str


MODE_SCORES: dict[str, ModeScore] = {s.column: s for s in (
    ModeScore("overlaps_agents", "mode_overlaps", "overlaps",
              lambda: {"types": list(FOOTPRINT_RADII_M), "radii_m": list(FOOTPRINT_RADII_M.values()),
                       "default_radius_m": DEFAULT_FOOTPRINT_RADIUS_M},
              "whether the most likely mode overlaps another agent's ground truth (the overlap family's; null on the other modes)"),
    ModeScore("map_matched", "mode_map_matches", "matched",
              lambda: {"horizon_steps": [step for step, _ in map_horizons()],
                       "lateral_m": list(AV2_MAP_LATERAL_THRESHOLDS_M),
                       "longitudinal_m": list(AV2_MAP_LONGITUDINAL_THRESHOLDS_M),
                       "speed_bounds_mps": list(WOMD_SPEED_SCALE_BOUNDS_MPS), "speed_scales": list(WOMD_SPEED_SCALES)},
              "whether the mode matches at each mAP horizon (the map family's)"),
    ModeScore("collides", "actor_collisions", "collides",
              lambda: {"threshold_m": AV2_COLLISION_THRESHOLD_M},
              "whether the track collides in the best joint world (the collisions family's; null at the other worlds)"),
)}
"""The per-mode scores, by column (each task stores those of its `Task.mode_scores`)."""


def task_scores(task: Task) -> tuple[ModeScore, ...]:
    """The scores `task`'s predictions table stores."""
    return tuple(MODE_SCORES[name] for name in task.mode_scores)


def fresh_scores(task: Task, score: ModeScore) -> tuple[str, dict[str, object]]:
    """The select of `score` computed now for every row of SCORED_MODES (run, scenario_id, track_id, mode,
    value; value null for a row without ground truth), and its parameters."""
    parameters = score.parameters()
    arguments = ", ".join(f"${name}" for name in parameters)
    return (f"select s.run, s.scenario_id, s.track_id, s.mode, f.{score.value} as value "
            f"from {SCORED_MODES} s left join {score.macro}('{SCORED_MODES}', '{task.ground_truth}', {arguments}) f "
            "using (run, scenario_id, track_id, mode)"), parameters


def stage_rows(con: duckdb.DuckDBPyConnection, task: Task, where: str = "true",
               params: dict[str, object] | None = None) -> None:
    """SCORED_MODES as a temporary table: the forecast rows of `task` matching `where` (SQL over its
    predictions table, with `params`: whole scenarios, as the scores of one mode, the most likely or the best,
    compare the scenario's modes)."""
    con.execute(f"create or replace temporary table {SCORED_MODES} as "
                f"select run, scenario_id, track_id, mode, probability, fde_m, x, y from {task.predictions_table} "
                f"where {where}", params or {})


def score_modes(con: duckdb.DuckDBPyConnection, task: Task, where: str = "true",
                params: dict[str, object] | None = None, scores: tuple[ModeScore, ...] | None = None) -> None:
    """Writes every per-mode score of `task` (`task_scores`; `scores`: these instead, as a bench times another
    revision's macros) of its forecast rows matching `where` (SQL over its predictions table, with `params`):
    as the run store writes the rows, as a re-ingest replaces their scenarios (after their ade_m / fde_m: a
    row's ground truth decides what is scored) and in migration 047, inside the caller's transaction."""
    scores = task_scores(task) if scores is None else scores
    if not scores:
        return
    stage_rows(con, task, where, params)
    try:
        for score in scores:
            fresh, parameters = fresh_scores(task, score)
            con.execute(f"""
                update {task.predictions_table} p set {score.column} = f.value
                from ({fresh}) f
                where p.run = f.run and p.scenario_id = f.scenario_id and p.track_id = f.track_id and p.mode = f.mode
            """, parameters)
    finally:
        con.execute(f"drop table if exists {SCORED_MODES}")
