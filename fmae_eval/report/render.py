"""The report's HTML: one self-contained page (styles, script and figures inline; a content
security policy forbids loading anything else), every piece of data escaped.

Metric cells carry the exact value in ``data-value`` and show it to 3 decimals; a cell of a run other
than the baseline (`ReportRoles`) adds its difference to the baseline's on the same slice value with its
paired bootstrap interval (green when lower and the interval excludes 0); each value shows ± half its
interval. Each slice has one pivot table per metric (slice values as rows, runs as columns; one shown at a
time, a click on a metric's button switches every section) and, folded, the same numbers one row per run
and value.
"""

from __future__ import annotations

import base64
import datetime as dt
import hashlib
import math
import re
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from html import escape
from importlib import resources

import pyarrow as pa

from fmae_eval.defaults import BOOTSTRAP_CONFIDENCE, BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED, MIN_INTERVAL_SCENARIOS
from fmae_eval.metrics import METRIC_COLUMNS, SLICES
from fmae_eval.report.collect import GalleryEntry, ReportData, ReportRoles, worst_metrics
from fmae_eval.report.drill import DrillSection, page_data
from fmae_eval.report.finding import distributions_section, drill_dialog, run_toggles, swatch, worst_filter
from fmae_eval.report.layers import Layers
from fmae_eval.tasks import SINGLE_AGENT, Task
from fmae_eval.version import __version__
from fmae_eval.viz.colors import colors_in_order
from fmae_eval.viz.output import AGENT_COLOR, HISTORY_COLOR, TRUTH_COLOR
from fmae_eval.vocabulary import METRIC_BY_NAME, TABLE_CAPTIONS, metric_names
from fmae_eval.vocabulary import SLICES as VOCABULARY_SLICES

CSP_BASE = "default-src 'none'; img-src data:; style-src 'unsafe-inline'"


def content_security_policy(script: str) -> str:
    """The page's policy: nothing loaded from elsewhere, and only `script`, the page's one script, may
    run (its sha256 in script-src, not 'unsafe-inline': a script injected into the page would not)."""
    digest = base64.b64encode(hashlib.sha256(script.encode("utf-8")).digest()).decode("ascii")
    return f"{CSP_BASE}; script-src 'sha256-{digest}'"
SLICE_TITLES = {s.name: s.title for s in VOCABULARY_SLICES}
SLICE_NOTES = {s.name: s.note for s in VOCABULARY_SLICES if s.note}
METRIC_NOTES = ("minADE/minFDE: average/final displacement error in metres of the best of K modes (K=6: the "
                "mode with the smallest FDE; K=1: the most probable mode); MR: share of scenarios whose FDE "
                "exceeds 2 m; brier_minFDE6 adds (1 - p)² of the K=6 mode. Lower is better everywhere.")
TASK_NOTES = {SINGLE_AGENT: METRIC_NOTES}
"""A task's note on its metrics, where it has one beyond its `fmae metrics` table caption."""


def metric_notes(task: Task) -> str:
    """What the task's metrics are, in words (the runs section's note)."""
    return TASK_NOTES.get(task.name) or f"{TABLE_CAPTIONS[task.name][:1].upper()}{TABLE_CAPTIONS[task.name][1:]}. " \
        "Lower is better everywhere."


INTERVAL_NOTE = (f"± is half a value's {BOOTSTRAP_CONFIDENCE:.0%} confidence interval (Poisson percentile bootstrap over "
                 f"the scenarios, {BOOTSTRAP_RESAMPLES} resamples, seed {BOOTSTRAP_SEED}); a difference shows its paired "
                 "interval (each scenario weighted the same for both runs), marked * and coloured only where it excludes 0; "
                 f"† marks slice values of fewer than {MIN_INTERVAL_SCENARIOS} scenarios, too small to colour.")


def _asset(name: str) -> str:
    return resources.files("fmae_eval.report").joinpath(name).read_text(encoding="utf-8")


def _fmt(value: object) -> str:
    if value is None:
        return "–"
    if isinstance(value, float):
        return "–" if not math.isfinite(value) else f"{value:.3f}"
    if isinstance(value, int):
        return f"{value:,}"
    if isinstance(value, dt.datetime):
        return value.strftime("%Y-%m-%d %H:%M")
    return str(value)


def _num(value: float | int | None, extra: str = "", metric: str | None = None, best: bool = False,
         attrs: str = "") -> str:
    """A numeric cell: the exact value in data-value (what sorting and tests read), 3 decimals shown; `attrs`
    more attributes, escaped."""
    attrs += "" if value is None else f' data-value="{value!r}"'
    attrs += "" if metric is None else f' data-metric="{metric}"'
    return f'<td class="num{" best" if best else ""}"{attrs}><span class="v">{escape(_fmt(value))}</span>{extra}</td>'


def _delta(value: float, base: float | None, interval: tuple[float | None, float | None, float | None] | None = None,
           small: bool = False, baseline: str = "the first run", better: str = "lower") -> str:
    """The difference to the `baseline` run's `base`; with `interval` (the paired difference and its bounds) that
    interval too, coloured only where it excludes 0 and the slice value is not `small`. `better`: the metric's
    direction (`Metric.better`: "lower", "higher", or "" for neither, never coloured)."""
    if base is None or value is None:
        return ""
    d = value - base
    sign = {"lower": 1, "higher": -1}.get(better, 0)  # a difference of this sign times d < 0 is better
    kind = "same" if d == 0 else "unsure" if not sign else "better" if sign * d < 0 else "worse"
    bounds = ""
    if interval is not None and interval[0] is not None:
        d, lo, hi = interval
        assert d is not None
        sure = lo is not None and hi is not None and (lo > 0 or hi < 0)
        kind = (("better" if sign * d < 0 else "worse") if sure and not small and sign else
                "same" if d == 0 else "unsure")
        if lo is not None and hi is not None:
            bounds = (f' <span class="ci" title="{BOOTSTRAP_CONFIDENCE:.0%} paired bootstrap interval of the '
                      f'difference">[{lo:+.3f}, {hi:+.3f}]{"*" if sure else ""}</span>')
    return (f'<span class="delta {kind}"><span title="difference to {escape(baseline)}">{d:+.3f}</span>{bounds}'
            "</span>")


def _spread(lo: float | None, hi: float | None) -> str:
    """± half a value's interval (the interval itself in the title)."""
    if lo is None or hi is None:
        return ""
    return (f' <span class="ci" title="{BOOTSTRAP_CONFIDENCE:.0%} bootstrap interval [{lo:.3f}, {hi:.3f}]">'
            f"±{(hi - lo) / 2:.3f}</span>")


def _table(head: Sequence[str], rows: Iterable[str], cls: str = "", caption: str = "",
           numeric: Sequence[bool] = (), attrs: str = "", markup: bool = False) -> str:
    """A sortable table; `markup`: the `head` strings are HTML already (escaped by the caller)."""
    ths = "".join(
        f'<th scope="col"{" class=num" if i < len(numeric) and numeric[i] else ""}>'
        f'<button type="button">{h if markup else escape(h)}</button></th>' for i, h in enumerate(head))
    cap = f"<caption>{escape(caption)}</caption>" if caption else ""
    return (f'<div class="scroll"><table class="sortable {cls}"{attrs}>{cap}<thead><tr>{ths}</tr></thead>'
            f"<tbody>{''.join(rows)}</tbody></table></div>")


def metric_table(result: pa.Table, slice_name: str, runs: Sequence[str],
                 colors: Mapping[str, str] | None = None, differences: bool = True,
                 baseline: str | None = None, metrics: Sequence[str] = METRIC_COLUMNS) -> str:
    """One row per slice value and run: count and `metrics` (the runs' task's; default the single-agent
    METRIC_COLUMNS), differences to `baseline` (default: the
    first run; none without `differences`: runs scored each on its own scenarios are not comparable);
    `colors` each run's swatch (default: the palette in `runs` order)."""
    colors = colors if colors is not None else colors_in_order(runs)
    baseline = runs[0] if baseline is None else baseline
    rows = result.to_pylist()
    key = (lambda r: "all") if slice_name == "overall" else (lambda r: r[slice_name])
    first = {key(r): r for r in rows if r["run"] == baseline}
    best: dict[tuple[object, str], float] = {}
    for r in rows:
        for m in metrics:
            best[(key(r), m)] = min(best.get((key(r), m), math.inf), r[m])
    out = []
    for r in rows:
        base = first.get(key(r)) if r["run"] != baseline and differences else None
        cells = [] if slice_name == "overall" else [f"<td>{escape(str(key(r)))}</td>"]
        cells += [f'<td class="run">{_swatch(colors[r["run"]])}{escape(r["run"])}</td>',
                  _num(r["count"], metric="count")]
        small = f"{metrics[0]}_lo" in r and (r["count"] < MIN_INTERVAL_SCENARIOS or (
            base is not None and (r.get("paired") or 0) < MIN_INTERVAL_SCENARIOS))
        for m in metrics:
            interval = (r.get(f"{m}_diff"), r.get(f"{m}_diff_lo"), r.get(f"{m}_diff_hi")) if base is not None else None
            extra = _spread(r.get(f"{m}_lo"), r.get(f"{m}_hi"))
            extra += _delta(r[m], None if base is None else base[m], interval, small, baseline)
            cells.append(_num(r[m], extra=extra, metric=m, best=len(runs) > 1 and r[m] == best[(key(r), m)]))
        if small:
            cells[-1 - len(metrics)] = _num(r["count"], extra=' <span class="ci" title="under '
                                                   f'{MIN_INTERVAL_SCENARIOS} scenarios: too small">†</span>',
                                                   metric="count")
        out.append(f'<tr data-run="{escape(r["run"])}" data-key="{escape(str(key(r)))}">{"".join(cells)}</tr>')
    head = ([] if slice_name == "overall" else [slice_name]) + ["run", "count", *metrics]
    numeric = ([] if slice_name == "overall" else [False]) + [False] + [True] * (1 + len(metrics))
    return _table(head, out, cls="metrics", numeric=numeric, attrs=f' data-slice="{slice_name}"')


SMALL_MARK = f' <span class="ci" title="under {MIN_INTERVAL_SCENARIOS} scenarios: too small">†</span>'


def pivot_table(result: pa.Table, slice_name: str, metric: str, runs: Sequence[str], baseline: str | None = None,
                colors: Mapping[str, str] | None = None, differences: bool = True, *, caption: str | None = None,
                better: str = "lower", family: str | None = None) -> str:
    """`metric` pivoted: one row per slice value (with its scenario count), one column per run (the baseline's
    first, then the others in `runs` order), each cell the value ± half its interval and, for a run other than
    `baseline` (default: the first run), its paired difference to the baseline's value with that interval (none without `differences`),
    coloured only where it excludes 0 and the slice value holds MIN_INTERVAL_SCENARIOS scenarios (†
    marks those with fewer); the lowest of a row in bold. A run's cell carries data-run, data-key (the
    slice value) and data-metric; `colors` each run's swatch (default: the palette in `runs` order).
    A metric beyond the leaderboard (report/families.py) gives its `caption` (default: METRIC_BY_NAME's),
    its direction `better` (`Metric.better`: the highest of a row in bold for "higher", none for "") and its
    `family` (the table's data-family)."""
    colors = colors if colors is not None else colors_in_order(runs)
    baseline = runs[0] if baseline is None else baseline
    runs = [baseline, *(run for run in runs if run != baseline)]
    rows = result.to_pylist()
    key = (lambda r: "all") if slice_name == "overall" else (lambda r: r[slice_name])
    by = {(str(key(r)), r["run"]): r for r in rows}
    out = []
    for k in dict.fromkeys(str(key(r)) for r in rows):
        present = [by[(k, run)] for run in runs if (k, run) in by]
        counts = [r["count"] for r in present]
        count = by[(k, baseline)]["count"] if (k, baseline) in by else max(counts)
        intervals = f"{metric}_lo" in present[0]
        values = [r[metric] for r in present if r[metric] is not None]
        lowest = (max(values) if better == "higher" else min(values)) if values and better else None
        base = by.get((k, baseline)) if differences else None
        cells = [] if slice_name == "overall" else [f"<td>{escape(k)}</td>"]
        cells.append(_num(count, extra=SMALL_MARK if intervals and min(counts) < MIN_INTERVAL_SCENARIOS else "",
                          metric="count"))
        for run in runs:
            r = by.get((k, run))
            where = f' data-run="{escape(run)}" data-key="{escape(k)}"'
            if r is None:
                cells.append(f'<td class="num"{where}><span class="v">–</span></td>')
                continue
            against = base if run != baseline else None
            small = intervals and (r["count"] < MIN_INTERVAL_SCENARIOS or (
                against is not None and (r.get("paired") or 0) < MIN_INTERVAL_SCENARIOS))
            interval = ((r.get(f"{metric}_diff"), r.get(f"{metric}_diff_lo"), r.get(f"{metric}_diff_hi"))
                        if against is not None else None)
            extra = _spread(r.get(f"{metric}_lo"), r.get(f"{metric}_hi"))
            if r["count"] != count:
                extra += f' <span class="ci" title="scenarios of this run">n={r["count"]:,}</span>'
            # a metric without an interval (ECE, mAP): its plain difference, never coloured
            extra += _delta(r[metric], None if against is None else against[metric], interval, small, baseline,
                            better if intervals else "")
            cells.append(_num(r[metric], extra=extra, metric=metric, attrs=where,
                              best=len(present) > 1 and r[metric] is not None and r[metric] == lowest))
        out.append(f'<tr data-key="{escape(k)}">{"".join(cells)}</tr>')
    head = [] if slice_name == "overall" else [escape(slice_name)]
    head += ["scenarios"] + [f'{_swatch(colors[run])}{escape(run)}'
                             f'{" <span class=role>baseline</span>" if run == baseline else ""}' for run in runs]
    numeric = ([] if slice_name == "overall" else [False]) + [True] * (1 + len(runs))
    if caption is None:
        caption = METRIC_BY_NAME[metric].caption if metric in METRIC_BY_NAME else metric
    grouped = "" if family is None else f' data-family="{escape(family)}"'
    return _table(head, out, cls="pivot", caption=caption, numeric=numeric, markup=True,
                  attrs=f' data-slice="{slice_name}" data-metric="{escape(metric)}"{grouped}')


def _svg(data: bytes, prefix: str) -> str:
    """An SVG file as inline markup: no XML prolog, doctype or metadata, its ids prefixed so that
    several charts in one page never share one (matplotlib names clip paths and markers by content)."""
    text = data.decode("utf-8")
    text = re.sub(r"<metadata>.*?</metadata>", "", text[text.index("<svg"):], flags=re.DOTALL)
    text = re.sub(r'\bid="([^"]+)"', rf'id="{prefix}-\1"', text)
    text = re.sub(r'((?:xlink:)?href)="#([^"]+)"', rf'\1="#{prefix}-\2"', text)
    return re.sub(r"url\(#([^)]+)\)", rf"url(#{prefix}-\1)", text)


def _png_uri(data: bytes) -> str:
    return f"data:image/png;base64,{base64.b64encode(data).decode()}"


def _png(data: bytes, alt: str) -> str:
    return f'<img src="{_png_uri(data)}" alt="{escape(alt)}">'


def _runs_section(data: ReportData, colors: Mapping[str, str]) -> str:
    coverage = {c.run: c for c in data.coverage}
    rows = []
    for r in data.runs.to_pylist():
        c = coverage[r["run"]]
        rows.append(f'<tr><td class="run">{_swatch(colors[r["run"]])}{escape(r["run"])}</td><td>{escape(r["kind"])}</td>'
                    f'{_num(c.predicted)}{_num(c.scored)}{_num(r["num_modes"])}'
                    f'<td class="path">{escape(r["checkpoint_path"] or "–")}</td><td>{escape(_fmt(r["created_at"]))}</td></tr>')
    head = ["run", "kind", "scenarios forecast", "scored (with ground truth)", "modes", "checkpoint or file", "created"]
    return _table(head, rows, numeric=[False, False, True, True, True, False, False])


def _comparable(data: ReportData) -> bool:
    return data.scenarios is None or data.scenarios.comparable


def _scenarios_note(data: ReportData) -> str:
    """The coverage notes (the lines `fmae metrics` prints on stderr) as the runs section's paragraph."""
    notes = [] if data.scenarios is None else [n.removeprefix("note: ") for n in data.scenarios.notes()]
    if not notes:
        return ""
    text = " ".join(n[:1].upper() + n[1:] + "." for n in notes)
    return f'<p class="note scenarios">{escape(text)}</p>'


def _metrics(data: ReportData) -> tuple[str, ...]:
    """The leaderboard metrics of the section's task, in table order."""
    return metric_names(data.task.name)


def _slice_section(data: ReportData, slice_name: str, chart: str, colors: Mapping[str, str], prefix: str = "") -> str:
    groups = "; ".join(f"{name} = {', '.join(cities)}" for name, cities in data.config.city_groups)
    note = SLICE_NOTES.get(slice_name, "").format(groups=groups)
    note_html = f'<p class="note">{escape(note)}</p>' if note else ""
    runs, baseline, result = data.config.runs, data.roles.baseline, data.metrics[slice_name]
    metrics = _metrics(data)
    shown = data.config.ranked_by if data.config.ranked_by in metrics else metrics[0]
    tabs = "".join(f'<button type="button" class="metric-tab" data-metric="{m}" '
                   f'aria-pressed="{"true" if m == shown else "false"}">{escape(m)}</button>' for m in metrics)
    pivots = "".join(
        f'<div class="pivot-view" data-metric="{m}"{"" if m == shown else " hidden"}>'
        f"{pivot_table(result, slice_name, m, runs, baseline, colors, _comparable(data))}</div>"
        for m in metrics)
    rows = metric_table(result, slice_name, runs, colors, _comparable(data), baseline, metrics)
    return (f'<section id="{prefix}slice-{slice_name}"><h2>{SLICE_TITLES[slice_name]}</h2>{note_html}'
            f'<div class="metric-tabs" role="group" aria-label="metric shown">{tabs}</div>{pivots}'
            f'<details class="rows"><summary>Every metric, one row per run and value (as <code>fmae metrics'
            f"{escape(data.task.task_flag)} --split {slice_name}</code> prints them)</summary>{rows}</details>"
            f'<div class="chart">{chart}</div></section>')


def _roles(roles: ReportRoles, colors: Mapping[str, str], runs: int, comparable: bool) -> str:
    """The runs' roles, stated at the top of the page: what the differences are to, whose failures are shown."""
    if runs < 2:
        differs = "the only run: no differences"
    elif comparable:
        differs = "every difference is to it"
    else:
        differs = "no differences: each run is scored on its own scenarios"
    return (f'<p class="roles"><span>Baseline: {_swatch(colors[roles.baseline])}<b>{escape(roles.baseline)}</b> '
            f"({escape(roles.baseline_why)}): {differs}.</span> <span>Focus: {_swatch(colors[roles.focus])}"
            f"<b>{escape(roles.focus)}</b> ({escape(roles.focus_why)}): the worst scenarios and the gallery's worst "
            "are its scenarios.</span></p>")


def _training_section(data: ReportData, chart: str | None, prefix: str = "") -> str:
    if not data.histories:
        return (f'<section id="{prefix}training"><h2>Training</h2><p class="note">No training history recorded for '
                "these runs (none was predicted from a checkpoint that <code>fmae train</code> wrote into this "
                "database; <code>--train-run NAME</code> adds one).</p></section>")
    rows = []
    for r in data.train_runs.to_pylist():
        rows.append(f'<tr><td class="run">{escape(r["name"])}</td><td>{escape(r["phase"])}</td>'
                    f'<td>{escape(r["status"])}</td>{_num(r["epochs_completed"])}{_num(r["best_epoch"])}'
                    f'<td>{escape(r["best_metric_name"] or "–")}</td>{_num(r["best_metric"])}'
                    f'{_num(r["num_train_scenarios"])}{_num(r["num_val_scenarios"])}<td>{escape(r["device"])}</td></tr>')
    head = ["training run", "phase", "status", "epochs", "best epoch", "best by", "best value", "training scenarios",
            "validation scenarios", "device"]
    table = _table(head, rows, numeric=[False, False, False, True, True, False, True, True, True, False])
    return f'<section id="{prefix}training"><h2>Training</h2>{table}<div class="chart">{chart}</div></section>'


def _worst_section(data: ReportData, drilled: set[str], prefix: str = "") -> str:
    runs = data.config.runs
    fde, ade = worst_metrics(data.task)
    rows = []
    worst = data.worst.to_pylist()
    for rank, r in enumerate(worst, start=1):
        sid = escape(r["scenario_id"])
        cells = [_num(rank), f'<td><code class="sid">{sid}</code></td>',
                 f"<td>{escape(r['city'])}</td><td>{escape(r['object_type'])}</td>"
                 f"<td>{escape(r['trajectory_type'])}</td>"]
        for i in range(len(runs)):
            cells += [_num(r[f"fde {i}"]), _num(r[f"ade {i}"])]
        opens = ' tabindex="0" class="drill-row"' if r["scenario_id"] in drilled else ""
        rows.append(f'<tr data-scenario="{sid}" data-city="{escape(r["city"])}" '
                    f'data-type="{escape(r["object_type"])}"{opens}>{"".join(cells)}</tr>')
    head = ["rank", "scenario", "city", "object type", "trajectory type"]
    for run in runs:
        head += [f"{run} {fde}", f"{run} {ade}"]
    numeric = [True, False, False, False, False] + [True] * (2 * len(runs))
    caption = (f"The {_plural(data.worst.num_rows, 'scenario')} with the highest {data.config.ranked_by} of run "
               f"{data.roles.focus}, of {data.scored:,} scored.")
    embedded = sum(1 for r in worst if r["scenario_id"] in drilled)
    opened = ("Click a row to open its scenario (every row's scene is in the page)." if embedded == len(worst) else
              f"Click a row to open its scenario: the page holds the scenes of the first {data.config.drill_rows:,} "
              f"rows (--drill-rows) and of the gallery, {embedded:,} of these {len(worst):,}.")
    cities = sorted({r["city"] for r in worst})
    types = sorted({r["object_type"] for r in worst})
    flags = "".join(f" --run {run}" for run in runs)
    table = _table(head, rows, numeric=numeric, attrs=f' id="{prefix}worst-table" data-prefix="{escape(prefix)}"'
                   if prefix else " id=worst-table")
    return (f'<section id="{prefix}worst"><h2>Worst scenarios</h2><p class="note">{escape(caption)} '
            f"{opened} Paste an id into <code>fmae viz scenario --scenario ID{escape(flags)}</code> to draw it.</p>"
            f"{worst_filter(cities, types, prefix)}{table}</section>")


def _card(entry: GalleryEntry, layers: Layers, runs: Sequence[str], colors: Mapping[str, str],
          metrics: tuple[str, str], prefix: str = "") -> str:
    """A gallery card: the map's picture, then (laid over it) each run's and the ground truth's layer; `runs`
    the page's (each layer carries its run's index), `metrics` the FDE and ADE of its caption's table."""
    scene = entry.scene
    label = f"#{entry.rank} worst" if entry.rank is not None else "random"
    fde, ade = metrics
    rows = "".join(
        f'<tr><td class="run">{_swatch(colors[f.run])}{escape(f.run)}</td>'
        f'{_num(f.metrics.get(fde))}{_num(f.metrics.get(ade))}</tr>' for f in scene.forecasts)
    sid = escape(scene.scenario_id)
    over = "".join(f'<img src="{_png_uri(png)}" alt="" class="layer" data-run="{runs.index(run)}">'
                   for run, png in layers.runs)
    if layers.truth is not None:
        over += f'<img src="{_png_uri(layers.truth)}" alt="" class="layer truth">'
    return (f'<figure class="card" id="{prefix}scenario-{sid}">'
            f'{_png(layers.base, f"scenario {scene.scenario_id}")}<figcaption>'
            f'<div><span class="tag">{escape(label)}</span> {escape(scene.city)} · {escape(entry.trajectory_type)} · '
            f'{escape(scene.source)}</div><div><code class="sid">{sid}</code></div>'
            f'<table class="mini"><thead><tr><th>run</th><th class="num">{escape(fde)}</th><th class="num">'
            f'{escape(ade)}</th></tr></thead><tbody>{rows}</tbody></table></figcaption><div class="layers">{over}'
            "</div></figure>")


def _plural(count: int, noun: str) -> str:
    return f"{count:,} {noun}{'' if count == 1 else 's'}"


_swatch = swatch


def _gallery_legend(runs: Sequence[str], colors: Mapping[str, str], task: Task) -> str:
    if task.joint:
        tracks = (f'<span><span class="swatch line" style="background:{HISTORY_COLOR}"></span>{escape(task.tracks)}: '
                  "history, ○ position now</span>")
        whose = f" of {escape(task.tracks)}"
        forecasts = (f"Each run's {escape(task.forecast_word)}s, in the run's colour: one line per scored track for "
                     "each, translucent, opacity by probability; the best (lowest average FDE) thickest, its ends "
                     "white-rimmed dots.")
    else:
        tracks = (f'<span><span class="swatch line" style="background:{HISTORY_COLOR}"></span>focal track history, '
                  "○ its position now</span>")
        whose = ""
        forecasts = ("Each run's modes: translucent, opacity by probability; the most probable mode thickest, its end "
                     "a white-rimmed dot.")
    items = [tracks,
             f'<span><span class="swatch line" style="background:{TRUTH_COLOR}"></span>ground truth{whose} (6 s), ★ '
             "its end, drawn above the forecasts</span>",
             f'<span><span class="swatch line" style="background:{AGENT_COLOR}"></span>other agents</span>']
    items += [f"<span>{_swatch(colors[run])}{escape(run)}</span>" for run in runs]
    return f'<p class="legend">{"".join(items)}</p><p class="note">{forecasts}</p>'


def _cards(entries: Sequence[GalleryEntry], images: Callable[[GalleryEntry], Layers], runs: Sequence[str],
           colors: Mapping[str, str], empty: str, metrics: tuple[str, str], prefix: str) -> str:
    if not entries:
        return f'<p class="note">{escape(empty)}</p>'
    cards = "".join(_card(e, images(e), runs, colors, metrics, prefix) for e in entries)
    return f'<div class="gallery" data-prefix="{escape(prefix)}">{cards}</div>'


def _gallery_section(data: ReportData, images: Callable[[GalleryEntry], Layers], colors: Mapping[str, str],
                     prefix: str = "") -> str:
    c = data.config
    others = max(0, data.scored - len(data.worst_gallery))
    metrics = worst_metrics(data.task)
    worst = _cards(data.worst_gallery, images, c.indexed, colors, "None asked for (--worst 0).", metrics, prefix)
    sample = _cards(data.sample_gallery, images, c.indexed, colors,
                    "None: every scored scenario is among the worst above." if c.gallery_sample else
                    "None asked for (--sample 0).", metrics, prefix)
    return (f'<section id="{prefix}gallery"><h2>Gallery</h2><p class="note">A sample, not every scenario: the '
            f"{len(data.worst_gallery)} worst by {c.ranked_by} of run {escape(data.roles.focus)}, then "
            f"{len(data.sample_gallery)} drawn at random (seed {c.seed}) from the other "
            f"{_plural(others, 'scored scenario')}. Click a picture to open its scenario; the checkboxes hide a "
            f"run's paths.</p>{_gallery_legend(c.runs, colors, data.task)}"
            f"{run_toggles(c.runs, colors, 'gallery', c.indexed)}"
            f"<h3>Worst</h3>{worst}<h3>Random sample</h3>{sample}</section>")


@dataclass(frozen=True)
class SectionView:
    """One section of the page as drawn: its data, its charts (slice name -> SVG of its metric chart), its
    training chart, the prefix of its element ids and scene keys, and whether it has a heading of its own."""
    data: ReportData
    charts: dict[str, bytes]
    training: bytes | None
    prefix: str = ""
    titled: bool = False


def _nav(view: SectionView) -> str:
    p = view.prefix
    links = "".join(f'<a href="#{p}slice-{s}">{SLICE_TITLES[s]}</a>' for s in SLICES)
    return (f'<a href="#{p}runs">Runs</a>{links}<a href="#{p}distributions">Distributions</a>'
            f'<a href="#{p}training">Training</a><a href="#{p}worst">Worst scenarios</a>\n<a href="#{p}gallery">'
            "Gallery</a>")


def _section(view: SectionView, images: Callable[[GalleryEntry], Layers], colors: Mapping[str, str]) -> str:
    """One task's part of the page: its runs, slices, distributions, training, worst table and gallery (with a
    heading and its roles when the page has several tasks)."""
    data, p = view.data, view.prefix
    runs = data.config.runs
    slices = "".join(_slice_section(data, s, _svg(view.charts[s], f"{p}chart-{s}"), colors, p) for s in SLICES)
    training = _training_section(data, _svg(view.training, f"{p}chart-training") if view.training else None, p)
    differences = (f"Differences (small, under a value) are to the baseline, {escape(data.roles.baseline)};"
                   if _comparable(data)
                   else "Each run is scored on its own scenarios: the rows are not comparable, so no differences "
                   "are shown;")
    drilled = {str(scene["id"]) for scene in data.drill}
    toggles = run_toggles(runs, colors, "distributions", data.config.indexed)
    head = ""
    if view.titled:
        head = (f'<h2 class="task-title" id="task-{escape(data.task.name)}">'
                f"{escape(data.task.name[:1].upper() + data.task.name[1:])} runs: {escape(', '.join(runs))}</h2>"
                f'<p class="meta">{_plural(data.scored, "scored scenario")} · forecasts of {escape(data.task.tracks)}'
                f'</p>{_roles(data.roles, colors, len(runs), _comparable(data))}<nav>{_nav(view)}</nav>')
    return f"""<div class="task" data-task="{escape(data.task.name)}">{head}
<section id="{p}runs"><h2>Runs</h2>{_runs_section(data, colors)}{_scenarios_note(data)}
<p class="note">{escape(metric_notes(data.task))} {differences}
the lowest value of each slice value is bold. {escape(INTERVAL_NOTE)} Each slice shows one metric at a time,
slice values as rows and runs as columns: a metric's button shows its table in every section, and the folded rows
under it hold every metric, one row per run and value. Click a column heading to sort.</p></section>
{slices}
{distributions_section(data.distributions, runs, colors, toggles, data.task, data.config.indexed, p)}
{training}
{_worst_section(data, drilled, p)}
{_gallery_section(data, images, colors, p)}
</div>"""


def render(views: Sequence[SectionView], images: Callable[[GalleryEntry], Layers], generated_at: dt.datetime,
           colors: Mapping[str, str] | None = None, families: str = "") -> str:
    """The page: one section per view (a task's runs). `images(entry)`: a gallery picture's layers; `colors`:
    each run's (`fmae_eval.viz.colors.run_colors`, as the figures had; default: the palette in order);
    `families`: the metric families' section (report/families.py; "" for none), after the tasks' sections.
    The drill-down's scenes (each view's `data.drill`) go into the page's one script as its data."""
    runs = views[0].data.config.indexed
    colors = colors if colors is not None else colors_in_order(runs)
    title = f"fmae report: {' vs '.join(runs)}"
    first = views[0].data
    script = page_data([DrillSection(v.prefix, v.data.task, v.data.drill, v.data.config.runs) for v in views], runs,
                       colors) + \
        _asset("report.js")
    families_link = '<a href="#families">Metric families</a>' if families else ""
    if len(views) == 1:
        scored = _plural(first.scored, "scored scenario")
        top = f"{_roles(first.roles, colors, len(runs), _comparable(first))}\n<nav>{_nav(views[0])}{families_link}</nav>"
    else:
        scored = " · ".join(f"{escape(v.data.task.name)}: {_plural(v.data.scored, 'scored scenario')}" for v in views)
        top = ("<nav>" + "".join(f'<a href="#task-{escape(v.data.task.name)}">{escape(v.data.task.name)} runs</a>'
                                 for v in views) + families_link +
               '</nav><p class="note">One section per task: each has its own runs, baseline and focus, metrics, '
               "worst scenarios and gallery; a run keeps its colour across the page.</p>")
    sections = "\n".join(_section(v, images, colors) for v in views)
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8">
<meta http-equiv="Content-Security-Policy" content="{content_security_policy(script)}">
<meta name="viewport" content="width=device-width, initial-scale=1">
<link rel="icon" href="data:,">
<title>{escape(title)}</title>
<style>{_asset("report.css")}</style></head>
<body>
<header><h1>{escape(title)}</h1>
<p class="meta">Database <code>{escape(first.database)}</code> · {scored} · generated
{escape(generated_at.strftime("%Y-%m-%d %H:%M"))} by fmae {escape(__version__)}</p>
{top}</header>
<main>
{sections}
{families}
</main>
{drill_dialog(runs, colors, [v.data.config.runs for v in views])}
<script>{script}</script>
</body></html>
"""
