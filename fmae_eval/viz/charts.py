"""Charts of numbers: grouped metric bars per slice (`fmae viz metrics`) and training curves
(`fmae viz training`)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import pyarrow as pa

from fmae_eval.tasks import SINGLE_AGENT, TASKS, Task
from fmae_eval.viz.colors import colors_in_order
from fmae_eval.viz.data import TrainingHistory
from fmae_eval.viz.output import new_figure, styled
from fmae_eval.vocabulary import METRIC_BY_NAME, MetricChoice, task_metrics

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure
    from matplotlib.legend import Legend
    from matplotlib.text import Text


def chart_metrics(task: Task = TASKS[SINGLE_AGENT], choice: MetricChoice | None = None) -> tuple[tuple[str, str], ...]:
    """The metrics `fmae viz metrics` draws for runs of `task` (`Task.figure_metrics`), with their axis
    labels (fmae_eval/vocabulary.py captions). `choice` (`--metrics`, `--k`, `--horizons`, `--miss-threshold`):
    those when it has the leaderboard, then every metric of its other families (their `Metric.caption`)."""
    drawn = tuple((name, METRIC_BY_NAME[name].caption) for name in task.figure_metrics)
    if choice is None:
        return drawn
    chosen = choice.metrics(task.name)  # the leaderboard's first, when chosen
    others = chosen[len(task_metrics(task.name)):] if choice.leaderboard else chosen
    return (drawn if choice.leaderboard else ()) + tuple((m.name, m.caption) for m in others)

MAX_PANEL_IN = 6.0
CHART_COLUMNS = 3  # panels in a row of `metrics_chart`; more metrics than this take more rows
MAX_LABELLED_BARS = 40  # more bars than this: the values are left to the axis
MIN_LEVEL_LABEL_IN = 0.22  # bars narrower than this (inches) carry their value upright, not level
LOG_SCALE_RATIO = 20.0  # losses spanning more than this get a log axis
TITLE_CHARACTERS_PER_IN = 13  # of a 9 pt panel title


LABEL_LINE_CHARACTERS = 14  # a longer slice value (a city group's name) breaks after its "+"s


def _wrapped(value: str) -> str:
    lines, line = [], ""
    for part in value.split("+"):
        piece = part if not line else "+" + part
        if line and len(line) + len(piece) > LABEL_LINE_CHARACTERS:
            lines.append(line + "+")
            line = part
        else:
            line += piece
    return "\n".join([*lines, line])


def _counts_label(value: str, counts: Sequence[int | None]) -> str:
    value = _wrapped(value)
    known = [c for c in counts if c is not None]
    if known and all(c == known[0] for c in known):
        return f"{value}\nn={known[0]:,}"
    return f"{value}\nn=" + "/".join("–" if c is None else f"{c:,}" for c in counts)


def metrics_chart(result: pa.Table, slice_name: str, runs: Sequence[str],
                  colors: Mapping[str, str] | None = None, note: str = "",
                  task: Task = TASKS[SINGLE_AGENT], metrics: Sequence[tuple[str, str]] | None = None) -> "Figure":
    """Grouped bars of minADE6, minFDE6 and MR6 (the `chart_metrics` of the runs' `task`: multi-agent
    AvgMinADE6, AvgMinFDE6 and ActorMR6) for each slice value, one colour per run; the counts under each
    value (one number when every run scored the same scenarios, else one per run). `metrics`: other
    (name, axis label) pairs to draw instead (`chart_metrics(task, choice)`), CHART_COLUMNS panels a row; each
    panel's gid is ``metric:NAME``, each run's bars ``run:RUN``.

    `result` is `compute_metrics(con, runs, slice_name, task=task.name)`; with compute_intervals' columns attached
    (``<metric>_lo`` / ``<metric>_hi``, fmae_eval.metrics.attach_intervals) each bar gets its interval
    as a whisker. `colors`: each run's (`fmae_eval.viz.colors.run_colors`; default: the palette in
    `runs` order). `note`: said after the title (e.g. that the runs are not comparable).
    """
    colors = {**colors_in_order(runs), **(colors or {})}
    rows = result.to_pylist()
    key = (lambda r: r[slice_name]) if slice_name != "overall" else (lambda r: "all scenarios")
    values = list(dict.fromkeys(str(key(r)) for r in rows))
    by = {(r["run"], str(key(r))): r for r in rows}
    width = 0.8 / max(1, len(runs))
    x = np.arange(len(values))
    labelled = len(values) * len(runs) <= MAX_LABELLED_BARS
    panel_in = min(MAX_PANEL_IN, max(2.6, 0.6 + 0.3 * len(values) * max(1, len(runs))))
    rotate = len(values) > 3
    # a value label ("12.34" at 6 pt) is about 0.2 in wide: narrower bars carry it upright so
    # neighbouring labels never run into each other
    upright = panel_in * 0.85 / max(1, len(values)) * width < MIN_LEVEL_LABEL_IN
    drawn = tuple(metrics) if metrics is not None else chart_metrics(task)
    columns = min(CHART_COLUMNS, len(drawn)) if metrics is not None else len(drawn)
    rows_of_panels = -(-len(drawn) // columns)
    with styled():
        fig = new_figure(columns * panel_in, (3.9 if rotate else 3.5) * rows_of_panels)
        grid = list(fig.subplots(rows_of_panels, columns, squeeze=False).flat)
        axes = grid[:len(drawn)]
        for ax in grid[len(drawn):]:
            ax.set_axis_off()
        ticks = [_counts_label(v, [by[(r, v)]["count"] if (r, v) in by else None for r in runs]) for v in values]
        for ax, (metric, label) in zip(axes, drawn):
            ax.set_gid(f"metric:{metric}")
            for i, run in enumerate(runs):
                heights = [by[(run, v)][metric] if (run, v) in by and by[(run, v)][metric] is not None else np.nan
                           for v in values]
                bounds = [(by[(run, v)].get(f"{metric}_lo"), by[(run, v)].get(f"{metric}_hi")) if (run, v) in by
                          else (None, None) for v in values]
                errors = None  # the 95 % bootstrap interval of each bar, where the result has them
                if any(lo is not None for lo, _ in bounds):
                    errors = np.array([[h - lo if lo is not None else 0.0 for h, (lo, _) in zip(heights, bounds)],
                                       [hi - h if hi is not None else 0.0 for h, (_, hi) in zip(heights, bounds)]])
                    # a bound past the value (a rounding, or a percentile interval beside it): no whisker that side
                    errors = np.maximum(errors, 0.0)
                bars = ax.bar(x - 0.4 + width * (i + 0.5), heights, width * 0.92, color=colors[run], label=run,
                              gid=f"run:{run}", yerr=errors,
                              error_kw={"elinewidth": 0.7, "capsize": 1.5, "ecolor": "#333333"})
                if labelled:
                    ax.bar_label(bars, labels=["" if np.isnan(h) else f"{h:.2f}" for h in heights], fontsize=6,
                                 padding=1.5, rotation=90 if upright else 0)
            if len(label) > TITLE_CHARACTERS_PER_IN * panel_in:  # a long caption (ActorMR6's) breaks before its unit
                label = label.replace(" (", "\n(", 1)
            ax.set_title(label, loc="left", fontsize=9)
            ax.margins(y=0.25 if labelled and upright else 0.15)
            ax.grid(axis="y", color="#e4e4e4", lw=0.6)
            ax.set_axisbelow(True)
            ax.spines[["top", "right"]].set_visible(False)
            ax.set_xticks(x, ticks, fontsize=7.5)
            if rotate:
                ax.tick_params(axis="x", labelrotation=35)
                for tick in ax.get_xticklabels():
                    tick.set_ha("right")
                    tick.set_rotation_mode("anchor")
        title = "metrics, all scored scenarios" if slice_name == "overall" else f"metrics by {slice_name}"
        title = task.qualified(title)
        if any(f"{metric}_lo" in result.column_names for metric, _ in drawn):
            title += " (whiskers: 95 % bootstrap intervals over scenarios)"
        title += f" ({note})" if note else ""
        heading = fig.suptitle(title, x=0.01, ha="left", fontsize=10)
        legend = fig.legend(*axes[0].get_legend_handles_labels(), loc="outside upper right",
                            ncols=min(4, len(runs)), frameon=False)
        _clear_of_legend(fig, heading, legend)
    return fig


def _clear_of_legend(fig: "Figure", heading: "Text", legend: "Legend") -> None:
    """Breaks a figure title that would run under the legend beside it into lines at its parentheses,
    and moves the legend below the panels when even one part of the title leaves it no room."""
    renderer = fig.canvas.get_renderer()  # type: ignore[attr-defined]  # Agg's: text is measured, nothing drawn
    room = fig.bbox.width * 0.99 - legend.get_window_extent(renderer).width - 0.15 * fig.dpi
    parts = heading.get_text().replace(" (", "\n(").split("\n")
    lines: list[str] = []
    for part in parts:
        heading.set_text(f"{lines[-1]} {part}" if lines else part)
        if lines and heading.get_window_extent(renderer).width <= room:
            lines[-1] = f"{lines[-1]} {part}"
        else:
            lines.append(part)
    heading.set_text("\n".join(lines))
    if heading.get_window_extent(renderer).width > room:
        heading.set_text(" ".join(lines))
        handles, labels = legend.legend_handles, [t.get_text() for t in legend.get_texts()]
        legend.remove()
        fig.legend(handles, labels, loc="outside lower left", ncols=min(4, len(labels)), frameon=False)


def _column(table: pa.Table, name: str) -> np.ndarray:
    return np.array([np.nan if v is None else v for v in table.column(name).to_pylist()], dtype=np.float64)


TRAINING_X_AXES: dict[str, str] = {
    "epoch": "epoch",
    "samples": "training scenarios seen (a fine-tuning's pre-training included)",
    "time": "wall time, s (training and validation; a fine-tuning's pre-training included)",
}
"""What `fmae viz training --x` can plot against, with the axis label."""


@dataclass(frozen=True)
class _Curve:
    """One training run as drawn: its history, colour, label, x values and where it began on x."""
    history: TrainingHistory
    color: str
    label: str
    x: np.ndarray
    start: float  # x where the run began: its pre-training's cost on the samples or time axis, else 0

    @property
    def pretraining(self) -> bool:
        """A pre-training curve: its loss is another quantity and gets its own axes."""
        return self.history.phase == "pretrain"


def _x(history: TrainingHistory, axis: str, start: float) -> np.ndarray:
    """Each epoch's x at its end: the 1-based epoch, the scenarios seen so far, or the seconds so far."""
    epochs = _column(history.epochs, "epoch")
    if axis == "epoch":
        return epochs + 1
    if axis == "samples":
        return start + history.train_scenarios * (epochs + 1)
    return start + np.cumsum(_column(history.epochs, "wall_s"))


def training_x_axis(histories: Sequence[TrainingHistory], x: str = "auto") -> str:
    """`x` itself, or for "auto": samples when a fine-tuning's pre-training is known (its cost then
    shows), else epoch."""
    if x != "auto":
        return x
    return "samples" if any(h.pretraining is not None for h in histories) else "epoch"


def _curves(histories: Sequence[TrainingHistory], colors: Mapping[str, str], axis: str) -> list[_Curve]:
    """The drawn runs' curves, and the pre-trainings their fine-tunings started from (in the
    fine-tuning's colour) unless drawn themselves."""
    names = {h.name for h in histories}
    curves = []
    for history in histories:
        pre = history.pretraining
        start = 0.0
        if pre is not None:
            pre_x = _x(pre, axis, 0.0)
            start = float(pre_x[-1]) if axis != "epoch" and len(pre_x) else 0.0
            if pre.name not in names:
                names.add(pre.name)
                curves.append(_Curve(pre, colors[history.name], f"{pre.name} (pretrain, before {history.name})",
                                     pre_x, 0.0))
        label = f"{history.name} ({history.phase}" + (f" from {pre.name})" if pre is not None else ")")
        curves.append(_Curve(history, colors[history.name], label, _x(history, axis, start), start))
    return curves


def _mark_best(ax: "Axes", curve: _Curve, values: np.ndarray) -> None:
    history = curve.history
    if history.best_epoch is None:
        return
    at = np.flatnonzero(_column(history.epochs, "epoch") == history.best_epoch)
    if at.size and np.isfinite(values[at[0]]):
        ax.scatter([curve.x[at[0]]], [values[at[0]]], marker="*", s=90, color=curve.color, edgecolors="black",
                   linewidths=0.6, zorder=5)


def _show_cost(ax: "Axes", curve: _Curve, values: np.ndarray) -> None:
    """A dotted line from 0 to where a fine-tuning began: the pre-training it needed first."""
    finite = np.flatnonzero(np.isfinite(values))
    if curve.start > 0 and finite.size:
        y = values[finite[0]]
        ax.plot([0.0, curve.start], [y, y], color=curve.color, lw=1.2, ls=":", zorder=1)
        ax.scatter([0.0], [y], marker="|", s=60, color=curve.color, zorder=1)


def _scientific(ax: "Axes") -> None:
    """Learning-rate ticks as a mantissa with one ×10^k above the axis (not 0.000825)."""
    from matplotlib.ticker import ScalarFormatter  # lazy: matplotlib: only when a figure is drawn

    formatter = ScalarFormatter(useMathText=True)
    formatter.set_powerlimits((-2, 3))
    ax.yaxis.set_major_formatter(formatter)


def _log_if_wide(ax: "Axes", values: list[np.ndarray]) -> None:
    finite = np.concatenate(values) if values else np.zeros(0)
    finite = finite[np.isfinite(finite) & (finite > 0)]
    if finite.size and finite.max() / finite.min() > LOG_SCALE_RATIO:
        ax.set_yscale("log")


TRAINING_TITLES = {
    "pretrain": "pre-training loss (masked reconstruction): training (solid), validation (dashed)",
    "loss": "forecasting loss (fine-tuning, scratch): training (solid), validation (dashed)",
    "lr": "learning rate (pre-training dash-dotted)",
}


def _metric_panels(task: Task) -> dict[str, str]:
    """The validation-metric panels of a task's training runs (`Task.figure_metrics`), key -> title."""
    ade, fde, mr = task.figure_metrics
    return {f"fde:{task.name}": f"validation {fde} (solid), {ade} (dotted), m", f"mr:{task.name}": f"validation {mr}"}


def _has_metrics(curve: _Curve) -> bool:
    """Whether the forecasting run's epochs hold its task's validation FDE (older rows may lack it)."""
    return np.isfinite(_column(curve.history.epochs, curve.history.task.figure_metrics[1])).any()


def training_figure(histories: Sequence[TrainingHistory], colors: Mapping[str, str] | None = None,
                    x: str = "auto") -> "Figure":
    """Loss (training solid, validation dashed), with pre-training's and forecasting's on their own
    axes; validation minFDE6/minADE6 and MR6 when the runs forecast (each task's `figure_metrics` on
    axes of its own: multi-agent runs AvgMinFDE6/AvgMinADE6 and ActorMR6); the learning rate (scientific
    ticks). A star marks the epoch best.ckpt holds.

    `x`: "epoch" (1-based, as the training log counts), "samples" (training scenarios seen) or "time"
    (wall seconds); on the last two a fine-tuning starts where its pre-training ended, a dotted line
    showing that cost. "auto": samples when a fine-tuning's pre-training is recorded, else epoch.
    `colors`: each training run's (`fmae_eval.viz.colors.run_colors`; default: the palette in order);
    a pre-training drawn for a fine-tuning takes the fine-tuning's colour.
    """
    axis = training_x_axis(histories, x)
    if axis not in TRAINING_X_AXES:
        raise ValueError(f"x={x!r}: choose auto or one of {', '.join(TRAINING_X_AXES)}")
    colors = {**colors_in_order([h.name for h in histories]), **(colors or {})}
    curves = _curves(histories, colors, axis)
    forecasting = [c for c in curves if not c.pretraining]
    titles = dict(TRAINING_TITLES)
    for task in dict.fromkeys(c.history.task for c in forecasting if _has_metrics(c)):
        titles.update(_metric_panels(task))
    panels = (["pretrain"] if any(c.pretraining for c in curves) else []) + (["loss"] if forecasting else [])
    panels += [name for name in titles if ":" in name] + ["lr"]
    columns = 2 if len(panels) <= 4 else 3
    rows = -(-len(panels) // columns)
    with styled():
        fig = new_figure(4.6 * columns, 3.1 * rows + 0.6)
        grid = list(fig.subplots(rows, columns, squeeze=False).flat)
        ax_for = dict(zip(panels, grid))
        for ax in grid[len(panels):]:
            ax.set_axis_off()
        losses: dict[str, list[np.ndarray]] = {"pretrain": [], "loss": []}
        for curve in curves:
            epochs, c, xs = curve.history.epochs, curve.color, curve.x
            train, val = _column(epochs, "train_loss"), _column(epochs, "val_loss")
            panel = "pretrain" if curve.pretraining else "loss"
            losses[panel] += [train, val]
            ax = ax_for[panel]
            ax.plot(xs, train, color=c, lw=1.6, marker="o", ms=2.5, label=curve.label,
                    gid=f"train:{curve.history.name}")
            ax.plot(xs, val, color=c, lw=1.6, ls="--", marker="o", ms=2.5)
            if curve.pretraining:
                _mark_best(ax, curve, val)
            else:
                _show_cost(ax, curve, train)
            ax_for["lr"].plot(xs, _column(epochs, "lr"), color=c, lw=1.4, marker="o", ms=2.5,
                              ls="-." if curve.pretraining else "-")
            task = curve.history.task
            if not curve.pretraining and f"fde:{task.name}" in ax_for:
                ade_name, fde_name, mr_name = task.figure_metrics
                fde, ade = _column(epochs, fde_name), _column(epochs, ade_name)
                ax_fde, ax_mr = ax_for[f"fde:{task.name}"], ax_for[f"mr:{task.name}"]
                ax_fde.plot(xs, fde, color=c, lw=1.6, marker="o", ms=2.5)
                ax_fde.plot(xs, ade, color=c, lw=1.2, ls=":", marker="o", ms=2)
                _mark_best(ax_fde, curve, fde)
                _show_cost(ax_fde, curve, fde)
                ax_mr.plot(xs, _column(epochs, mr_name), color=c, lw=1.6, marker="o", ms=2.5)
        for panel, values in losses.items():
            if panel in ax_for:
                _log_if_wide(ax_for[panel], values)
        _scientific(ax_for["lr"])
        right = max(float(np.nanmax(c.x)) for c in curves)
        for name, ax in ax_for.items():  # one x range: the pre-training's cost lines up with the fine-tuning
            ax.set_title(titles[name], loc="left", fontsize=8)
            ax.set_xlabel(TRAINING_X_AXES[axis], fontsize=8)
            ax.grid(color="#e8e8e8", lw=0.6)
            ax.spines[["top", "right"]].set_visible(False)
            ax.xaxis.get_major_locator().set_params(integer=True)
            ax.set_xlim(*((0.5, right + 0.5) if axis == "epoch" else (0.0, right * 1.03)))
        note = "★ the epoch best.ckpt holds"
        if axis != "epoch" and any(c.start > 0 for c in curves):
            note += "; dotted: the pre-training a fine-tuning needed before its first epoch"
        fig.suptitle(f"training history ({note})", x=0.01, ha="left", fontsize=10)
        handles: list = []
        labels: list[str] = []
        for name in ("pretrain", "loss"):
            if name in ax_for:
                h, lab = ax_for[name].get_legend_handles_labels()
                handles, labels = handles + h, labels + lab
        fig.legend(handles, labels, loc="outside lower left", ncols=min(3, len(labels)), frameon=False)
    return fig


def reliability_words(right: str, miss_threshold_m: float) -> str:
    """What makes a mode right in a reliability diagram, in words: `right` "best" or "hit" (RELIABILITY_RIGHT)."""
    return "the best mode" if right == "best" else f"FDE within {miss_threshold_m:g} m"


def reliability_chart(table: pa.Table, runs: Sequence[str], colors: Mapping[str, str] | None = None,
                      right: str = "the best mode", note: str = "") -> "Figure":
    """A reliability diagram of each run's mode probabilities: the share right (`right` in words) against
    the mean probability per bin, one colour per run (its ECE in the legend), the diagonal of perfect
    calibration, and below it the share of each run's modes in each bin.

    `table` is `fmae_eval.metrics.compute_reliability`'s (run, bin, lower, upper, modes, confidence,
    accuracy); `colors` as metrics_chart takes them; `note` is said after the title."""
    colors = {**colors_in_order(runs), **(colors or {})}
    rows = table.to_pylist()
    edges = sorted({r["lower"] for r in rows} | {r["upper"] for r in rows})
    width = (edges[1] - edges[0]) if len(edges) > 1 else 0.1
    with styled():
        fig = new_figure(5.2, 6.0)
        top, bottom = fig.subplots(2, 1, height_ratios=(3, 1), sharex=True)
        top.plot([0, 1], [0, 1], color="#9a9a9a", lw=0.8, ls="--", label="perfectly calibrated")
        bar = width * 0.8 / max(1, len(runs))
        for i, run in enumerate(runs):
            mine = [r for r in rows if r["run"] == run]
            total = sum(r["modes"] for r in mine)
            if not total:
                continue
            ece = sum(r["modes"] / total * abs(r["accuracy"] - r["confidence"]) for r in mine)
            top.plot([r["confidence"] for r in mine], [r["accuracy"] for r in mine], marker="o", ms=3.5, lw=1.2,
                     color=colors[run], label=f"{run} (ECE {ece:.3f})", gid=f"run:{run}")
            bottom.bar([r["lower"] + width * 0.1 + bar * (i + 0.5) for r in mine], [r["modes"] / total for r in mine],
                       bar * 0.92, color=colors[run], gid=f"run:{run}")
        top.set_xlim(0, 1)
        top.set_ylim(0, 1)
        top.set_ylabel(f"share right ({right})", fontsize=8)
        top.grid(color="#e4e4e4", lw=0.6)
        top.legend(fontsize=7, frameon=False, loc="upper left")
        bottom.set_xlabel("mode probability (bin's mean on the curve; bins of equal width)", fontsize=8)
        bottom.set_ylabel("share of modes", fontsize=8)
        bottom.set_xticks(edges)
        bottom.tick_params(axis="x", labelsize=7)
        for ax in (top, bottom):
            ax.spines[["top", "right"]].set_visible(False)
        fig.suptitle("reliability of the mode probabilities" + (f" ({note})" if note else ""), x=0.01, ha="left",
                     fontsize=10)
    return fig
