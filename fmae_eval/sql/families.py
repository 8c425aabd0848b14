"""The SQL of the metric families beyond the leaderboard (`fmae metrics --metrics horizons,brier`, --k,
--horizons, --miss-threshold): the rows they aggregate (``internal/family_scenarios.sql``) and the query
that aggregates them by slice, generated from a `MetricChoice` (fmae_eval/vocabulary.py) as the
leaderboard's queries are from METRICS."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from fmae_eval.constants import AV2_MAX_SCORED_MODES, VEHICLE_LIKE_OBJECT_TYPES
from fmae_eval.sql import internal
from fmae_eval.sql.generated import expand
from fmae_eval.tasks import Task
from fmae_eval.vocabulary import (
    AV2_COLLISION_THRESHOLD_M,
    CALIBRATION_BINS,
    DEFAULT_FOOTPRINT_RADIUS_M,
    FOOTPRINT_RADII_M,
    MetricChoice,
    map_horizons,
)


def _quoted(name: str) -> str:
    """A result column's name as a SQL identifier (names such as minFDE6@3s need the quotes)."""
    return '"' + name.replace('"', '""') + '"'


def at_horizon_columns(choice: MetricChoice) -> list[str]:
    """One per-scenario column per chosen horizons/brier metric: its value at its K and horizon."""
    return [f"max({a.value}) filter (where k = {a.k} and step = {a.step}) as {a.column},"
            for a in choice.at_horizons()]


def drivable_columns(choice: MetricChoice) -> list[str]:
    """One per-scenario column per column of the drivable family: its value at its K."""
    return [f"max({d.value}) filter (where k = {d.k}) as {d.column}," for d in choice.drivable()]


def calibration_columns(choice: MetricChoice) -> list[str]:
    """The calibration family's per-scenario columns: per variant and bin, the sum of (right - probability)."""
    return [f"coalesce(sum({variant} - probability) filter (where bin = {b}), 0) as ece_{variant}_gap_{b},"
            for variant in ("best", "hit") for b in range(CALIBRATION_BINS)]


def map_columns(choice: MetricChoice) -> list[str]:
    """The map family's per-slice columns: per horizon, the mean over the buckets of AP and soft AP."""
    return [f"avg({ap}) filter (where grp.step = {step}) as map_{ap}_{label},"
            for step, label in map_horizons() for ap in ("ap", "soft_ap")]


@dataclass(frozen=True)
class FamilyRelation:
    """A metric family's per-scenario relation, joined (on run, scenario_id) to the leaderboard's rows when
    the family is chosen: `family` (its METRIC_FAMILIES name), `fragment` (its ``internal/`` file: a select of
    run, scenario_id and its columns, with the task's SCENARIO_METRICS / PREDICTIONS_TABLE / GROUND_TRUTH and its
    ``-- @family NAME`` lines filled in by `columns`) and `parameters` (what it adds to family_parameters')."""

    family: str
    fragment: str
    columns: dict[str, Callable[[MetricChoice], list[str]]]
    parameters: Callable[[MetricChoice], dict[str, object]]
    join: str = "join"  # "left join": the family's rows may miss a scenario (its columns then NULL)
    sliced: str = ""  # an ``internal/`` file of per-slice columns: a select over `sliced` (the family rows with
    # their slice values) of slice_key (a struct of run, slice, slice_2) and its columns, its ``-- @family NAME`` lines filled in by
    # `sliced_columns`, left-joined to the rows by slice value (a metric that is not a mean over scenarios)
    sliced_columns: dict[str, Callable[[MetricChoice], list[str]]] | None = None


FAMILY_RELATIONS: tuple[FamilyRelation, ...] = (
    FamilyRelation("calibration", "family_calibration", {"calibration_columns": calibration_columns},
                   lambda choice: {"calibration_bins": CALIBRATION_BINS, "calibration_top_k": AV2_MAX_SCORED_MODES}),
    FamilyRelation("overlap", "family_overlap", {},
                   lambda choice: {"footprint_types": list(FOOTPRINT_RADII_M),
                                   "footprint_radii_m": list(FOOTPRINT_RADII_M.values()),
                                   "default_footprint_radius_m": DEFAULT_FOOTPRINT_RADIUS_M}),
    FamilyRelation("collisions", "family_collisions", {},
                   lambda choice: {"collision_threshold_m": AV2_COLLISION_THRESHOLD_M}),
    FamilyRelation("drivable", "family_drivable", {"drivable_columns": drivable_columns},
                   lambda choice: {"drivable_ks": sorted({d.k for d in choice.drivable()}),
                                   "vehicle_types": list(VEHICLE_LIKE_OBJECT_TYPES)}, join="left join"),
    FamilyRelation("map", "family_map", {},
                   lambda choice: {"map_horizon_steps": [step for step, _ in map_horizons()],
                                   "map_top_k": AV2_MAX_SCORED_MODES},
                   join="left join", sliced="family_map_sliced", sliced_columns={"map_columns": map_columns}),
)
"""The families whose rows are joined to the leaderboard's (the horizons and brier families: at_horizons)."""


def _relation(task: Task, relation: FamilyRelation, choice: MetricChoice, sliced: bool = False) -> str:
    """`relation`'s fragment (`sliced`: its per-slice fragment) with the task's tables and its columns filled in."""
    fragment, markers = (relation.sliced, relation.sliced_columns or {}) if sliced else \
        (relation.fragment, relation.columns)
    text = (internal(fragment).replace("SCENARIO_METRICS", task.scenario_metrics)
            .replace("PREDICTIONS_TABLE", task.predictions_table).replace("GROUND_TRUTH", task.ground_truth))
    for marker, columns in markers.items():
        text = text.replace(f"    -- @family {marker}", "\n".join("    " + line for line in columns(choice)))
    return text


def family_scenarios(task: Task, choice: MetricChoice) -> str:
    """The rows `task`'s chosen metrics are aggregated over: those of `metric_scenarios(task)` (the leaderboard's
    rows with the slice) joined with the horizons/brier metrics' per-scenario columns. A select, with the
    leaderboard query's parameters and $ks, $horizon_steps, $miss_threshold_m (`family_parameters`)."""
    text = (internal("family_scenarios")
            .replace("PREDICTIONS_TABLE", task.predictions_table).replace("GROUND_TRUTH", task.ground_truth)
            .replace("-- @generated metric_rows TASK", f"-- @generated metric_rows {task.name}"))
    indent = " " * 8
    text = text.replace(f"{indent}-- @family at_horizon_columns",
                        "\n".join(indent + line for line in at_horizon_columns(choice)))
    chosen = [r for r in FAMILY_RELATIONS if r.family in choice.families]
    names = [f"family_{r.family}" for r in chosen]
    text = text.replace("-- @family relations", "".join(
        f", {name} as (\n{_relation(task, r, choice)}\n)\n" for name, r in zip(names, chosen)))
    joins = (["join at_horizons using (run, scenario_id)"] if choice.at_horizons() else []) + \
        [f"{r.join} {name} using (run, scenario_id)" for name, r in zip(names, chosen)]
    return expand(text.replace("-- @family joins", "\n".join(joins)))


def family_parameters(choice: MetricChoice) -> dict[str, object]:
    """The parameters `family_scenarios` adds to the leaderboard query's."""
    chosen = choice.at_horizons()  # the brier family reads the full future, whatever the --horizons
    found: dict[str, object] = {"ks": sorted({a.k for a in chosen}), "horizon_steps": sorted({a.step for a in chosen}),
                                "miss_threshold_m": float(choice.miss_threshold_m)}
    for relation in FAMILY_RELATIONS:
        if relation.family in choice.families:
            found |= relation.parameters(choice)
    return found


_COUNTS = {"count": "count(*)", "actors": "cast(sum(num_tracks) as bigint)"}  # a task's count columns, as its query's


def family_metrics_query(task: Task, choice: MetricChoice) -> str:
    """The chosen metrics of `task`'s runs by slice, as the leaderboard query (queries/metrics.sql) gives its
    own: run, slice, slice_2, the task's count columns (count; multi-agent: actors), then one aggregate per
    chosen metric."""
    aggregates = ",\n    ".join(f"{m.sql} as {_quoted(m.name)}" for m in choice.metrics(task.name))
    counts = "".join(f"    {_COUNTS[c]} as {c},\n" for c in task.count_columns)
    per_slice = [r for r in FAMILY_RELATIONS if r.family in choice.families and r.sliced]
    ctes = "".join(f", family_{r.family}_sliced as (\n{_relation(task, r, choice, sliced=True)}\n)\n" for r in per_slice)
    key = "{'run': sliced.run, 'slice': sliced.slice, 'slice_2': sliced.slice_2}"
    joins = "".join(f"\nleft join family_{r.family}_sliced on family_{r.family}_sliced.slice_key is not distinct from "
                    f"{key}" for r in per_slice)
    return (f"with sliced as (\n{family_scenarios(task, choice)}\n)\n{ctes}\n"
            f"select\n    run,\n    slice,\n    slice_2,\n{counts}    {aggregates}\n"
            f"from sliced{joins}\ngroup by run, slice, slice_order, slice_2, slice_2_order\n"
            "order by list_position($runs, run), slice_order, slice, slice_2_order, slice_2")

