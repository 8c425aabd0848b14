"""The metric families' SQL of another revision beside the current one, in the same process and on the same
database, so that a bench can time both interleaved and check they give the same numbers.

`Before(rev)` reads, with `git show`, the family fragments of `rev` (fmae_eval/sql/internal/family_*.sql) and
its macros (schemas/macros/*.sql) that differ from the working tree's; `define(con)` creates those
macros as temporary ones under the name + "_before" (every call of them in the old texts renamed alike),
and `active()` is a context in which `compute_metrics` builds the families' queries from the old
fragments (and passes the parameters they read that the current ones no longer do). Used by
bench/metrics_bench.py and bench/multiagent_metrics_bench.py `--before REV`.
"""

from __future__ import annotations

import re
import subprocess
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow as pa

from fmae_eval import metrics
from fmae_eval.constants import (
    AV2_MAP_LATERAL_THRESHOLDS_M,
    AV2_MAP_LONGITUDINAL_THRESHOLDS_M,
    WOMD_SPEED_SCALE_BOUNDS_MPS,
    WOMD_SPEED_SCALES,
)
from fmae_eval.database.db import connect
from fmae_eval.database.mode_scores import score_modes, task_scores
from fmae_eval.sql import families
from fmae_eval.tasks import Task
from fmae_eval.vocabulary import MetricChoice

REPO = Path(__file__).resolve().parent.parent
FRAGMENTS = "fmae_eval/sql/internal"
MACROS = "schemas/macros"

# parameters an older fragment may read that the current FAMILY_RELATIONS no longer pass, by family
OLD_PARAMETERS: dict[str, dict[str, object]] = {
    "map": {"map_lateral_thresholds_m": list(AV2_MAP_LATERAL_THRESHOLDS_M),
            "map_longitudinal_thresholds_m": list(AV2_MAP_LONGITUDINAL_THRESHOLDS_M),
            "map_speed_scale_bounds_mps": list(WOMD_SPEED_SCALE_BOUNDS_MPS),
            "map_speed_scales": list(WOMD_SPEED_SCALES)},
}


def _git(*args: str) -> str:
    return subprocess.run(["git", *args], cwd=REPO, check=True, capture_output=True, text=True).stdout


class Before:
    """The family fragments of revision `rev` and its macros that differ from the working tree's."""

    def __init__(self, rev: str) -> None:
        self.rev = rev
        changed = [p for p in _git("diff", "--name-only", rev, "--", MACROS).split() if p.endswith(".sql")]
        at_rev = set(_git("ls-tree", "--name-only", rev, f"{MACROS}/", f"{FRAGMENTS}/").split())
        macros = {p: _git("show", f"{rev}:{p}") for p in changed if p in at_rev}  # macros the revision has
        self.names = sorted({m for text in macros.values()
                             for m in re.findall(r"create\s+or\s+replace\s+macro\s+(\w+)", text, re.IGNORECASE)})
        self.macros = [self._renamed(text) for text in macros.values()]
        self.fragments = {Path(p).stem: self._renamed(_git("show", f"{rev}:{p}")) for p in sorted(at_rev)
                          if p.startswith(f"{FRAGMENTS}/family_") and p.endswith(".sql")}

    def _renamed(self, text: str) -> str:
        for name in self.names:
            text = re.sub(rf"\b{name}\(", f"{name}_before(", text)
        return re.sub(r"create\s+or\s+replace\s+macro", "create or replace temporary macro", text, flags=re.IGNORECASE)

    def define(self, con) -> None:
        """The old macros, as temporary macros named NAME_before, on `con`."""
        for text in self.macros:
            con.execute(text)

    @contextmanager
    def active(self) -> Iterator[None]:
        """Within it, `compute_metrics` composes the families from the old fragments."""
        internal, parameters = families.internal, metrics.family_parameters

        def old_parameters(choice: MetricChoice) -> dict[str, object]:
            found = parameters(choice)
            for family, extra in OLD_PARAMETERS.items():
                fragment = self.fragments.get(f"family_{family}", "")
                if family in choice.families:  # those the old fragment reads
                    found |= {name: value for name, value in extra.items() if f"${name}" in fragment}
            return found

        families.internal = lambda name: self.fragments.get(name) or internal(name)
        metrics.family_parameters = old_parameters
        try:
            yield
        finally:
            families.internal, metrics.family_parameters = internal, parameters


def differences(old: pa.Table, new: pa.Table) -> tuple[int, float]:
    """(values that differ bitwise, the largest absolute difference of the numeric ones) between two results
    of the same rows and columns (NaN equal to NaN)."""
    assert old.column_names == new.column_names and old.num_rows == new.num_rows, "different tables"
    differ, largest = 0, 0.0
    for name in old.column_names:
        a, b = old.column(name).to_pylist(), new.column(name).to_pylist()
        for x, y in zip(a, b):
            same = x == y or (isinstance(x, float) and isinstance(y, float) and np.isnan(x) and np.isnan(y))
            if not same:
                differ += 1
                if isinstance(x, (int, float)) and isinstance(y, (int, float)):
                    largest = max(largest, abs(float(x) - float(y)))
                else:
                    largest = float("inf")
    return differ, largest


def interleaved(run: Callable[[], pa.Table], before: Before, repeats: int = 2) -> tuple[float, float, int, float]:
    """`run` with the old SQL and the current one in turn, `repeats` times each (old, new, old, new, ...): the
    best seconds of each, and `differences` of their last results."""
    old_times, new_times = [], []
    old = new = pa.table({})
    for _ in range(repeats):
        with before.active():
            start = time.perf_counter()
            old = run()
            old_times.append(time.perf_counter() - start)
        start = time.perf_counter()
        new = run()
        new_times.append(time.perf_counter() - start)
    differ, largest = differences(old, new)
    return min(old_times), min(new_times), differ, largest


def interleaved_scores(db: Path, task: Task, where: str, params: dict[str, object], before: Before,
                       repeats: int = 2) -> tuple[float, float]:
    """The per-mode scores of `task`'s rows matching `where` (what write_run computes once per run: `score_modes`)
    with `before`'s macros and with the current ones in turn (old, new, old, new), each in a transaction rolled
    back: the best seconds of each. A score whose macro the revision lacks or leaves unchanged is timed with
    the current macro in both."""
    old_times, new_times = [], []
    con = connect(db)
    try:
        before.define(con)
        current = task_scores(task)
        old_scores = tuple(replace(s, macro=f"{s.macro}_before") if s.macro in before.names else s for s in current)
        for _ in range(repeats):
            for scores, times in ((old_scores, old_times), (current, new_times)):
                con.execute("begin transaction")
                start = time.perf_counter()
                score_modes(con, task, where, params, scores=scores)
                times.append(time.perf_counter() - start)
                con.execute("rollback")
    finally:
        con.close()
    return min(old_times), min(new_times)


def load_average() -> str:
    """/proc/loadavg's first three fields ("" where there is none)."""
    try:
        return " ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return ""


def _normalised(table: pa.Table) -> pa.Table:
    """`table` with each list value sorted (the order of a list() aggregate is not defined)."""
    columns = {}
    for name in table.column_names:
        values = table.column(name).to_pylist()
        if any(isinstance(v, list) for v in values):
            values = [repr(sorted(v, key=repr)) if isinstance(v, list) else v for v in values]
        columns[name] = values
    return pa.table(columns)


def per_scenario_differences(con, task: Task, runs: list[str], choice: MetricChoice, before: Before) -> tuple[int, int]:
    """(rows, values that differ bitwise) between the old and the current per-scenario rows the chosen families
    aggregate (`family_scenarios`: one row per run and scenario, every family column), overall."""
    def rows() -> pa.Table:
        params = metrics._query_parameters(con, runs, "overall", metrics.DEFAULT_CITY_GROUPS, task.name, None)
        params |= metrics.family_parameters(choice)
        query = f"select * from ({families.family_scenarios(task, choice)}) order by run, scenario_id"
        return _normalised(con.sql(query, params=params).to_arrow_table())

    with before.active():
        old = rows()
    new = rows()
    return new.num_rows, differences(old, new)[0]
