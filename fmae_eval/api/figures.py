"""What fmae draws: `report`, the self-contained HTML page comparing runs; what `fmae report` runs."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from fmae_eval.database.db import Database
from fmae_eval.defaults import REPORT_GALLERY_SAMPLE, REPORT_GALLERY_WORST, REPORT_WORST_TABLE_ROWS
from fmae_eval.errors import FmaeError

if TYPE_CHECKING:
    from fmae_eval.report import ReportResult

CityGroups = Sequence[str | tuple[str, Sequence[str]]]


def _city_groups(city_groups: CityGroups | None) -> tuple[tuple[str, tuple[str, ...]], ...]:
    """Groups as "name=city,city" or (name, cities); None: the paper's two (as `metrics` takes them)."""
    from fmae_eval.metrics import DEFAULT_CITY_GROUPS, parse_city_group

    if city_groups is None:
        return DEFAULT_CITY_GROUPS
    return tuple(parse_city_group(g) if isinstance(g, str) else (g[0], tuple(g[1])) for g in city_groups)


def report(db: str | Path | Database, runs: Sequence[str], out: str | Path, *, city_groups: CityGroups | None = None,
           gallery_worst: int = REPORT_GALLERY_WORST, gallery_sample: int = REPORT_GALLERY_SAMPLE, seed: int = 0,
           worst_rows: int = REPORT_WORST_TABLE_ROWS, train_runs: Sequence[str] = (),
           on_start: Callable[[int | None], None] | None = None,
           on_step: Callable[[], None] | None = None) -> "ReportResult":
    """`fmae report`: one self-contained HTML page at `out` comparing `runs` of `db` overall and for every
    slice, with the training curves of `train_runs` and of those behind the runs' checkpoints, a table of
    the first run's `worst_rows` worst scenarios and a gallery of its `gallery_worst` worst and of
    `gallery_sample` others drawn at random (`seed`).

    `city_groups`: for the city_group slice, as `metrics` takes them (None: the paper's two).
    `on_start(None)` is called once the options are checked, then `on_start(total)` with the number of
    steps (again once the gallery is chosen), `on_step()` after each. Raises FmaeError for an `out` that is not an .html file, a database that
    cannot be opened, or unknown runs."""
    from fmae_eval.report import ReportConfig, build_report

    out = Path(out)
    if out.suffix.lower() not in (".html", ".htm"):
        raise FmaeError(f"--out {out}: the report is an HTML file; give a name ending in .html")
    config = ReportConfig(runs=tuple(runs), city_groups=_city_groups(city_groups), gallery_worst=gallery_worst,
                          gallery_sample=gallery_sample, seed=seed, worst_rows=worst_rows, train_runs=tuple(train_runs))
    database = (db if isinstance(db, Database) else Database(db)).require()
    if on_start is not None:
        on_start(None)
    return build_report(database, config, out, on_start=on_start, on_step=on_step)
