"""`metrics`: the leaderboard metrics of runs, overall or by a slice, with each run's coverage;
what `fmae metrics` prints (the workspace's `metrics` is the same as a polars DataFrame)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import pyarrow as pa

from fmae_eval.database.db import Database
from fmae_eval.errors import FmaeError
from fmae_eval.tasks import SINGLE_AGENT

if TYPE_CHECKING:
    from fmae_eval.metrics import RunCoverage


@dataclass(frozen=True)
class Scores:
    """The metrics table (one row per run, or per run and slice value) and each run's coverage
    (its modes, the scenarios it forecast and those scored)."""

    table: pa.Table
    coverage: list["RunCoverage"]


def metrics(db: str | Path | Database, runs: Sequence[str], *, by: str = "overall",
            city_groups: Sequence[str | tuple[str, Sequence[str]]] | None = None, task: str = SINGLE_AGENT) -> Scores:
    """The metrics of `runs` (all of task `task`) over `db`, overall or by the slice `by`.

    `city_groups`: for by="city_group", groups as "name=city,city" or (name, cities); None: the
    paper's two groups. Raises FmaeError for an unknown slice, or naming the runs when one is
    unknown or of another task."""
    from fmae_eval.metrics import DEFAULT_CITY_GROUPS, SLICES, check_runs, compute_metrics, parse_city_group

    if by not in SLICES:
        raise FmaeError(f"by={by!r}: choose one of {', '.join(SLICES)}")
    groups = DEFAULT_CITY_GROUPS if city_groups is None else tuple(
        parse_city_group(g) if isinstance(g, str) else (g[0], tuple(g[1])) for g in city_groups)
    database = db if isinstance(db, Database) else Database(db)
    with database.reader() as con:
        coverage = check_runs(con, list(runs), task)
        table = compute_metrics(con, list(runs), by, groups, task)
    return Scores(table, coverage)
