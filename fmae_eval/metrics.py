"""Motion-forecasting metrics: Python picks the query (queries/metrics.sql for single-agent runs,
queries/multiagent_metrics.sql for multi-agent ones), binds the slice and runs it."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass

import duckdb
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from fmae_eval.constants import AV2_CITY_NAMES, AV2_MAX_SCORED_MODES, AV2_MISS_THRESHOLD_M
from fmae_eval.database.selection import ScenarioSelection, selected_ids
from fmae_eval.errors import FmaeError, first_line
from fmae_eval.intervals import DEFAULT_BOOTSTRAP, Bootstrap, BootstrapRows, Ratio, has_interval, ratio
from fmae_eval.sql import load_query, metric_scenarios
from fmae_eval.sql.families import family_metrics_query, family_parameters, family_scenarios
from fmae_eval.sql.generated import per_actor_rows
from fmae_eval.tasks import MULTI_AGENT, SINGLE_AGENT, TASKS, Task, get_task
from fmae_eval.vocabulary import (
    CALIBRATION_BINS,
    SLICE_BY_NAME,
    SLICE_NAMES,
    Metric,
    MetricChoice,
    metric_names,
    task_metrics,
)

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
TASK_METRIC_COLUMNS: dict[str, tuple[str, ...]] = {name: metric_names(name) for name in TASKS}
"""Task name -> its leaderboard metrics (its `Metric`s in fmae_eval/vocabulary.py METRICS, in their order)."""
TASK_QUERIES: dict[str, str] = {name: t.metrics_query for name, t in TASKS.items()}
ACTOR_ROWS = "actor rows"  # compute_slice_intervals' count of a scenario's actors in a per-actor slice value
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


def runs_task(con: duckdb.DuckDBPyConnection, runs: Sequence[str]) -> Task:
    """The task of `runs` as the runs table records it (a NULL runs.task: single-agent), so a figure need
    not be told it; the single-agent task for no runs. FmaeError naming the known runs when one does not
    exist, and naming both tasks when the runs are of two."""
    names = list(dict.fromkeys(runs))
    with _reading():
        found = dict(con.execute("select run, coalesce(task, ?) from runs where list_contains(?, run)",
                                 [SINGLE_AGENT, names]).fetchall())
    if len(found) < len(names):
        check_runs(con, names)  # raises, naming the runs the database has
    tasks = list(dict.fromkeys(found[r] for r in names))
    if len(tasks) > 1:
        first, other = (next(r for r in names if found[r] == t) for t in tasks[:2])
        raise FmaeError(f"runs {first} ({tasks[0]}) and {other} ({tasks[1]}) are of different tasks; draw the runs "
                        "of each task in a figure of their own (`fmae runs` lists each run's task)")
    return get_task(tasks[0] if tasks else SINGLE_AGENT)


def slice_keys(value: str) -> tuple[str, ...]:
    """The slice keys of a `--by` value: one slice ("city") or two, comma-separated ("source,city");
    FmaeError naming the slices for anything else."""
    keys = tuple(k.strip() for k in value.split(","))
    if len(keys) == 1 and keys[0] in SLICES:
        return keys
    if len(keys) == 2 and all(k in SLICES and k != "overall" for k in keys) and keys[0] != keys[1]:
        return keys
    if len(keys) == 1:
        raise FmaeError(f"--split {value!r}: choose one of {', '.join(SLICES)}")
    raise FmaeError(f"--by {value!r}: give one slice or two different ones, comma-separated (e.g. source,city), "
                    f"of {', '.join(s for s in SLICES if s != 'overall')}")


def _query_parameters(con: duckdb.DuckDBPyConnection, runs: list[str], slice_name: str,
                      city_groups: tuple[tuple[str, tuple[str, ...]], ...], task: str,
                      scenarios: Sequence[str] | None = None) -> dict[str, object]:
    """The parameters of the metrics queries (and of the rows they group), the task, slice and groups checked."""
    _check_task(task)
    keys = slice_keys(slice_name)
    check_city_groups(city_groups)
    check_group_cities(con, city_groups)
    return {
        "runs": list(runs),
        "slice": ",".join(keys),
        "group_names": [name for name, _ in city_groups],
        "group_cities": [list(cities) for _, cities in city_groups],
        "scenarios": None if scenarios is None else list(scenarios),
    }


def _slice_columns(table: pa.Table, slice_name: str) -> pa.Table:
    """`table` with its ``slice`` / ``slice_2`` columns named after the slice keys (left out for 'overall'
    and for a single key's second)."""
    keys = slice_keys(slice_name)
    names = {"slice": keys[0], "slice_2": keys[1] if len(keys) > 1 else ""}
    table = table.drop_columns([c for c, name in names.items() if name in ("", "overall") and c in table.column_names])
    return table.rename_columns([names.get(c, c) for c in table.column_names])


def slice_key_columns(slice_name: str) -> list[str]:
    """The columns that name a row's slice value in compute_metrics' result ([] for 'overall')."""
    return [k for k in slice_keys(slice_name) if k != "overall"]


def compute_metrics(
    con: duckdb.DuckDBPyConnection,
    runs: list[str],
    slice_name: str = "overall",
    city_groups: tuple[tuple[str, tuple[str, ...]], ...] = DEFAULT_CITY_GROUPS,
    task: str = SINGLE_AGENT,
    scenarios: Sequence[str] | None = None,
    choice: MetricChoice | None = None,
) -> pa.Table:
    """One row per run and slice value: count and the leaderboard metrics (columns
    TASK_METRIC_COLUMNS[task]; a multi-agent result also counts the actors).

    The slice column is named after the slice ('city', 'difficulty', ...); 'overall' has none. Two
    slices, "source,city", give both columns, ordered by the first slice's order, then the second's.
    `scenarios`: only these scenario ids (`comparison_scenarios` gives a comparison's common set);
    None: every scenario each run scored. `choice`: the metric families, K values, horizons and miss
    threshold (`chosen_metrics(task, choice)` names the columns); None: the leaderboard alone.
    """
    params = _query_parameters(con, runs, slice_name, city_groups, task, scenarios)
    query = load_query(TASK_QUERIES[task])
    if _beyond_leaderboard(choice, task):
        assert choice is not None
        query = family_metrics_query(TASKS[task], choice)
        params |= family_parameters(choice)
    if _per_actor(slice_name, task, choice):
        query = per_actor_rows(query, task)
    with _reading():
        table = con.sql(query, params=params).to_arrow_table()
    return _slice_columns(table, slice_name)


def _per_actor(slice_name: str, task: str, choice: MetricChoice | None = None) -> bool:
    """Whether `slice_name` has a per-actor slice (Slice.per_actor) and `task` per-actor rows (Task.actor_metrics):
    the metrics are then aggregated over the actors' rows. FmaeError when `choice` has a family beyond the
    leaderboard there (its values are per scenario: an actor's row would count its scenario's once per actor)."""
    keys = [k for k in slice_keys(slice_name) if SLICE_BY_NAME[k].per_actor]
    if not keys or not TASKS[task].actor_metrics:
        return False
    if _beyond_leaderboard(choice, task):
        raise FmaeError(f"--by {slice_name}: the {keys[0]} slice cuts the {task} leaderboard metrics by actor; "
                        "the other --metrics families are per scenario: leave them out for this slice")
    return True


def _beyond_leaderboard(choice: MetricChoice | None, task: str) -> bool:
    """Whether `choice` (checked for `task`) asks for more than the leaderboard's metrics."""
    if choice is None:
        return False
    choice.check(task)
    return not choice.only_leaderboard


def chosen_metrics(task: str, choice: MetricChoice | None = None) -> tuple[Metric, ...]:
    """The metrics compute_metrics gives for `choice` (None: the task's leaderboard, METRICS), in column order."""
    return task_metrics(task) if choice is None else choice.metrics(task)


def compute_intervals(
    con: duckdb.DuckDBPyConnection,
    runs: list[str],
    slice_name: str = "overall",
    city_groups: tuple[tuple[str, tuple[str, ...]], ...] = DEFAULT_CITY_GROUPS,
    task: str = SINGLE_AGENT,
    *,
    baseline: str | None = None,
    settings: Bootstrap = DEFAULT_BOOTSTRAP,
    scenarios: Sequence[str] | None = None,
    choice: MetricChoice | None = None,
) -> pa.Table:
    """The bootstrap intervals of compute_metrics' values (fmae_eval/intervals.py), keyed like its result.

    One row per run and slice value: run, the slice column (none for 'overall'), count, each metric
    of the task (the same values as compute_metrics'), ``<metric>_lo`` / ``<metric>_hi``, and the
    paired differences to `baseline` (default: the first run): ``paired`` (the scenarios in common)
    and ``<metric>_diff``, ``<metric>_diff_lo``, ``<metric>_diff_hi`` (NULL on the baseline's rows; not
    there for a single run).
    The rows are those the metrics query groups (internal/metric_scenarios.sql: the metric_rows macro
    and the slice's value), so both see the same scenarios; `scenarios` restricts them as compute_metrics'
    does. Two slice keys ("source,city"): one row per pair of values, both columns. `choice`: the metrics
    of compute_metrics' `choice` (each a mean or a ratio of sums over scenarios, so each has its interval), over
    the same rows; the calibration family's ECE is neither and has no interval columns.
    """
    return compute_slice_intervals(con, runs, [slice_name], city_groups, task, baseline=baseline, settings=settings,
                                   scenarios=scenarios, choice=choice)[slice_name]


def compute_slice_intervals(
    con: duckdb.DuckDBPyConnection,
    runs: list[str],
    slice_names: Sequence[str],
    city_groups: tuple[tuple[str, tuple[str, ...]], ...] = DEFAULT_CITY_GROUPS,
    task: str = SINGLE_AGENT,
    *,
    baseline: str | None = None,
    settings: Bootstrap = DEFAULT_BOOTSTRAP,
    scenarios: Sequence[str] | None = None,
    choice: MetricChoice | None = None,
) -> dict[str, pa.Table]:
    """compute_intervals of each of `slice_names` (slice name -> its table, each the same as
    compute_intervals'), at the cost of one: the rows are read once with every slice key's value, and
    one set of bootstrap weights (fmae_eval/intervals.py BootstrapRows) serves every slice."""
    baseline = runs[0] if baseline is None and runs else baseline
    if baseline not in runs:
        raise FmaeError(f"--baseline {baseline}: not one of the runs scored ({', '.join(runs)}); name one of them")
    settings.check()
    actors = [name for name in slice_names if _per_actor(name, task, choice)]
    if actors and len(actors) < len(slice_names):  # the per-actor slices read the actors' rows, the others apart
        found = {**compute_slice_intervals(con, runs, [n for n in slice_names if n not in actors], city_groups, task,
                                           baseline=baseline, settings=settings, scenarios=scenarios, choice=choice),
                 **compute_slice_intervals(con, runs, actors, city_groups, task, baseline=baseline, settings=settings,
                                           scenarios=scenarios, choice=choice)}
        return {name: found[name] for name in slice_names}
    pairs = {name: (*slice_keys(name), "overall")[:2] for name in slice_names}  # a single key's second: 'overall'
    params = _query_parameters(con, runs, "overall", city_groups, task, scenarios)
    source = metric_scenarios(TASKS[task])
    if _beyond_leaderboard(choice, task):
        assert choice is not None
        source = family_scenarios(TASKS[task], choice)
        params |= family_parameters(choice)
    if actors:  # the actors' rows, each weighted by its scenario's bootstrap weight
        source = per_actor_rows(source, task)
    ratios = [ratio(m) for m in chosen_metrics(task, choice) if has_interval(m)]  # ECE: none (intervals.has_interval)
    inputs = list(dict.fromkeys(c for r in ratios for c in r.columns))
    keys = list(dict.fromkeys(k for pair in pairs.values() for k in pair))
    # each key's value as the metrics query's slice column has it (a varchar), and its order
    values = ", ".join(f'cast({SLICE_BY_NAME[k].sql} as varchar) as "value {k}", {SLICE_BY_NAME[k].order} as "order {k}"'
                       for k in keys)
    select = "".join(f'"{c}", ' for c in inputs)  # none when no chosen metric has an interval (ECE, mAP alone)
    query = f"select run, scenario_id, {select}{values} from ({source})"
    if actors:  # one row per scenario and slice value: its actors' sums; a mean over actors is sum / actors
        ratios = [Ratio(r.name, r.numerator, r.denominator or ACTOR_ROWS) for r in ratios]
        inputs = list(dict.fromkeys(c for r in ratios for c in r.columns))
        sums = ", ".join(f'sum("{c}") as "{c}"' for c in inputs if c != ACTOR_ROWS)
        query = (f'select run, scenario_id, {sums}{", " if sums else ""}count(*) as "{ACTOR_ROWS}", '
                 f"* exclude (run, scenario_id, {select.rstrip(', ')}) from ({query}) group by all")
    with _reading():
        rows = con.sql(query, params=params).to_arrow_table()
    columns = {c: rows.column(c).to_numpy(zero_copy_only=False).astype(np.float64) for c in inputs}
    # Arrow's kernels encode the slice values and rank the scenario ids, faster than numpy on strings
    encoded = {k: _encoded_key(rows, k) for k in keys}
    ids = rows.column("scenario_id")
    ranks = pc.subtract(pc.rank(ids, sort_keys="ascending", tiebreaker="dense"), 1).to_numpy()
    unique_ids = pc.unique(ids)
    names = pc.take(unique_ids, pc.array_sort_indices(unique_ids)).to_pylist()  # rank -> id
    prepared = BootstrapRows(rows.column("run").to_numpy(zero_copy_only=False), ranks, columns, ratios, runs, baseline,
                             settings, scenario_names=names)
    metric_fields = [m.name for m in ratios]
    fields = ["run", "slice", "slice_2", "count", *metric_fields,
              *(f"{n}_{end}" for n in metric_fields for end in ("lo", "hi")), "paired",
              *(f"{n}_diff{end}" for n in metric_fields for end in ("", "_lo", "_hi"))]
    if len(runs) < 2:  # no other run: no difference
        fields = fields[:fields.index("paired")]
    out = {}
    for name, (first, second) in pairs.items():
        (codes, labels, order), (codes_2, labels_2, order_2) = encoded[first], encoded[second]
        found = prepared.intervals(codes * len(labels_2) + codes_2)
        if actors:  # a per-actor slice value counts its actors, as compute_metrics' count does
            actor_count = _actor_counts(rows, columns[ACTOR_ROWS], codes * len(labels_2) + codes_2)
            for r in found:
                r["count"] = actor_count[(str(r["run"]), int(r["slice"]))]  # type: ignore[call-overload]
        for r in found:
            value, value_2 = divmod(int(r["slice"]), len(labels_2))  # type: ignore[call-overload]
            r["slice"], r["slice_2"] = labels[value], labels_2[value_2]
            r["order"] = (order[value], order_2[value_2])
        found.sort(key=lambda r: (runs.index(str(r["run"])), r["order"]))  # compute_metrics' order
        types = {"run": pa.string(), "slice": rows.schema.field(f"value {first}").type,
                 "slice_2": rows.schema.field(f"value {second}").type, "count": pa.int64(), "paired": pa.int64()}
        table = pa.table({f: pa.array([r.get(f) for r in found], types.get(f, pa.float64())) for f in fields})
        out[name] = _slice_columns(table, name)
    return out


def _actor_counts(rows: pa.Table, actors: np.ndarray, slice_code: np.ndarray) -> dict[tuple[str, int], int]:
    """The actors of each run and slice code of the per-actor rows `rows` (`actors`: each row's)."""
    runs = rows.column("run").to_numpy(zero_copy_only=False)
    counts: dict[tuple[str, int], int] = {}
    for run in np.unique(runs):
        mine = runs == run
        sums = np.bincount(slice_code[mine], weights=actors[mine])
        counts.update({(str(run), int(c)): int(round(v)) for c, v in enumerate(sums) if v})
    return counts


def _encoded_key(rows: pa.Table, key: str) -> tuple[np.ndarray, list[object], list[tuple[bool, int, bool, str]]]:
    """A slice key's value of each row of `rows` as a code (int64), the value of each code (NULL: None),
    and each code's sort key as the metrics query orders its rows (the order, then the value; NULLs last)."""
    encoded = pc.dictionary_encode(rows.column(f"value {key}").combine_chunks(), null_encoding="encode")
    codes = encoded.indices.to_numpy(zero_copy_only=False).astype(np.int64)
    labels = encoded.dictionary.to_pylist()
    orders = rows.column(f"order {key}").to_numpy(zero_copy_only=False)
    first = np.full(len(labels), -1, dtype=np.int64)
    first[codes[::-1]] = np.arange(len(codes))[::-1]  # each code's first row
    sort_keys = []
    for label, row in zip(labels, first):
        rank = orders[row] if row >= 0 else None
        missing = rank is None or (isinstance(rank, float) and np.isnan(rank))
        sort_keys.append((missing, 0 if missing else int(rank), label is None, str(label or "")))
    return codes, labels, sort_keys


def without_differences(intervals: pa.Table) -> pa.Table:
    """compute_intervals' `intervals` with the paired differences (``paired``, ``<metric>_diff...``) emptied
    (NULL), its columns kept: for runs each scored on its own scenarios, whose rows are not comparable."""
    for i, name in enumerate(intervals.column_names):
        if name == "paired" or "_diff" in name:
            field = intervals.schema.field(i)
            intervals = intervals.set_column(i, field, pa.nulls(intervals.num_rows, field.type))
    return intervals


def attach_intervals(table: pa.Table, intervals: pa.Table, slice_name: str = "overall") -> pa.Table:
    """compute_metrics' `table` with compute_intervals' interval and difference columns appended, row by row
    (matched on run and slice value); its own columns stay as they are."""
    keys = ["run", *slice_key_columns(slice_name)]
    position = {tuple(r[k] for k in keys): i for i, r in enumerate(intervals.select(keys).to_pylist())}
    rows = [position.get(tuple(r[k] for k in keys)) for r in table.select(keys).to_pylist()]
    if None in rows:
        raise FmaeError("the metrics and their intervals cover different slice values; report this as a bug")
    taken = intervals.take(pa.array(rows, pa.int64()))
    for name in taken.column_names:
        if name not in table.column_names:
            table = table.append_column(taken.schema.field(name), taken.column(name))
    return table


@dataclass(frozen=True)
class ScenarioCoverage:
    """The scenarios a comparison of runs is scored on: each run's scored scenarios (of the filter's,
    when one was given), how many every run scored (`shared`), and whether the runs are scored on
    those alone (`common`, the default) or each on all of its own.

    `notes()` is what every front end (`fmae metrics`, `fmae report`, `fmae viz metrics`) says of it.
    """

    runs: tuple[str, ...]
    scored: tuple[int, ...]  # per run: its scored scenarios (of the selection); empty for one run, unfiltered
    shared: int  # scenarios every run scored (of the selection)
    common: bool = True
    selection: str = ""  # the --split/--cities/--where filter in words; "" for none

    @property
    def compared(self) -> bool:
        """Whether several runs are put side by side (one run: nothing to compare)."""
        return len(self.runs) > 1

    @property
    def comparable(self) -> bool:
        """Whether the runs' rows are over the same scenarios (and their differences mean something)."""
        return not self.compared or self.common or all(n == self.shared for n in self.scored)

    def left_out(self, run: str) -> int:
        """How many of `run`'s scored scenarios the comparison leaves out (those not every run scored)."""
        if not self.common or run not in self.runs[:len(self.scored)]:
            return 0
        return self.scored[self.runs.index(run)] - self.shared

    def notes(self) -> list[str]:
        """The lines said of the coverage on stderr (none for one run)."""
        if not self.compared:
            return []
        of = f" of {self.selection}" if self.selection else ""
        every = f"all {len(self.runs)} runs" if len(self.runs) > 2 else "both runs"
        if all(n == self.shared for n in self.scored):
            return [f"note: {every} scored the same {self.shared:,} scenarios{of}"]
        each = ", ".join(f"{run} {n:,}" for run, n in zip(self.runs, self.scored))
        if not self.common:
            return [f"note: each run scored on all of its own scenarios{of} ({each}; {self.shared:,} in common): "
                    "the rows are NOT comparable, so no differences are shown"]
        left = ", ".join(f"{run} has {n:,} ({n - self.shared:,} left out)" for run, n in zip(self.runs, self.scored))
        return [f"note: scored on the {self.shared:,} scenarios {every} scored{of}: {left}; --own-scenarios "
                "(Python: common=False) scores each run on all of its own"]


def comparison_scenarios(con: duckdb.DuckDBPyConnection, runs: Sequence[str], task: str = SINGLE_AGENT,
                         selection: ScenarioSelection | None = None, *, common: bool = True,
                         database: str = "the database") -> tuple[list[str] | None, ScenarioCoverage]:
    """The scenario ids to score `runs` on (None: no restriction) and the coverage behind them.

    `selection`: a --split/--cities/--where filter (`fmae_eval.database.selection`, with its checks; an
    FmaeError naming `database` when no scenario matches), applied first. Several runs with `common`: the
    selected scenarios every run scored (FmaeError when they share none); without it, and for one run, the
    selected ones. FmaeError when a filter leaves a run no scored scenario.
    """
    _check_task(task)
    selection = selection or ScenarioSelection()
    filtered = selection != ScenarioSelection()
    selected = selected_ids(con, selection, database) if filtered else None
    described = selection.describe() if filtered else ""
    names = tuple(dict.fromkeys(runs))
    if len(names) < 2 and selected is None:
        return None, ScenarioCoverage(names, (), 0, common, described)
    view = TASKS[task].scenario_metrics
    with _reading():
        rows = con.execute(
            f"select scenario_id, list(distinct run) from {view} where list_contains($runs, run) "
            "and ($selected is null or scenario_id in (select unnest($selected))) group by scenario_id",
            {"runs": list(names), "selected": None if selected is None else list(selected)},
        ).fetchall()
    scored = {run: 0 for run in names}
    shared = []
    for scenario_id, have in rows:
        for run in have:
            scored[run] += 1
        if len(have) == len(names):
            shared.append(scenario_id)
    coverage = ScenarioCoverage(names, tuple(scored[r] for r in names), len(shared), common, described)
    empty = [run for run in names if not scored[run]]
    if selected is not None and empty:
        raise FmaeError(f"run {empty[0]} has no scored scenario of {described}; "
                        "widen --data-split/--cities/--where or leave them out")
    if common and len(names) > 1:
        if not shared:
            raise FmaeError(f"runs {', '.join(names)} share no scored scenario{' of ' + described if described else ''}"
                            "; --own-scenarios scores each on all of its own (the rows are then not comparable)")
        return sorted(shared), coverage
    return None if selected is None else list(selected), coverage


RELIABILITY_RIGHT: tuple[str, ...] = ("best", "hit")
"""What makes a mode right in a reliability table: the best mode (av2's best-of-K rule), or its FDE within
the miss threshold (the calibration family's ECE_best / ECE_hit)."""


def compute_reliability(con: duckdb.DuckDBPyConnection, runs: list[str], task: str = SINGLE_AGENT, *,
                        right: str = "best", miss_threshold_m: float = AV2_MISS_THRESHOLD_M,
                        scenarios: Sequence[str] | None = None) -> pa.Table:
    """The reliability table of each run (`fmae viz reliability`): one row per run and non-empty probability
    bin (CALIBRATION_BINS equal-width bins) with ``bin`` (0-based), ``lower`` / ``upper`` (its edges),
    ``modes`` (scored modes in it; multi-agent: joint worlds), ``confidence`` (their mean probability) and
    ``accuracy`` (the share right: `right` "best" or "hit", RELIABILITY_RIGHT), over the scenarios the
    task's metrics score (of `scenarios` when given), as the calibration family's ECE reads them: ECE is
    the sum over a run's rows of modes / (its modes) * |accuracy - confidence|."""
    _check_task(task)
    if right not in RELIABILITY_RIGHT:
        raise FmaeError(f"--right {right!r}: choose one of {', '.join(RELIABILITY_RIGHT)}")
    MetricChoice(families=("calibration",), miss_threshold_m=miss_threshold_m).check(task)
    spec = TASKS[task]
    query = (f"select o.run, o.bin, o.bin / $bins as lower, (o.bin + 1) / $bins as upper, count(*) as modes, "
             f"avg(o.probability) as confidence, avg(o.{right}) as accuracy "
             f"from mode_outcomes('{spec.predictions_table}', $runs, $top_k, $bins, $threshold, scenarios := $scenarios) o "
             f"semi join {spec.scenario_metrics} m on m.run = o.run and m.scenario_id = o.scenario_id "
             "group by o.run, o.bin order by list_position($runs, o.run), o.bin")
    params = {"runs": list(runs), "top_k": AV2_MAX_SCORED_MODES, "bins": CALIBRATION_BINS,
              "threshold": float(miss_threshold_m), "scenarios": None if scenarios is None else list(scenarios)}
    with _reading():
        return con.sql(query, params=params).to_arrow_table()
