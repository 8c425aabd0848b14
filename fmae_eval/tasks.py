"""The forecasting tasks, as data: what a run of each task stores and where.

A task is one frozen `Task`; code reads its fields and never compares task names (the names are
what `runs.task` and `--task` hold). A third task is one more entry in `TASKS`, plus its model head.
"""

from __future__ import annotations

from dataclasses import dataclass

from fmae_eval.errors import FmaeError

SINGLE_AGENT = "single-agent"  # forecasts of the focal track, in predictions
MULTI_AGENT = "multi-agent"  # joint forecasts of every scored track, in joint_predictions


@dataclass(frozen=True)
class Task:
    """One forecasting task.

    name: runs.task and the --task value; predictions_table: where a run's forecast rows live;
    error_fragment: the sql/internal/ fragment that computes those rows' ade_m / fde_m from
    `staged_predictions` against the task's ground truth.
    """

    name: str
    predictions_table: str
    error_fragment: str


TASKS: dict[str, Task] = {
    t.name: t
    for t in (
        Task(SINGLE_AGENT, predictions_table="predictions", error_fragment="prediction_errors"),
        Task(MULTI_AGENT, predictions_table="joint_predictions", error_fragment="joint_prediction_errors"),
    )
}

TASK_TABLES: dict[str, str] = {name: t.predictions_table for name, t in TASKS.items()}
"""Task name -> its predictions table."""


def get_task(name: str) -> Task:
    """The Task of a task name; an FmaeError naming the choices for any other name."""
    if name not in TASKS:
        raise FmaeError(f"unknown task {name!r}; choose one of {', '.join(TASKS)}")
    return TASKS[name]
