"""The report's failure-finding parts (issue 24 #2), as HTML: the run toggles, the worst table's filter,
the distributions section and the drill-down's dialog, which the page's script fills from the embedded
scenes (`fmae_eval.report.drill`)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from html import escape

from fmae_eval.constants import AV2_MISS_THRESHOLD_M
from fmae_eval.report.distributions import (
    CDF_LEVELS,
    MISS_THRESHOLDS_M,
    Distribution,
    distribution_chart,
)
from fmae_eval.tasks import SINGLE_AGENT, TASKS, Task


def swatch(color: str) -> str:
    """A run's colour as a small square."""
    return f'<span class="swatch" style="background:{color}"></span>'


def run_toggles(runs: Sequence[str], colors: Mapping[str, str], where: str,
                indexed: Sequence[str] | None = None, sections: Sequence[Sequence[str]] = ()) -> str:
    """One checkbox per run (data-run: its index in `indexed`, the page's runs; default `runs`); every toggle
    of the page shows or hides that run's paths in the gallery, the drill-down and the distributions, and the
    page keeps them in step. `sections`: each section's runs (the drill-down's toggles: data-section, the
    index of the run's section, so that the dialog shows those of the scene's section alone)."""
    indexed = runs if indexed is None else indexed
    section = {run: i for i, names in enumerate(sections) for run in names}
    boxes = "".join(f'<label{f" data-section={section[run]}" if run in section else ""}><input type="checkbox" '
                    f'class="run-toggle" data-run="{indexed.index(run)}" checked>'
                    f"{swatch(colors[run])}{escape(run)}</label>" for run in runs)
    return (f'<fieldset class="run-toggles" data-where="{escape(where)}"><legend>Show runs</legend>{boxes}'
            "</fieldset>")


def worst_filter(cities: Sequence[str], types: Sequence[str], prefix: str = "") -> str:
    """The worst table's filter: city, object type and a scenario id substring; the count of rows shown (each
    control's id starts with the section's `prefix`)."""
    def options(values: Sequence[str]) -> str:
        return '<option value="">any</option>' + "".join(
            f'<option value="{escape(v)}">{escape(v)}</option>' for v in values)

    p = escape(prefix)
    return (f'<div class="filter" role="search"><label>city <select id="{p}worst-city">'
            f'{options(cities)}</select></label><label>object type <select id="{p}worst-type">{options(types)}'
            f'</select></label><label>scenario id <input type="search" id="{p}worst-id" placeholder="part of an id" '
            f'autocomplete="off" spellcheck="false"></label><span id="{p}worst-count" class="note"></span></div>')


def distributions_section(dists: Sequence[Distribution], runs: Sequence[str], colors: Mapping[str, str],
                          toggles: str, task: Task = TASKS[SINGLE_AGENT], indexed: Sequence[str] | None = None,
                          prefix: str = "") -> str:
    """Each run's per-scenario CDF of its task's rank metric and miss rate against the threshold, with a small
    table of both at the usual thresholds; `indexed`: the page's runs, whose index each line carries."""
    indexed = runs if indexed is None else indexed
    metric, miss = task.rank_metric, task.figure_metrics[2]
    counted = "actors" if task.actor_metrics else "scenarios"
    if not dists:
        return (f'<section id="{prefix}distributions"><h2>Distributions</h2><p class="note">No scored scenario.</p>'
                "</section>")
    counts = sorted({d.count for d in dists})
    n = f"{counts[0]:,} scenarios" if len(counts) == 1 else "each run's own scenarios (" + ", ".join(
        f"{d.run}: {d.count:,}" for d in dists) + ")"
    shown = [t for t in (0.5, 1.0, 2.0, 3.0, 5.0) if t in MISS_THRESHOLDS_M]
    head = "".join(f'<th class="num">MR@{t:g} m</th>' for t in shown)
    rows = "".join(
        f'<tr data-dist="{indexed.index(d.run)}"><td class="run">{swatch(colors[d.run])}{escape(d.run)}</td>'
        + "".join(f'<td class="num" data-value="{d.quantiles[round(q * CDF_LEVELS)]!r}">'
                  f"{d.quantiles[round(q * CDF_LEVELS)]:.2f}</td>" for q in (0.5, 0.9, 0.99))
        + "".join(f'<td class="num" data-value="{d.miss_rates[MISS_THRESHOLDS_M.index(t)]!r}">'
                  f"{d.miss_rates[MISS_THRESHOLDS_M.index(t)]:.3f}</td>" for t in shown) + "</tr>"
        for d in dists)
    table = (f'<div class="scroll"><table class="dist-table"><thead><tr><th>run</th><th class="num">median</th>'
             f'<th class="num">p90</th><th class="num">p99</th>{head}</tr></thead><tbody>{rows}</tbody></table></div>')
    whose = (f"{counted} whose {metric}" if not task.actor_metrics
             else f"{counted} (every scored track, at its scenario's best {task.forecast_word}) whose final error")
    return (f'<section id="{prefix}distributions"><h2>Distributions</h2><p class="note">Per-scenario {metric} '
            f"over {n}, computed in SQL from the stored rows: its CDF (left; the dotted line at the "
            f"{AV2_MISS_THRESHOLD_M:g} m miss threshold) and the miss rate, the share of {whose} exceeds the "
            f"threshold, from 0.5 to 5 m (right; at {AV2_MISS_THRESHOLD_M:g} m it is {miss}). A curve further left "
            "(CDF) or lower (miss rate) is better. Quantiles in metres.</p>"
            f'{toggles}<div class="chart">{distribution_chart(dists, indexed, colors, task)}</div>{table}</section>')


def drill_dialog(runs: Sequence[str], colors: Mapping[str, str], sections: Sequence[Sequence[str]] = ()) -> str:
    """The drill-down's dialog inside the page's overlay (`#lightbox`): filled by the script; `sections`: each
    section's runs (the dialog shows the toggles of the open scene's section)."""
    return ('<div id="lightbox" hidden><div class="drill" role="dialog" aria-modal="true" '
            'aria-labelledby="drill-title"><div class="drill-head"><h2 id="drill-title">Scenario '
            '<code class="sid" id="drill-id"></code></h2><span id="drill-meta" class="note"></span>'
            '<span class="drill-buttons"><button type="button" id="drill-zoom" aria-pressed="false">zoom to the '
            'future</button><button type="button" id="drill-prev">‹ previous</button><button type="button" '
            'id="drill-next">next ›</button><button type="button" id="drill-close">close ✕</button></span></div>'
            f'{run_toggles(runs, colors, "drill", runs, sections if len(sections) > 1 else ())}<div class="drill-body"><div id="drill-scene"></div>'
            '<div id="drill-side"></div></div></div></div>')
