"""Motion-forecasting metrics: Python picks the query (queries/metrics.sql for single-agent runs,
queries/multiagent_metrics.sql for multi-agent ones), binds the slice and runs it."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import duckdb
import pyarrow as pa

from fmae_eval.constants import AV2_CITY_NAMES, AV2_MAX_SCORED_MODES
from fmae_eval.errors import FmaeError, first_line
from fmae_eval.sql import load_query
from fmae_eval.tasks import MULTI_AGENT, SINGLE_AGENT, TASKS
from fmae_eval.vocabulary import SLICE_NAMES, metric_names

SLICES: tuple[str, ...] = SLICE_NAMES
"""The --by names (fmae_eval/vocabulary.py SLICES defines each slice)."""
DISPLACEMENT_METRIC_COLUMNS: tuple[str, ...] = metric_names(SINGLE_AGENT, training=True)
"""ADE, FDE and miss rate at K=1 and K=6; training validation computes these too (``train_epochs``)."""
METRIC_COLUMNS: tuple[str, ...] = metric_names(SINGLE_AGENT)
"""The leaderboard metrics, spelled as the ``scenario_metrics`` view and ``queries/metrics.sql`` name them
(fmae_eval/vocabulary.py METRICS defines each metric)."""
MULTI_AGENT_METRIC_COLUMNS: tuple[str, ...] = metric_names(MULTI_AGENT)
"""The Argoverse 2 multi-agent leaderboard metrics, as the ``joint_scenario_metrics`` view and
``queries/multiagent_metrics.sql`` name them; a multi-agent result also has ``actors`` (scored tracks)."""
TASK_METRIC_COLUMNS: dict[str, tuple[str, ...]] = {SINGLE_AGENT: METRIC_COLUMNS, MULTI_AGENT: MULTI_AGENT_METRIC_COLUMNS}
TASK_QUERIES: dict[str, str] = {name: t.metrics_query for name, t in TASKS.items()}
UNGROUPED = "other"  # the city_group of cities in no group (queries/metrics.sql)
# The paper's generalisation split: train on the first group, evaluate on the second.
DEFAULT_CITY_GROUPS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("miami+pittsburgh+austin", ("miami", "pittsburgh", "austin")),
    ("dearborn+palo-alto+washington-dc", ("dearborn", "palo-alto", "washington-dc")),
)


@dataclass(frozen=True)
class RunCoverage:
    """A run's coverage: scenarios predicted, scored (with ground truth) and its modes (joint worlds)."""
    run: str
    predicted: int  # scenarios with forecasts
    scored: int  # of those, scenarios with ground truth
    modes: int = AV2_MAX_SCORED_MODES  # modes (joint worlds) the run has: the K=6 metrics take the best of these


def parse_city_group(value: str) -> tuple[str, tuple[str, ...]]:
    """'seen=miami,pittsburgh,austin' -> ('seen', ('miami', 'pittsburgh', 'austin'))."""
    name, sep, cities = value.partition("=")
    parsed = tuple(c.strip() for c in cities.split(",") if c.strip())
    if not sep or not name.strip() or not parsed:
        raise FmaeError(f"--city-group {value!r}: expected NAME=city,city,...")
    return name.strip(), parsed


def check_city_groups(city_groups: tuple[tuple[str, tuple[str, ...]], ...]) -> None:
    """FmaeError unless the groups partition their cities: each city in one group, each name used once.

    A city in two groups would count its scenarios in both and inflate every count.
    """
    owner: dict[str, str] = {}
    names: set[str] = set()
    for name, cities in city_groups:
        if name == UNGROUPED:
            raise FmaeError(f"--city-group {name!r}: the name {UNGROUPED!r} is kept for the cities in no group; "
                            "choose another")
        if name in names:
            raise FmaeError(f"--city-group: two groups are named {name!r}; give each group its own name")
        names.add(name)
        for city in cities:
            if city in owner:
                where = f"twice in group {name!r}" if owner[city] == name else f"in both {owner[city]!r} and {name!r}"
                raise FmaeError(f"--city-group: city {city!r} is {where}; a city belongs to one group only")
            owner[city] = name


@contextmanager
def _reading() -> Iterator[None]:
    """A DuckDB error while the metrics read the tables (a damaged file of a Parquet export, say) as
    one line; Ctrl-C stays Ctrl-C."""
    try:
        yield
    except duckdb.InterruptException:
        raise
    except duckdb.Error as exc:
        raise FmaeError(f"reading the runs' forecasts failed: {first_line(exc)}; if --db is a Parquet export, "
                        "export it again") from exc


def check_group_cities(con: duckdb.DuckDBPyConnection, city_groups: tuple[tuple[str, tuple[str, ...]], ...]) -> None:
    """FmaeError naming the known cities when a group names a city that is neither one of AV2's nor
    the city of a scenario in the database (a typo, `MIAMI`, would make an empty group in silence)."""
    present = {city for (city,) in con.execute("select distinct city from scenarios where city is not null").fetchall()}
    known = set(AV2_CITY_NAMES) | present
    for name, cities in city_groups:
        unknown = [city for city in cities if city not in known]
        if unknown:
            raise FmaeError(f"--city-group {name}={','.join(cities)}: {unknown[0]!r} is not a city of AV2 or of the "
                            f"database's scenarios; cities: {', '.join(sorted(known))}")


def _check_task(task: str) -> None:
    if task not in TASKS:
        raise FmaeError(f"--task {task!r}: choose one of {', '.join(TASKS)}")


def check_runs(con: duckdb.DuckDBPyConnection, runs: list[str], task: str = SINGLE_AGENT) -> list[RunCoverage]:
    """Coverage of each run; FmaeError naming the known runs when one does not exist, and naming
    the run and its task when a run is of another task than `task`."""
    _check_task(task)
    with _reading():
        known = dict(con.execute("select run, coalesce(task, ?) from runs", [SINGLE_AGENT]).fetchall())
        modes = dict(con.execute("select run, num_modes from runs").fetchall())
    missing = [r for r in runs if r not in known]
    if missing:
        listed = ", ".join(sorted(known)) or "none yet (create one with `fmae predict` or `fmae import submission`)"
        raise FmaeError(f"no run named {', '.join(missing)} in the database; runs: {listed}")
    for run in runs:
        if known[run] != task:
            raise FmaeError(f"run {run} is a {known[run]} run, not {task}; score it with `fmae metrics --task "
                            f"{known[run]}` (Python: task={known[run]!r}), apart from runs of the other task")
    spec = TASKS[task]
    with _reading():
        rows = con.execute(  # scored: the scenarios of the task's per-scenario metrics view (one row each)
            f"select p.run, count(distinct p.scenario_id), "
            f"(select count(*) from {spec.scenario_metrics} m where m.run = p.run) "
            f"from {spec.predictions_table} p where list_contains(?, p.run) group by p.run",
            [runs],
        ).fetchall()
    counts = {r[0]: (r[1], r[2]) for r in rows}
    return [RunCoverage(run, *counts.get(run, (0, 0)), modes[run]) for run in runs]


def compute_metrics(
    con: duckdb.DuckDBPyConnection,
    runs: list[str],
    slice_name: str = "overall",
    city_groups: tuple[tuple[str, tuple[str, ...]], ...] = DEFAULT_CITY_GROUPS,
    task: str = SINGLE_AGENT,
) -> pa.Table:
    """One row per run and slice value: count and the leaderboard metrics (columns
    TASK_METRIC_COLUMNS[task]; a multi-agent result also counts the actors).

    The slice column is named after the slice ('city', 'difficulty', ...); 'overall' has none.
    """
    _check_task(task)
    if slice_name not in SLICES:
        raise FmaeError(f"--split {slice_name!r}: choose one of {', '.join(SLICES)}")
    check_city_groups(city_groups)
    check_group_cities(con, city_groups)
    params = {
        "runs": list(runs),
        "slice": slice_name,
        "group_names": [name for name, _ in city_groups],
        "group_cities": [list(cities) for _, cities in city_groups],
    }
    with _reading():
        table = con.sql(load_query(TASK_QUERIES[task]), params=params).to_arrow_table()
    if slice_name == "overall":
        return table.drop_columns(["slice"])
    return table.rename_columns([slice_name if c == "slice" else c for c in table.column_names])
