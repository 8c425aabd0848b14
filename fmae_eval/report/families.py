"""The metric families beyond the leaderboard in the report (`fmae report --metrics FAMILIES --k --horizons
--miss-threshold`, docs/report.md "Metric families"): what `fmae metrics --metrics ...` computes, read through
the report's connection, and its section of the page.

The runs are grouped by their task (as the runs table records it). Each task's runs get the chosen families
that score the task (`MetricFamily.tasks`); a family of another task is left out of them with a note, never
an error. Each family is shown as the report's slices are: per slice one pivot table per metric (slice values
as rows, runs as columns), each value with its bootstrap interval where the metric has one
(`intervals.has_interval`) and the paired difference to the baseline run; the calibration family adds the
reliability diagrams `fmae viz reliability` draws (right = the best mode, and right = a hit), inline SVG.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from html import escape

import duckdb
import pyarrow as pa

from fmae_eval.intervals import has_interval
from fmae_eval.metrics import (
    RELIABILITY_RIGHT,
    SLICES,
    attach_intervals,
    comparison_scenarios,
    compute_metrics,
    compute_reliability,
    compute_slice_intervals,
    runs_task,
    without_differences,
)
from fmae_eval.report.collect import ReportConfig
from fmae_eval.report.render import _svg, pivot_table
from fmae_eval.tasks import TASKS, Task
from fmae_eval.vocabulary import (
    LEADERBOARD,
    METRIC_FAMILY_BY_NAME,
    SLICE_BY_NAME,
    Metric,
    MetricChoice,
    MetricFamily,
)


def restrict(choice: MetricChoice, task: str) -> tuple[MetricChoice, tuple[str, ...]]:
    """`choice` without the families that do not score `task` (`MetricFamily.tasks`), and their names. A name
    that is no family stays, so that `MetricChoice.check` names it."""
    def scores(name: str) -> bool:
        family = METRIC_FAMILY_BY_NAME.get(name)
        return family is None or not family.tasks or task in family.tasks

    kept = tuple(n for n in choice.families if scores(n))
    left = tuple(n for n in choice.families if not scores(n))
    return replace(choice, families=kept or (LEADERBOARD,)), left


def check_choice(choice: MetricChoice) -> None:
    """FmaeError (one line, naming the option) for a family name, K, horizon or threshold `fmae metrics` would
    refuse; a family of another task than the runs' is no error here (the report leaves it out, with a note)."""
    if not choice.families:
        choice.check(next(iter(TASKS)))  # raises: name at least one family
    for task in TASKS:
        restricted, _ = restrict(choice, task)
        restricted.check(task)


def family_metrics(choice: MetricChoice, family: str, task: str) -> tuple[Metric, ...]:
    """The metrics of `choice` (for `task`) that belong to `family`, in `choice`'s column order: a family's own
    metrics without those another chosen family shows already (the leaderboard's brier_minFDE6)."""
    others = {m.name for m in replace(choice, families=tuple(f for f in choice.families if f != family)).metrics(task)}
    return tuple(m for m in choice.metrics(task) if m.name not in others)


@dataclass
class TaskFamilies:
    """The families of one task's runs: `choice` (the chosen families that score the task; `left_out` those that
    do not), `tables` (slice name -> compute_metrics of `choice` with its intervals attached; empty when no
    family beyond the leaderboard scores the task), the slices they are cut by (`skipped`: the per-actor slices
    of a task with per-actor rows, by which no family but the leaderboard is cut), the run `baseline` of the
    differences, whether the runs are `comparable`, and `reliability` (RELIABILITY_RIGHT -> compute_reliability's
    table) when calibration is chosen."""

    task: Task
    runs: tuple[str, ...]
    baseline: str
    comparable: bool
    choice: MetricChoice
    left_out: tuple[str, ...]
    slices: tuple[str, ...]
    skipped: tuple[str, ...] = ()
    tables: dict[str, pa.Table] = field(default_factory=dict)
    reliability: dict[str, pa.Table] = field(default_factory=dict)

    @property
    def families(self) -> tuple[MetricFamily, ...]:
        """The families shown for these runs: the chosen ones beyond the leaderboard that score the task."""
        return tuple(METRIC_FAMILY_BY_NAME[n] for n in self.choice.families if n != LEADERBOARD)

    def notes(self) -> list[str]:
        """What is said of these runs' families: those left out, and the slices not cut."""
        runs = ", ".join(self.runs)
        found = []
        for name in self.left_out:
            tasks = " and ".join(METRIC_FAMILY_BY_NAME[name].tasks)
            found.append(f"note: the {name} family scores {tasks} runs only: left out of the {self.task.name} "
                         f"runs ({runs})")
        if self.skipped and self.families:
            found.append(f"note: the {self.task.name} runs' families are per scenario: not cut by "
                         f"{', '.join(self.skipped)} (the leaderboard's tables are)")
        return found


@dataclass(frozen=True)
class ReportFamilies:
    """The report's families: the `choice` given (--metrics, --k, --horizons, --miss-threshold) and each task's."""

    choice: MetricChoice
    tasks: tuple[TaskFamilies, ...]

    def notes(self) -> list[str]:
        """What is said of the families on stderr and in the page."""
        return [line for t in self.tasks for line in t.notes()]


def collect_families(con: duckdb.DuckDBPyConnection, config: ReportConfig, baseline: str, database: str,
                     on_step: Callable[[], None] | None = None) -> ReportFamilies | None:
    """The families `config.choice` asks for (None when it asks for the leaderboard alone, as without --metrics),
    computed as `fmae metrics` computes them: per task of the runs, over the scenarios `comparison_scenarios`
    gives them (`config.selection`, `config.common`), differences to `baseline` (else the task's first run).
    `on_step()` after each slice."""
    choice = config.choice
    if choice is None or choice.only_leaderboard:
        return None
    groups: dict[str, list[str]] = {}
    for run in config.runs:
        groups.setdefault(runs_task(con, [run]).name, []).append(run)
    found = []
    for name, runs in groups.items():
        task = TASKS[name]
        restricted, left = restrict(choice, name)
        restricted.check(name)
        ids, coverage = comparison_scenarios(con, runs, name, config.selection, common=config.common,
                                             database=database)
        by_actor = tuple(s for s in SLICES if SLICE_BY_NAME[s].per_actor and task.actor_metrics)
        slices = tuple(s for s in SLICES if s not in by_actor)
        chosen = TaskFamilies(task, tuple(runs), baseline if baseline in runs else runs[0], coverage.comparable,
                              restricted, left, slices, by_actor)
        if chosen.families:
            every = compute_slice_intervals(con, runs, slices, config.city_groups, name, baseline=chosen.baseline,
                                            scenarios=ids, choice=restricted)
            for s in slices:
                intervals = every[s] if chosen.comparable else without_differences(every[s])
                chosen.tables[s] = attach_intervals(compute_metrics(con, runs, s, config.city_groups, name,
                                                                    scenarios=ids, choice=restricted), intervals, s)
                if on_step is not None:
                    on_step()
        if "calibration" in restricted.families:
            for right in RELIABILITY_RIGHT:
                chosen.reliability[right] = compute_reliability(con, runs, name, right=right,
                                                                miss_threshold_m=restricted.miss_threshold_m,
                                                                scenarios=ids)
        found.append(chosen)
    return ReportFamilies(choice, tuple(found))


def _sentence(note: str) -> str:
    """A stderr note ("note: the ...") as a sentence of the page."""
    text = note.removeprefix("note: ")
    return text[:1].upper() + text[1:] + "."


def _options(choice: MetricChoice) -> str:
    """The `fmae metrics` options that give the same numbers as the report's families."""
    return (f"--metrics {','.join(choice.families)} --k {','.join(map(str, choice.ks))} "
            f"--horizons {','.join(f'{s:g}' for s in choice.horizons_s)} --miss-threshold {choice.miss_threshold_m:g}")


def _reliability(chosen: TaskFamilies, colors: Mapping[str, str]) -> str:
    """The calibration family's reliability diagrams (right = the best mode, right = a hit) as inline SVG."""
    from fmae_eval.viz.charts import (  # lazy: matplotlib, through the figures: only when a report is written
        reliability_chart,
        reliability_words,
    )
    from fmae_eval.viz.output import (
        figure_bytes,  # lazy: matplotlib, through the figures: only when a report is written
    )

    note = "" if chosen.comparable else "each run on its own scenarios: not comparable"
    charts = []
    for right, table in chosen.reliability.items():
        if table.num_rows == 0:
            continue
        words = reliability_words(right, chosen.choice.miss_threshold_m)
        svg = figure_bytes(reliability_chart(table, list(chosen.runs), colors, right=words, note=note), "svg")
        charts.append(f'<figure class="reliability" data-right="{right}">'
                      f'{_svg(svg, f"reliability-{chosen.task.name}-{right}")}'
                      f"<figcaption>right = {escape(words)}</figcaption></figure>")
    return (f'<h4>Reliability of the {escape(chosen.task.forecast_word)} probabilities</h4><p class="note">As '
            "<code>fmae viz reliability</code> draws it: per run the share right against the mean probability of "
            "each non-empty bin (10 bins of equal width), the diagonal of perfect calibration, each run's ECE in "
            "the legend; below, the share of the run's modes in each bin.</p>"
            f'<div class="chart reliability">{"".join(charts)}</div>')


def _family(chosen: TaskFamilies, family: MetricFamily, colors: Mapping[str, str],
            city_groups: Sequence[tuple[str, Sequence[str]]], prefix: str) -> str:
    """One family of one task's runs: its metric buttons, and per slice one pivot table per metric."""
    metrics = family_metrics(chosen.choice, family.name, chosen.task.name)
    group = f"{chosen.task.name}:{family.name}"
    tabs = "".join(f'<button type="button" class="metric-tab" data-group="{escape(group)}" '
                   f'data-metric="{escape(m.name)}" aria-pressed="{"true" if i == 0 else "false"}">'
                   f"{escape(m.name)}</button>" for i, m in enumerate(metrics))
    groups = "; ".join(f"{name} = {', '.join(cities)}" for name, cities in city_groups)
    parts = []
    for s in chosen.slices:
        note = SLICE_BY_NAME[s].note.format(groups=groups)
        views = "".join(
            f'<div class="pivot-view" data-group="{escape(group)}" data-metric="{escape(m.name)}"'
            f'{"" if i == 0 else " hidden"}>'
            + pivot_table(chosen.tables[s], s, m.name, chosen.runs, chosen.baseline, colors, chosen.comparable,
                          caption=m.caption, better=m.better, family=family.name) + "</div>"
            for i, m in enumerate(metrics))
        body = (f'<p class="note">{escape(note)}</p>' if note else "") + views
        title = escape(SLICE_BY_NAME[s].title)
        # the overall tables open, every other slice folded under its title (the page stays short)
        parts.append(f'<h4>{title}</h4>{body}' if s == "overall" else
                     f'<details class="family-slice" data-slice="{s}"><summary>{title}</summary>{body}</details>')
    without = [m.name for m in metrics if not has_interval(m)]
    plain = (f' {", ".join(without)} {"has" if len(without) == 1 else "have"} no bootstrap interval (not a mean over '
             "scenarios): the value and its plain difference, never coloured.") if without else ""
    reliability = _reliability(chosen, colors) if chosen.reliability and family.name == "calibration" else ""
    return (f'<section class="family" id="family-{prefix}{escape(family.name)}" data-family="{escape(family.name)}">'
            f"<h3>{escape(family.name)}</h3><p class=\"note\">{escape(family.help)}.{escape(plain)}</p>"
            f'<div class="metric-tabs" role="group" aria-label="{escape(family.name)} metric shown">{tabs}</div>'
            f'{"".join(parts)}{reliability}</section>')


def families_section(families: ReportFamilies, colors: Mapping[str, str],
                     city_groups: Sequence[tuple[str, Sequence[str]]]) -> str:
    """The page's "Metric families" section (id families): per task of the runs its notes, then each family."""
    several = len(families.tasks) > 1
    body = []
    for chosen in families.tasks:
        prefix = f"{chosen.task.name}-" if several else ""
        heading = f"<h3>{escape(chosen.task.name)} runs: {escape(', '.join(chosen.runs))}</h3>" if several else ""
        notes = "".join(f'<p class="note left-out">{escape(_sentence(n))}</p>' for n in chosen.notes())
        if not chosen.families:
            notes += (f'<p class="note">No family chosen scores the {escape(chosen.task.name)} task: nothing beyond '
                      "the leaderboard's tables above.</p>")
        body.append(heading + notes + "".join(_family(chosen, f, colors, city_groups, prefix)
                                              for f in chosen.families))
    return (f'<section id="families"><h2>Metric families</h2><p class="note">The families chosen with '
            f"<code>{escape(_options(families.choice))}</code>: the numbers of <code>fmae metrics</code> with these "
            "options and <code>--by SLICE</code>, over the same scenarios as the tables above, each value ± half its "
            "95% bootstrap interval where the metric has one and, under the other runs, its paired difference to "
            "the baseline. A metric's button shows its tables in every slice of its family; the slices other than "
            "overall are folded under their titles.</p>"
            f'{"".join(body)}</section>')
