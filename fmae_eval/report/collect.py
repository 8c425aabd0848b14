"""Everything the report shows, read through one read-only connection: the runs, their metrics
overall and for every slice, the training runs behind them, and the scenes of the gallery."""

from __future__ import annotations

import random
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import duckdb
import pyarrow as pa

from fmae_eval.constants import CV_RUN_KIND
from fmae_eval.database.selection import ScenarioSelection
from fmae_eval.defaults import (
    REPORT_DRILL_ROWS,
    REPORT_GALLERY_SAMPLE,
    REPORT_GALLERY_WORST,
    REPORT_WORST_TABLE_ROWS,
)
from fmae_eval.errors import FmaeError
from fmae_eval.metrics import (
    DEFAULT_CITY_GROUPS,
    SLICES,
    RunCoverage,
    ScenarioCoverage,
    attach_intervals,
    check_runs,
    comparison_scenarios,
    compute_metrics,
    compute_slice_intervals,
    without_differences,
)
from fmae_eval.report.distributions import Distribution, distributions
from fmae_eval.report.drill import SceneInfo, scene_json
from fmae_eval.tasks import SINGLE_AGENT, TASKS, Task
from fmae_eval.viz.data import (
    Scene,
    TrainingHistory,
    load_scene,
    training_history,
    training_runs_of,
)
from fmae_eval.vocabulary import METRIC_BY_NAME, MetricChoice

if TYPE_CHECKING:  # the feature modules import torch: only when scenes are drawn
    from fmae_eval.features.fetch import StorageRanges

GALLERY_WORST = REPORT_GALLERY_WORST  # scenarios drawn in each half of the gallery by default
GALLERY_SAMPLE = REPORT_GALLERY_SAMPLE
WORST_TABLE_ROWS = REPORT_WORST_TABLE_ROWS


@dataclass(frozen=True)
class ReportConfig:
    """What the report shows: runs, city groups, gallery and worst-table sizes, seed, training runs, ranking metric,
    the scenarios (`selection`: a --data-split/--cities/--where filter; `common`: several runs on the scenarios
    they all scored, else each on all of its own), and the runs' roles (`baseline`: the run the differences are
    to; `focus`: the run whose worst scenarios fill the worst table and the gallery; None: `report_roles`'
    defaults); `drill_rows`: the worst table's first rows whose scenes are embedded for the drill-down
    (the gallery's always are); `choice`: the metric families shown beyond the leaderboard (report/families.py;
    None: none)."""
    runs: tuple[str, ...]
    city_groups: tuple[tuple[str, tuple[str, ...]], ...] = DEFAULT_CITY_GROUPS
    gallery_worst: int = GALLERY_WORST
    gallery_sample: int = GALLERY_SAMPLE
    seed: int = 0  # of the random sample
    worst_rows: int = WORST_TABLE_ROWS
    train_runs: tuple[str, ...] = ()  # training runs to chart besides those found behind the runs
    ranked_by: str = TASKS[SINGLE_AGENT].rank_metric  # a section's: its task's rank_metric (sections.py)
    selection: ScenarioSelection = ScenarioSelection()
    common: bool = True
    baseline: str | None = None
    focus: str | None = None
    drill_rows: int = REPORT_DRILL_ROWS
    choice: MetricChoice | None = None
    page_runs: tuple[str, ...] = ()  # every run of the page, all sections' (empty: `runs`): its index is a run's

    @property
    def indexed(self) -> tuple[str, ...]:
        """The runs whose positions number each run on the page (toggles, layers, drill-down paths)."""
        return self.page_runs or self.runs


@dataclass(frozen=True)
class ReportRoles:
    """The runs' roles in a report: `baseline`, the run every difference is to, and `focus`, the run whose
    worst scenarios the worst table and the gallery show; each `..._why` says how it was chosen, in words."""
    baseline: str
    focus: str
    baseline_why: str
    focus_why: str


def check_roles(runs: tuple[str, ...] | list[str], baseline: str | None, focus: str | None) -> None:
    """FmaeError naming the runs when `baseline` or `focus` is given and is not one of `runs`."""
    for option, name in (("--baseline", baseline), ("--focus", focus)):
        if name is not None and name not in runs:
            raise FmaeError(f"{option} {name}: not one of the runs reported ({', '.join(runs)}); give one of the "
                            "--run names")


def report_roles(con: duckdb.DuckDBPyConnection, config: ReportConfig) -> ReportRoles:
    """The baseline and focus of `config`'s report: those it names, else by default the baseline is the first
    constant-velocity run (runs.kind CV_RUN_KIND) of `config.runs`, or the first run when there is none, and
    the focus the first run that is not the baseline (the only run when there is one)."""
    runs = config.runs
    check_roles(runs, config.baseline, config.focus)
    if config.baseline is not None:
        baseline, baseline_why = config.baseline, "--baseline"
    else:
        kinds = dict(con.execute("select run, kind from runs where list_contains(?, run)", [list(runs)]).fetchall())
        cv = [run for run in runs if kinds.get(run) == CV_RUN_KIND]
        if cv:
            baseline, baseline_why = cv[0], ("by default: the constant-velocity run" if len(cv) == 1 else
                                             "by default: the first constant-velocity run")
        else:
            baseline, baseline_why = runs[0], "by default: the first run (no constant-velocity run given)"
    if config.focus is not None:
        focus, focus_why = config.focus, "--focus"
    else:
        others = [run for run in runs if run != baseline]
        focus, focus_why = ((others[0], "by default: the first run that is not the baseline") if others
                            else (baseline, "the only run"))
    return ReportRoles(baseline, focus, baseline_why, focus_why)


@dataclass(frozen=True)
class GalleryEntry:
    """A gallery scene with its rank among the worst (None in the random sample) and trajectory type."""
    scene: Scene
    rank: int | None  # 1 = the worst; None for the random sample
    trajectory_type: str


@dataclass
class ReportData:
    """Everything the report draws, read from the database by `collect`."""
    config: ReportConfig
    database: str
    runs: pa.Table  # one row per run: run, kind, checkpoint_path, created_at, num_scenarios, num_modes
    coverage: list[RunCoverage]
    metrics: dict[str, pa.Table]  # slice name -> compute_metrics result with its intervals attached (to the baseline)
    worst: pa.Table  # the focus run's worst scenarios, with every run's per-scenario metrics
    scored: int  # scenarios scored by at least one run
    histories: list[TrainingHistory]
    train_runs: pa.Table  # train_runs rows of the histories
    roles: ReportRoles  # the baseline (differences) and the focus (worst table, gallery)
    scenarios: ScenarioCoverage | None = None  # the scenarios the runs are compared on
    task: Task = TASKS[SINGLE_AGENT]  # the task of `config.runs`: its views, metrics and rank metric
    worst_gallery: list[GalleryEntry] = field(default_factory=list)
    sample_gallery: list[GalleryEntry] = field(default_factory=list)
    distributions: list[Distribution] = field(default_factory=list)  # per run, over the compared scenarios
    drill: list[dict[str, object]] = field(default_factory=list)  # the drill-down's scenes (`drill.scene_json`)


def scenario_values(task: Task, metrics: Sequence[str]) -> str:
    """SQL: run, scenario_id and each of `metrics` (a metric of `task`, its vocabulary aggregate over one
    scenario's row of the task's per-scenario view, named as the metric) of the runs `$runs`."""
    values = ", ".join(f'{METRIC_BY_NAME[m].sql} as "{m}"' for m in dict.fromkeys(metrics))
    return (f"select run, scenario_id, {values} from {task.scenario_metrics} where list_contains($runs, run) "
            "group by run, scenario_id")


def worst_metrics(task: Task) -> tuple[str, str]:
    """The worst table's metrics per run: the task's FDE and ADE (its figure_metrics)."""
    ade, fde, _ = task.figure_metrics
    return fde, ade


def _worst_table(con: duckdb.DuckDBPyConnection, config: ReportConfig, focus: str,
                 ids: list[str] | None, task: Task) -> pa.Table:
    """The `focus` run's `worst_rows` worst scenarios by `ranked_by` (of `ids`; None: of all), with city, object
    and trajectory type, one column per run and metric (`worst_metrics`: "fde I", "ade I" of run I)."""
    fde, ade = worst_metrics(task)
    per_run = ", ".join(
        f'max(m."{fde}") filter (where m.run = $run{i}) as "fde {i}", '
        f'max(m."{ade}") filter (where m.run = $run{i}) as "ade {i}"'
        for i in range(len(config.runs))
    )
    params: dict[str, object] = {f"run{i}": run for i, run in enumerate(config.runs)}
    params |= {"focus": focus, "n": config.worst_rows, "runs": list(config.runs), "ids": ids}
    return con.sql(
        f"""
        with scored as ({scenario_values(task, [config.ranked_by, fde, ade])}),
        ranked as (
            select scenario_id, "{config.ranked_by}" as value from scored where run = $focus
            and ($ids is null or scenario_id in (select unnest($ids)))
            order by value desc, scenario_id limit $n
        )
        select r.scenario_id, v.city, v.object_type, v.trajectory_type, {per_run}
        from ranked r join scenario_slices v using (scenario_id)
        join scored m on m.scenario_id = r.scenario_id
        group by r.scenario_id, r.value, v.city, v.object_type, v.trajectory_type
        order by r.value desc, r.scenario_id
        """,
        params=params,
    ).to_arrow_table()


def _gallery_ids(con: duckdb.DuckDBPyConnection, config: ReportConfig, focus: str,
                 ids: list[str] | None, task: Task) -> tuple[list[str], list[str], int]:
    """The worst ids of the `focus` run, a seeded random sample of the other scored ids, and how many there are
    (all of `ids`; None: of all)."""
    chosen = "($ids is null or scenario_id in (select unnest($ids)))"
    worst = [r[0] for r in con.execute(
        f"with scored as ({scenario_values(task, [config.ranked_by])}) "
        f"select scenario_id from scored where run = $run and {chosen} "
        f'order by "{config.ranked_by}" desc, scenario_id limit $n',
        {"run": focus, "runs": [focus], "n": config.gallery_worst, "ids": ids}).fetchall()]
    scored = [r[0] for r in con.execute(
        f"select distinct scenario_id from {task.scenario_metrics} where list_contains($runs, run) and {chosen} "
        "order by scenario_id", {"runs": list(config.runs), "ids": ids}).fetchall()]
    taken = set(worst)
    rest = [i for i in scored if i not in taken]
    sample = random.Random(config.seed).sample(rest, min(config.gallery_sample, len(rest)))
    return worst, sorted(sample), len(scored)


def _mode_errors(con: duckdb.DuckDBPyConnection, ids: list[str], runs: tuple[str, ...],
                 task: Task) -> dict[str, dict[str, list]]:
    """scenario id -> run -> the stored final error (fde_m) of each mode, in mode order; a joint world's: the
    average over the tracks it forecasts (as the task's best world is chosen)."""
    out: dict[str, dict[str, list]] = {}
    for scenario_id, run, fde in con.execute(
            "select scenario_id, run, list(fde order by mode) from (select scenario_id, run, mode, avg(fde_m) as fde "
            f"from {task.predictions_table} where list_contains($ids, scenario_id) and list_contains($runs, run) "
            "group by scenario_id, run, mode) group by scenario_id, run",
            {"ids": ids, "runs": list(runs)}).fetchall():
        out.setdefault(scenario_id, {})[run] = fde
    return out


def drill_ids(data: ReportData) -> list[str]:
    """The drill-down's scenarios: the worst table's first `drill_rows` rows, then the gallery's others."""
    rows = data.worst.column("scenario_id").to_pylist()[:data.config.drill_rows]
    return list(dict.fromkeys([*rows, *(e.scene.scenario_id for e in [*data.worst_gallery, *data.sample_gallery])]))


def _drill(con: duckdb.DuckDBPyConnection, data: ReportData, ranges: StorageRanges | None,
           on_scene: Callable[[], None] | None) -> list[dict[str, object]]:
    """The drill-down's scenes (`drill_ids`) as `drill.scene_json` gives them; the gallery's read once."""
    config = data.config
    ranks = {i: rank for rank, i in enumerate(data.worst.column("scenario_id").to_pylist(), start=1)}
    loaded = {e.scene.scenario_id: e.scene for e in [*data.worst_gallery, *data.sample_gallery]}
    ids = drill_ids(data)
    kinds = {i: (o, t) for i, o, t in con.execute(
        "select scenario_id, object_type, trajectory_type from scenario_slices where list_contains(?, scenario_id)",
        [ids]).fetchall()}
    errors = _mode_errors(con, ids, config.runs, data.task)
    scenes = []
    for scenario_id in ids:
        scene = loaded.get(scenario_id)
        if scene is None:
            scene = load_scene(con, scenario_id, config.runs, ranges, task=data.task)
            if on_scene:
                on_scene()
        object_type, trajectory_type = kinds.get(scenario_id, ("", ""))
        info = SceneInfo(object_type, trajectory_type, ranks.get(scenario_id), errors.get(scenario_id, {}))
        scenes.append(scene_json(scene, info, config.indexed))
    return scenes


def collect(con: duckdb.DuckDBPyConnection, database: str, config: ReportConfig,
            on_scene: Callable[[], None] | None = None, task: Task = TASKS[SINGLE_AGENT]) -> ReportData:
    """Reads the report's data of `config.runs`, runs of `task` (one section of the page, `sections.py`);
    `on_scene()` is called after each gallery or drill-down scene is read."""
    coverage = check_runs(con, list(config.runs), task.name)
    if not any(c.scored for c in coverage):
        raise FmaeError(f"no scored scenario in run(s) {', '.join(config.runs)}: none has ground truth")
    roles = report_roles(con, config)
    ids, scenarios = comparison_scenarios(con, config.runs, task.name, selection=config.selection,
                                          common=config.common, database=database)
    metrics = {}  # with each value's bootstrap interval and (comparable runs) the paired differences to the baseline
    every = compute_slice_intervals(con, list(config.runs), SLICES, config.city_groups, task.name,
                                    baseline=roles.baseline, scenarios=ids)  # the rows read once, one set of bootstrap weights for all slices
    for s in SLICES:
        intervals = every[s]
        if not scenarios.comparable:
            intervals = without_differences(intervals)
        metrics[s] = attach_intervals(compute_metrics(con, list(config.runs), s, config.city_groups, task.name,
                                                      scenarios=ids), intervals, s)
    runs = con.sql("select run, kind, checkpoint_path, created_at, num_scenarios, num_modes from runs "
                   "where list_contains($runs, run) order by list_position($runs, run)",
                   params={"runs": list(config.runs)}).to_arrow_table()
    names = list(dict.fromkeys([*training_runs_of(con, config.runs), *config.train_runs]))
    histories = training_history(con, names) if names else []
    train_runs = con.sql(
        "select name, phase, status, epochs_completed, best_epoch, best_metric_name, best_metric, num_train_scenarios, "
        "num_val_scenarios, device, started_at from train_runs where list_contains($names, name) "
        "order by list_position($names, name)", params={"names": names}).to_arrow_table()
    worst_ids, sample_ids, scored = _gallery_ids(con, config, roles.focus, ids, task)
    data = ReportData(config, database, runs, coverage, metrics, _worst_table(con, config, roles.focus, ids, task),
                      scored, histories, train_runs, roles, scenarios, task)
    types = dict(con.execute("select scenario_id, trajectory_type from scenario_slices where list_contains(?, "
                             "scenario_id)", [worst_ids + sample_ids]).fetchall())
    # lazy: fetch imports torch: only when scenes are drawn
    from fmae_eval.features.fetch import (
        storage_ranges,  # imports torch: only when scenes are drawn
    )

    data.distributions = distributions(con, config.runs, ids, task)
    ranges = storage_ranges(con) if worst_ids or sample_ids or config.drill_rows else None
    for ids, entries, ranked in ((worst_ids, data.worst_gallery, True), (sample_ids, data.sample_gallery, False)):
        for rank, scenario_id in enumerate(ids, start=1):
            scene = load_scene(con, scenario_id, config.runs, ranges, task=task)
            entries.append(GalleryEntry(scene, rank if ranked else None, types.get(scenario_id, "")))
            if on_scene:
                on_scene()
    data.drill = _drill(con, data, ranges, on_scene)
    return data
