"""The report's sections: one per task of the runs reported (the runs table's `runs.task`), each with
its own runs, roles, metrics, distributions, training, worst table, gallery and drill-down scenes, and
the page's colours, toggles and run numbers shared by all of them.

What differs between the sections is read from each task's `Task` (fmae_eval/tasks.py): its views,
metrics (`fmae_eval.vocabulary.task_metrics`), rank metric, forecast word and whether its forecasts are
joint. The sections follow `TASKS`' order. The first keeps the element ids a page of one task has
(`#worst-table`, `#slice-city`, ...); each later one's start with its task's name (`multi-agent-`),
and so do the keys of its drill-down scenes (a scenario may be in both sections).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import duckdb

from fmae_eval.metrics import check_runs
from fmae_eval.report.collect import ReportConfig
from fmae_eval.tasks import SINGLE_AGENT, TASKS, Task


@dataclass(frozen=True)
class Section:
    """One task's part of the report: the task, the report's config narrowed to its runs (its own roles,
    its rank metric, the page's runs kept in `page_runs`) and the prefix of its element ids and scene keys."""
    task: Task
    config: ReportConfig
    prefix: str

    @property
    def titled(self) -> bool:
        """Whether the section has a heading of its own (a page of several tasks)."""
        return self.config.runs != self.config.indexed


def run_tasks(con: duckdb.DuckDBPyConnection, runs: tuple[str, ...]) -> dict[str, Task]:
    """run -> its task, as the runs table records it (NULL: single-agent); FmaeError naming the known runs
    for an unknown one, and saying what works instead for a task whose forecasts cannot be drawn."""
    found = dict(con.execute("select run, coalesce(task, ?) from runs where list_contains(?, run)",
                             [SINGLE_AGENT, list(runs)]).fetchall())
    if len(found) < len(set(runs)):
        check_runs(con, list(runs))  # raises, naming the runs the database has
    return {run: TASKS[found[run]].drawable() for run in runs}


def report_sections(con: duckdb.DuckDBPyConnection, config: ReportConfig) -> list[Section]:
    """`config`'s runs by task, in TASKS order, each with the config of its section: its runs in `--run`
    order, `--baseline` / `--focus` where they name one of them (else the defaults within the task), the
    task's rank metric, and (the first section alone) the `--train-run` training runs."""
    tasks = run_tasks(con, config.runs)
    sections = []
    for task in TASKS.values():
        runs = tuple(run for run in config.runs if tasks[run] is task)
        if not runs:
            continue
        first = not sections
        narrowed = dataclasses.replace(
            config, runs=runs, ranked_by=task.rank_metric, page_runs=config.runs,
            baseline=config.baseline if config.baseline in runs else None,
            focus=config.focus if config.focus in runs else None,
            train_runs=config.train_runs if first else ())
        sections.append(Section(task, narrowed, "" if first else f"{task.name}-"))
    return sections
