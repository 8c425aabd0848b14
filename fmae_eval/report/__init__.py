"""`fmae report`: one self-contained HTML page comparing runs.

- `collect`: the numbers and scenes, read through one read-only connection;
- `render`: the HTML (report.css and report.js are inlined; figures are inline SVG and PNG);
- `build_report`: collect, draw, render, write atomically.

The page needs no server and loads nothing at view time: its content security policy allows
only what is inline. Its size does not grow with the database: the tables hold one row per
run and slice value, the distributions a fixed number of points per run, the worst-scenarios
table, the gallery and the drill-down's scenes a fixed number of scenarios.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from fmae_eval.database.db import Database
from fmae_eval.files import atomic_write
from fmae_eval.metrics import SLICES
from fmae_eval.report.collect import GalleryEntry, ReportConfig, ReportData, collect
from fmae_eval.report.families import collect_families, families_section
from fmae_eval.report.layers import Layers, layered_png
from fmae_eval.viz.colors import run_colors

GALLERY_FIGURE_IN = 3.4  # shown about 300 pixels wide: the scale bar stays legible
GALLERY_DPI = 160  # 544 pixels: sharp when enlarged

__all__ = ["ReportConfig", "ReportResult", "build_report"]


@dataclass(frozen=True)
class ReportResult:
    """The report written: path, size in bytes, scenarios scored, scenarios drawn, training runs charted, and
    what is said of the scenarios the runs are compared on (`ScenarioCoverage.notes()`, the page says it too)."""
    out: Path
    bytes: int
    scored: int  # scenarios scored by at least one run
    gallery: int  # scenarios drawn
    training_runs: tuple[str, ...]
    notes: tuple[str, ...] = ()


def build_report(db: Database, config: ReportConfig, out: Path,
                 on_start: Callable[[int], None] | None = None,
                 on_step: Callable[[], None] | None = None) -> ReportResult:
    """Writes the report of `config.runs` to `out`.

    Progress: `on_start(total)` with the number of steps (gallery and drill-down scenes read, figures
    drawn), called again with the exact number once the gallery is chosen; `on_step()` after each.
    """
    from fmae_eval.report.render import render  # lazy: matplotlib, through the figures: only when a report is written
    from fmae_eval.viz.charts import (  # lazy: matplotlib, through the figures: only when a report is written
        metrics_chart,
        training_figure,
    )
    from fmae_eval.viz.output import (
        figure_bytes,  # lazy: matplotlib, through the figures: only when a report is written
    )

    db.refuse_as_output(out)
    total = config.gallery_worst + config.gallery_sample
    chosen = 0 if config.choice is None or config.choice.only_leaderboard else len(SLICES)  # the families' slices
    if on_start:
        on_start(2 * total + config.drill_rows + len(SLICES) + 1 + chosen)
    with db.reader() as con:
        data: ReportData = collect(con, str(db.path), config, on_scene=on_step)
        families = collect_families(con, config, data.roles.baseline, str(db.path), on_step=on_step)
        colors = run_colors(con, config.runs, [h.name for h in data.histories])
    drawn = len(data.worst_gallery) + len(data.sample_gallery)
    if on_start:
        on_start(drawn + len(data.drill) + len(SLICES) + 1 + chosen)  # the drill-down holds the gallery's scenes
    step = on_step or (lambda: None)
    charts = {}
    for slice_name in SLICES:
        charts[slice_name] = figure_bytes(metrics_chart(data.metrics[slice_name], slice_name, config.runs,
                                                           colors.runs), "svg")
        step()
    training = figure_bytes(training_figure(data.histories, colors.training), "svg") if data.histories else None
    step()
    images: dict[int, Layers] = {}
    for entry in [*data.worst_gallery, *data.sample_gallery]:
        images[id(entry)] = layered_png(entry.scene, config.runs, GALLERY_FIGURE_IN, colors.runs, GALLERY_DPI)
        step()

    def image(entry: GalleryEntry) -> Layers:
        return images[id(entry)]

    section = "" if families is None else families_section(families, colors.runs, config.city_groups)
    page = render(data, charts, training, image, dt.datetime.now(), colors.runs, families=section)
    encoded = page.encode("utf-8")
    atomic_write(out, lambda tmp: Path(tmp).write_bytes(encoded))
    return ReportResult(Path(out), len(encoded), data.scored, len(images),
                        tuple(h.name for h in data.histories),
                        (tuple(data.scenarios.notes()) if data.scenarios is not None else ())
                        + (tuple(families.notes()) if families is not None else ()))
