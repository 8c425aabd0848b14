"""`fmae report`: one self-contained HTML page comparing runs.

- `collect`: the numbers and scenes, read through one read-only connection;
- `sections`: the runs by task, one section of the page each (`fmae_eval/report/sections.py`);
- `render`: the HTML (report.css and report.js are inlined; figures are inline SVG and PNG);
- `build_report`: collect each section, draw, render, write atomically.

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
from fmae_eval.report.sections import Section, report_sections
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
    scored: int  # scenarios scored by at least one run, added over the sections (a scenario of both tasks twice)
    gallery: int  # scenarios drawn
    training_runs: tuple[str, ...]
    notes: tuple[str, ...] = ()


def build_report(db: Database, config: ReportConfig, out: Path,
                 on_start: Callable[[int], None] | None = None,
                 on_step: Callable[[], None] | None = None) -> ReportResult:
    """Writes the report of `config.runs` to `out`: one section per task of the runs (`sections.py`).

    Progress: `on_start(total)` with the number of steps (gallery and drill-down scenes read, figures
    drawn), called again with the exact number once the galleries are chosen; `on_step()` after each.
    """
    from fmae_eval.report.render import SectionView, render  # lazy: matplotlib, through the figures
    from fmae_eval.viz.charts import (  # lazy: matplotlib, through the figures: only when a report is written
        metrics_chart,
        training_figure,
    )
    from fmae_eval.viz.output import (
        figure_bytes,  # lazy: matplotlib, through the figures: only when a report is written
    )

    db.refuse_as_output(out)
    chosen = 0 if config.choice is None or config.choice.only_leaderboard else len(SLICES)  # the families' slices
    with db.reader() as con:
        sections = report_sections(con, config)
        total = len(sections) * (config.gallery_worst + config.gallery_sample)
        if on_start:
            on_start(2 * total + len(sections) * (config.drill_rows + len(SLICES) + 1) + chosen)
        collected: list[tuple[Section, ReportData]] = [
            (s, collect(con, str(db.path), s.config, on_scene=on_step, task=s.task)) for s in sections]
        # the families group the runs by task themselves; the first part's baseline is theirs where it is one
        families = collect_families(con, config, collected[0][1].roles.baseline, str(db.path), on_step=on_step)
        colors = run_colors(con, config.runs, [h.name for _, d in collected for h in d.histories])
    drawn = sum(len(d.worst_gallery) + len(d.sample_gallery) for _, d in collected)
    if on_start:
        on_start(drawn + sum(len(d.drill) + len(SLICES) + 1 for _, d in collected) + chosen)  # the drill-down holds the gallery's
    step = on_step or (lambda: None)
    views = []
    images: dict[int, Layers] = {}
    for section, data in collected:
        charts = {}
        for slice_name in SLICES:
            charts[slice_name] = figure_bytes(metrics_chart(data.metrics[slice_name], slice_name, data.config.runs,
                                                            colors.runs, task=section.task), "svg")
            step()
        training = (figure_bytes(training_figure(data.histories, colors.training), "svg") if data.histories
                    else None)
        step()
        for entry in [*data.worst_gallery, *data.sample_gallery]:
            images[id(entry)] = layered_png(entry.scene, data.config.runs, GALLERY_FIGURE_IN, colors.runs, GALLERY_DPI)
            step()
        views.append(SectionView(data, charts, training, section.prefix, section.titled))

    def image(entry: GalleryEntry) -> Layers:
        return images[id(entry)]

    section = "" if families is None else families_section(families, colors.runs, config.city_groups)
    page = render(views, image, dt.datetime.now(), colors.runs, families=section)
    encoded = page.encode("utf-8")
    atomic_write(out, lambda tmp: Path(tmp).write_bytes(encoded))
    notes = [line for _, d in collected if d.scenarios is not None for line in d.scenarios.notes()]
    notes += list(families.notes()) if families is not None else []
    return ReportResult(Path(out), len(encoded), sum(d.scored for _, d in collected), len(images),
                        tuple(dict.fromkeys(h.name for _, d in collected for h in d.histories)), tuple(notes))
