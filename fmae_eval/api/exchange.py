"""What leaves fmae and what comes back in: `export_mcap` (scenarios and forecasts as one MCAP log
for Foxglove) and `import_parts` (a run staged by `fmae predict` and kept when the database stayed
locked); what `fmae export mcap` and `fmae import parts` run."""

from __future__ import annotations

import shutil
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from fmae_eval.database.db import Database

if TYPE_CHECKING:
    from fmae_eval.exports.mcap import ExportSummary
    from fmae_eval.predict.store import RunInfo, RunWrite


def import_parts(folder: str | Path, db: str | Path | Database) -> tuple["RunInfo", "RunWrite"]:
    """The run staged in `folder` (run.json and part-*.parquet) written into `db` in one transaction,
    with predict's checks; the folder is removed when fmae kept it on purpose. Returns the run's
    RunInfo and what was written (scenarios with non-finite forecasts left out, as in predict).

    Raises FmaeError for a folder without run.json (incomplete) or a database that cannot be written."""
    from fmae_eval.predict.staging import KEPT_FILE, dataset_of, read_complete
    from fmae_eval.predict.store import store_staged

    folder = Path(folder)
    info, rejected, parts = read_complete(folder)
    database = db if isinstance(db, Database) else Database(db)
    with database.require().writer() as con:
        written = store_staged(con, info, dataset_of(parts), rejected)
    if (folder / KEPT_FILE).exists():
        shutil.rmtree(folder, ignore_errors=True)
    return info, written


def export_mcap(db: str | Path | Database, out: str | Path, *, scenario_ids: Sequence[str] = (),
                split: str | None = None, city: str | None = None, runs: Sequence[str] = (),
                log_id: str | None = None, scene: bool = True, objects_topic: str | None = None,
                map_topic: str | None = None, on_start: Callable[[int], None] | None = None,
                on_progress: Callable[[int], None] | None = None, force: bool = False) -> "ExportSummary":
    """The scenarios `scenario_ids` (or every scenario of `split`, of one `city`) of `db` as one MCAP
    log in the fmae profile at `out`, with the forecasts of `runs` drawn for Foxglove.

    `on_start(n)` is told how many scenarios will be written once they are chosen, `on_progress(k)`
    as each k are. The file is written beside `out` and renamed into place when complete.
    Raises FmaeError for scenarios of several cities, unknown runs, an `out` that is the database,
    or one that is another DuckDB database unless `force`."""
    from fmae_eval.exports.mcap import ExportConfig, plan_export, write_export
    from fmae_eval.sources.mcap.profile import MAP_TOPIC, OBJECTS_TOPIC

    database = db if isinstance(db, Database) else Database(db)
    config = ExportConfig(db=database, out=Path(out), scenario_ids=tuple(scenario_ids), split=split, city=city,
                          runs=tuple(runs), log_id=log_id, scene=scene, objects_topic=objects_topic or OBJECTS_TOPIC,
                          map_topic=map_topic or MAP_TOPIC, force=force)
    plan = plan_export(config)
    if on_start is not None:
        on_start(len(plan.placements))
    return write_export(plan, on_progress=on_progress)
