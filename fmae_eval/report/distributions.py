"""Per-run distributions of the report, computed in SQL over the stored per-scenario rows of the compared
scenarios: the CDF of the task's rank metric (`Task.rank_metric`: minFDE6, multi-agent AvgMinFDE6; as
quantiles at fixed levels, so the page's size does not grow with the scenarios) and the miss rate against
the miss threshold, from 0.5 to 5 m; and the inline SVG chart of both.

A miss at threshold t is an actor whose final error exceeds t (strictly, as the task's miss rate at
AV2_MISS_THRESHOLD_M), read from the task's per-actor rows (`Task.actor_metrics`, whose FDE column is
named as the rank metric) or, where the scenario's rows are one actor's, from those: the curve at 2.0 m is
the MR6 (multi-agent: ActorMR6, missed actors over actors) of the overall table.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from html import escape

import duckdb

from fmae_eval.constants import AV2_MISS_THRESHOLD_M
from fmae_eval.tasks import SINGLE_AGENT, TASKS, Task

CDF_LEVELS = 200  # quantiles at 0, 1/200, ..., 1: visually the exact CDF of any number of scenarios
MISS_THRESHOLDS_M: tuple[float, ...] = tuple(0.5 + 0.25 * i for i in range(19))  # 0.5, 0.75, ..., 5.0
DISTRIBUTION_METRIC = TASKS[SINGLE_AGENT].rank_metric  # the single-agent task's; a task's own: its rank_metric


@dataclass(frozen=True)
class Distribution:
    """One run's rank metric (minFDE6; multi-agent AvgMinFDE6) over the compared scenarios: how many, its
    quantiles at levels i / CDF_LEVELS (i = 0..CDF_LEVELS) in metres, and its miss rate (of its actors) at
    each of MISS_THRESHOLDS_M."""
    run: str
    count: int
    quantiles: tuple[float, ...]
    miss_rates: tuple[float, ...]


def distributions(con: duckdb.DuckDBPyConnection, runs: Sequence[str],
                  ids: Sequence[str] | None, task: Task = TASKS[SINGLE_AGENT]) -> list[Distribution]:
    """Each of `runs` (runs of `task`, in that order; a run without a scored scenario left out) on the
    scenarios `ids` (None: each run on all it scored)."""
    metric = task.rank_metric
    params: dict[str, object] = {"runs": list(runs), "ids": None if ids is None else list(ids),
                                 "levels": [i / CDF_LEVELS for i in range(CDF_LEVELS + 1)],
                                 "thresholds": list(MISS_THRESHOLDS_M)}
    rows = con.execute(
        f"""
        with chosen as (
            select run, "{metric}" as fde from {task.scenario_metrics}
            where list_contains($runs, run) and ($ids is null or scenario_id in (select unnest($ids)))
        ), actors as (
            select run, "{metric}" as fde from {task.actor_metrics or task.scenario_metrics}
            where list_contains($runs, run) and ($ids is null or scenario_id in (select unnest($ids)))
        ), misses as (
            select c.run, t.threshold, avg((c.fde > t.threshold)::double) as miss_rate
            from actors c, (select unnest($thresholds) as threshold) t
            group by c.run, t.threshold
        ), quantiles as (
            select run, count(*) as n, quantile_cont(fde, $levels) as q from chosen group by run
        )
        select q.run, q.n, q.q, list(m.miss_rate order by m.threshold) as miss
        from quantiles q join misses m using (run)
        group by q.run, q.n, q.q
        """,
        params,
    ).fetchall()
    by_run = {r[0]: Distribution(r[0], int(r[1]), tuple(float(v) for v in r[2]), tuple(float(v) for v in r[3]))
              for r in rows}
    return [by_run[run] for run in runs if run in by_run]


# The chart: two panels side by side, hand-written SVG (one path per run, data-run its index for the toggles).
PANEL_W, PANEL_H = 420, 280
MARGIN = {"left": 52, "right": 14, "top": 26, "bottom": 40}
FDE_TICKS_M = (1, 2, 5, 10, 20, 50, 100)


def _nice_max(value: float) -> float:
    """The smallest 1/2/5 x 10^k at or above `value` (at least 1)."""
    if not math.isfinite(value) or value <= 1:
        return 1.0
    power = 10 ** math.floor(math.log10(value))
    return next(s * power for s in (1, 2, 5, 10) if s * power >= value)


def _ticks(top: float) -> list[float]:
    step = top / 5
    return [round(step * i, 6) for i in range(6)]


def _panel(x0: int, title: str, x_label: str, y_label: str, x_max: float, y_max: float,
           lines: Sequence[tuple[int, str, str, list[tuple[float, float]]]], x_ticks: Sequence[float],
           y_ticks: Sequence[float], marker_x: float | None = None) -> str:
    """One panel at horizontal offset `x0`: frame, ticks, labels and `lines` (run index, run, colour, points)."""
    left, top = x0 + MARGIN["left"], MARGIN["top"]
    width = PANEL_W - MARGIN["left"] - MARGIN["right"]
    height = PANEL_H - MARGIN["top"] - MARGIN["bottom"]

    def sx(x: float) -> float:
        return left + width * min(max(x / x_max, 0.0), 1.0)

    def sy(y: float) -> float:
        return top + height * (1 - min(max(y / y_max, 0.0), 1.0))

    out = [f'<text x="{left}" y="{top - 10}" class="title">{escape(title)}</text>',
           f'<rect x="{left}" y="{top}" width="{width}" height="{height}" class="frame"/>']
    for t in x_ticks:
        out.append(f'<line x1="{sx(t):.1f}" x2="{sx(t):.1f}" y1="{top}" y2="{top + height}" class="grid"/>'
                   f'<text x="{sx(t):.1f}" y="{top + height + 14}" class="tick" text-anchor="middle">{t:g}</text>')
    for t in y_ticks:
        out.append(f'<line x1="{left}" x2="{left + width}" y1="{sy(t):.1f}" y2="{sy(t):.1f}" class="grid"/>'
                   f'<text x="{left - 5}" y="{sy(t) + 4:.1f}" class="tick" text-anchor="end">{t:g}</text>')
    if marker_x is not None:
        out.append(f'<line x1="{sx(marker_x):.1f}" x2="{sx(marker_x):.1f}" y1="{top}" y2="{top + height}" '
                   'class="marker"/>')
    out.append(f'<text x="{left + width / 2}" y="{PANEL_H - 6}" class="label" text-anchor="middle">'
               f"{escape(x_label)}</text>")
    out.append(f'<text transform="translate({x0 + 14} {top + height / 2}) rotate(-90)" class="label" '
               f'text-anchor="middle">{escape(y_label)}</text>')
    for index, run, color, points in lines:
        d = " ".join(f"{'M' if i == 0 else 'L'}{sx(x):.1f},{sy(y):.1f}" for i, (x, y) in enumerate(points))
        out.append(f'<path d="{d}" stroke="{color}" class="line" data-run="{index}" data-name="{escape(run)}">'
                   f"<title>{escape(run)}</title></path>")
    return "".join(out)


def miss_label(task: Task) -> str:
    """What the miss-rate curve counts: the scenarios over the threshold, or the actors (a task with per-actor
    rows, Task.actor_metrics)."""
    return "share of actors with FDE over it" if task.actor_metrics else f"share with {task.rank_metric} over it"


def distribution_chart(dists: Sequence[Distribution], runs: Sequence[str], colors: Mapping[str, str],
                       task: Task = TASKS[SINGLE_AGENT]) -> str:
    """The inline SVG: the CDF of the task's rank metric (left, x to the 99th percentile's 1/2/5 x 10^k, at
    most 100 m; a longer tail is cut at the edge) and the miss rate against the threshold (right), one line per run in
    its colour; `runs` gives each run's index (data-run)."""
    if not dists:
        return ""
    p99 = max(d.quantiles[round(0.99 * CDF_LEVELS)] for d in dists)
    x_max = min(_nice_max(p99), 100.0)
    levels = [i / CDF_LEVELS for i in range(CDF_LEVELS + 1)]
    cdf = [(runs.index(d.run), d.run, colors[d.run], [(q, level) for q, level in zip(d.quantiles, levels)])
           for d in dists]
    miss = [(runs.index(d.run), d.run, colors[d.run], list(zip(MISS_THRESHOLDS_M, d.miss_rates))) for d in dists]
    y = [0, 0.2, 0.4, 0.6, 0.8, 1]
    metric = task.rank_metric
    left = _panel(0, f"CDF of per-scenario {metric}", f"{metric} (m)",
                  "share of scenarios at or below", x_max, 1.0, cdf, _ticks(x_max), y,
                  marker_x=AV2_MISS_THRESHOLD_M)
    right = _panel(PANEL_W, "miss rate against the threshold", "miss threshold (m)",
                   miss_label(task), 5.0, 1.0, miss, [0.5, 1, 2, 3, 4, 5], y,
                   marker_x=AV2_MISS_THRESHOLD_M)
    return (f'<svg class="dist" viewBox="0 0 {2 * PANEL_W} {PANEL_H}" width="{2 * PANEL_W}" height="{PANEL_H}" '
            f'xmlns="http://www.w3.org/2000/svg" role="img" aria-label="distributions of {metric}">'
            f"{left}{right}</svg>")
