"""`fmae ensemble`: several stored runs merged into one ordinary run, written by the one run store.

1. Read (a read-only connection): the members' rows in `runs` are checked, then every member's
   modes of the scenarios all of them cover, as endpoints and probabilities only (no trajectories).
2. Merge (the file closed): the pooled modes of each scenario are weighted (run weight x the
   mode's probability within its run) and merged by `fmae_eval.ensemble.combine`, all scenarios at
   once in blocks of MERGE_BLOCK.
3. Store (the write connection): the chosen modes' trajectories are joined from `predictions`
   and the run is written by `store_run` (one transaction, kind 'ensemble', the members, method
   and parameters in model_config).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Final

import duckdb
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from fmae_eval.constants import AV2_MAX_SCORED_MODES as MAX_MODES
from fmae_eval.database.db import Database
from fmae_eval.database.transaction import registered
from fmae_eval.ensemble.combine import (
    DEFAULT_ITERATIONS,
    DEFAULT_RADIUS_M,
    METHODS,
    Merged,
    merge,
)
from fmae_eval.errors import FmaeError
from fmae_eval.predict.store import RunInfo, RunWrite, store_run
from fmae_eval.tasks import SINGLE_AGENT, TASKS, Task

ENSEMBLED: Final[Task] = next(t for t in TASKS.values() if t.ensembles)
"""The task whose runs an ensemble merges and writes (Task.ensembles: one track's modes, in its predictions table)."""

ENSEMBLE_KIND: Final[str] = "ensemble"
MERGE_BLOCK: Final[int] = 2048  # scenarios merged per block: bounds the (S, N, N) distance arrays (and is faster)
NAMED_SCENARIOS: Final[int] = 3  # scenario ids an error names


@dataclass(frozen=True)
class EnsembleConfig:
    """What `fmae ensemble` was asked; `check()` refuses what makes no sense before the database is read."""

    runs: tuple[str, ...]
    out_run: str
    method: str = "kmeans"
    modes: int = MAX_MODES
    weights: tuple[float, ...] | None = None  # one per run; None: equal
    radius_m: float = DEFAULT_RADIUS_M
    iterations: int = DEFAULT_ITERATIONS
    intersect: bool = False
    replace: bool = False

    def check(self) -> None:
        """Raises FmaeError on no or repeated runs, an out-run among them, or a bad method, modes, weight, radius."""
        if not self.runs:
            raise FmaeError("give at least one --run to ensemble")
        repeated = sorted({r for r in self.runs if self.runs.count(r) > 1})
        if repeated:
            raise FmaeError(f"--run {', '.join(repeated)} given more than once; to count a run more, give it a "
                            "larger --weight")
        if self.out_run in self.runs:
            raise FmaeError(f"--out-run {self.out_run} is also a member (--run); give the ensemble a new name")
        if self.method not in METHODS:
            raise FmaeError(f"--method {self.method}: choose one of {', '.join(METHODS)}")
        if not 1 <= self.modes <= MAX_MODES:
            raise FmaeError(f"--modes {self.modes}: choose 1 to {MAX_MODES} (the AV2 metrics score at most "
                            f"{MAX_MODES})")
        if self.weights is not None:
            if len(self.weights) != len(self.runs):
                raise FmaeError(f"{len(self.weights)} --weight for {len(self.runs)} --run; give one weight per run, "
                                "in the order of the runs, or none")
            bad = [w for w in self.weights if not (math.isfinite(w) and w > 0)]
            if bad:
                raise FmaeError(f"--weight {bad[0]:g}: weights must be positive and finite")
            if not np.all(self.run_weights() > 0):  # only the ratios count; one too small beside the largest is 0
                raise FmaeError(f"--weight {min(self.weights):g} beside --weight {max(self.weights):g}: their ratio is "
                                "beyond what a double holds (only the ratios count): give weights of closer size")
        if not (math.isfinite(self.radius_m) and self.radius_m > 0):
            raise FmaeError(f"--radius {self.radius_m:g}: give a positive distance in metres")
        if self.iterations < 0:
            raise FmaeError(f"--iterations {self.iterations}: give 0 or more")

    def run_weights(self) -> np.ndarray:
        """(M,) the members' weights, normalised to sum to 1."""
        weights = np.ones(len(self.runs)) if self.weights is None else np.asarray(self.weights, np.float64)
        weights = weights / weights.max()  # first to at most 1: the sum of huge weights would overflow to inf
        return weights / weights.sum()

    def model_config(self, members: list[dict], left_out: int) -> dict:
        """The run's model_config: {"ensemble": {method, modes, radius_m[, iterations], members, intersect, ...}}."""
        parameters = {"radius_m": self.radius_m, **({"iterations": self.iterations} if self.method == "kmeans" else {})}
        return {"ensemble": {"method": self.method, "modes": self.modes, **parameters, "members": members,
                             "intersect": self.intersect, "scenarios_left_out": left_out}}


@dataclass
class EnsembleResult:
    """What `fmae ensemble` stored, scenarios left out, pooled modes per scenario, and seconds per stage."""
    write: RunWrite
    left_out: int  # scenarios some member lacks (left out under --intersect)
    pooled_modes: int  # member modes per scenario before merging (at most)
    seconds: dict[str, float] = field(default_factory=dict)  # read, merge, store


@dataclass(frozen=True)
class _Pooled:
    """The members' modes of the common scenarios, side by side: slot r * K + mode of run r."""

    scenario_ids: np.ndarray  # (S,) object
    endpoints: np.ndarray  # (S, M*K, 2)
    weights: np.ndarray  # (S, M*K), each scenario's valid weights sum to 1
    valid: np.ndarray  # (S, M*K) bool
    modes_per_run: int  # K


def _members(con: duckdb.DuckDBPyConnection, config: EnsembleConfig) -> list[dict]:
    """The members' rows in `runs`, checked; FmaeError for an unknown, multi-agent or too narrow run, or an
    existing --out-run without --replace."""
    known = {row[0]: row[1:] for row in con.execute(
        "select run, kind, coalesce(task, $single), num_modes, num_scenarios, checkpoint_path from runs",
        {"single": SINGLE_AGENT}).fetchall()}
    missing = [r for r in config.runs if r not in known]
    if missing:
        listed = ", ".join(sorted(known)) or "none yet (create one with `fmae predict` or `fmae import submission`)"
        raise FmaeError(f"no run named {', '.join(missing)} in the database; runs: {listed}")
    if config.out_run in known and not config.replace:
        raise FmaeError(f"run {config.out_run} already exists; pass --replace to replace it, or choose another "
                        "--out-run")
    members = []
    for run, weight in zip(config.runs, config.run_weights()):
        kind, task, num_modes, num_scenarios, path = known[run]
        if task not in TASKS or not TASKS[task].ensembles:
            raise FmaeError(f"run {run} is a {task} run; ensembles merge {ENSEMBLED.name} ({ENSEMBLED.tracks}) "
                            "runs only")
        if num_modes < config.modes:
            raise FmaeError(f"run {run} has {num_modes} mode{'s' if num_modes != 1 else ''} per scenario, fewer "
                            f"than --modes {config.modes}; leave it out or pass --modes {num_modes}")
        members.append({"run": run, "weight": float(weight), "kind": kind, "num_modes": int(num_modes),
                        "num_scenarios": int(num_scenarios), "checkpoint_path": path})
    return members


# `run in ($run0, $run1, ...)` rather than list_contains($runs, run): DuckDB pushes an IN list into the
# scan, which makes reading the members' rows about three times cheaper
_MEMBER_ROWS = ENSEMBLED.predictions_table + " where run in ({runs})"

_COVERAGE_SQL = """
select scenario_id, list(distinct run order by run) as runs
from {member_rows}
group by scenario_id having count(distinct run) < $num_runs
"""

_POOLED_SQL = """
select scenario_id, run, mode, probability, x[60] as end_x, y[60] as end_y from {member_rows}
"""


def _sql(template: str, config: EnsembleConfig) -> tuple[str, dict]:
    """`template` over the members' rows of predictions, and its parameters."""
    names = {f"run{i}": run for i, run in enumerate(config.runs)}
    member_rows = _MEMBER_ROWS.format(runs=", ".join(f"${name}" for name in names))
    return template.format(member_rows=member_rows), names


def _coverage(con: duckdb.DuckDBPyConnection, config: EnsembleConfig) -> int:
    """Scenarios some member lacks; FmaeError naming them unless --intersect."""
    runs = list(config.runs)
    query, params = _sql(_COVERAGE_SQL, config)
    partial = con.execute(query, {**params, "num_runs": len(runs)}).fetchall()
    if partial and not config.intersect:
        lacking = []
        for run in runs:
            ids = sorted(s for s, present in partial if run not in present)
            if ids:
                more = f" and {len(ids) - NAMED_SCENARIOS} more" if len(ids) > NAMED_SCENARIOS else ""
                lacking.append(f"{run} lacks {len(ids)} ({', '.join(ids[:NAMED_SCENARIOS])}{more})")
        raise FmaeError(f"the runs cover different scenarios: {len(partial)} are not in every run: "
                        f"{'; '.join(lacking)}; pass --intersect to ensemble only the scenarios every run covers")
    return len(partial)


def _codes(column: pa.ChunkedArray) -> tuple[np.ndarray, pa.Array]:
    """(R,) each row's index into the column's distinct values, and those values (in order of appearance)."""
    encoded = pc.dictionary_encode(column.combine_chunks())
    return encoded.indices.to_numpy().astype(np.int64), encoded.dictionary


def _pool(table: pa.Table, config: EnsembleConfig, modes_per_run: int) -> _Pooled:
    """Dense arrays of the members' modes (see _Pooled) of the scenarios every member covers, from the
    rows of _POOLED_SQL (numbered here rather than in SQL: a window and a join over every row cost more)."""
    num_runs = len(config.runs)
    run_codes, run_names = _codes(table.column("run"))
    member = {run: i for i, run in enumerate(config.runs)}
    r = np.asarray([member[name] for name in run_names.to_pylist()], np.int64)[run_codes]
    scenario_codes, scenario_names = _codes(table.column("scenario_id"))
    present = np.zeros((len(scenario_names), num_runs), bool)
    present[scenario_codes, r] = True
    covered = present.all(axis=1)
    rows = covered[scenario_codes]
    s = (np.cumsum(covered) - 1)[scenario_codes[rows]]
    r = r[rows]
    mode = table.column("mode").to_numpy().astype(np.int64)[rows]
    num_scenarios = int(covered.sum())
    pooled = num_runs * modes_per_run
    if num_scenarios and (mode.min() < 0 or mode.max() >= modes_per_run):
        raise FmaeError(f"a member run has a mode number outside 0..{modes_per_run - 1}, which its runs row does "
                        "not allow; run `fmae check` on the database")
    scenario_ids = scenario_names.filter(pa.array(covered)).to_numpy(zero_copy_only=False)
    # each mode's probability within its run's forecast of the scenario (uniform where they sum to 0)
    probability = np.clip(table.column("probability").to_numpy()[rows], 0.0, None)
    group = s * num_runs + r
    totals = np.bincount(group, weights=probability, minlength=num_scenarios * num_runs)[group]
    counts = np.bincount(group, minlength=num_scenarios * num_runs)[group]
    within = np.where(totals > 0, probability / np.where(totals > 0, totals, 1.0), 1.0 / counts)
    slot = r * modes_per_run + mode
    endpoints = np.zeros((num_scenarios, pooled, 2))
    weights = np.zeros((num_scenarios, pooled))
    valid = np.zeros((num_scenarios, pooled), bool)
    endpoints[s, slot, 0] = table.column("end_x").to_numpy()[rows]
    endpoints[s, slot, 1] = table.column("end_y").to_numpy()[rows]
    weights[s, slot] = config.run_weights()[r] * within
    valid[s, slot] = True
    return _Pooled(scenario_ids, endpoints, weights, valid, modes_per_run)


def _merge_all(pooled: _Pooled, config: EnsembleConfig) -> Merged:
    """`merge` over every scenario, in blocks of MERGE_BLOCK (each block vectorised)."""
    parts = []
    for start in range(0, len(pooled.scenario_ids), MERGE_BLOCK):
        block = slice(start, start + MERGE_BLOCK)
        endpoints = pooled.endpoints[block]
        # relative to each scenario's weighted mean endpoint: city coordinates are large numbers
        centre = (endpoints * pooled.weights[block, :, None]).sum(axis=1, keepdims=True)
        parts.append(merge(config.method, endpoints - centre, pooled.weights[block], pooled.valid[block],
                           config.modes, config.radius_m, config.iterations))
    return Merged(*(np.concatenate([getattr(p, f) for p in parts]) for f in ("member", "probability", "keep")))


def _selection(pooled: _Pooled, merged: Merged, config: EnsembleConfig) -> pa.Table:
    """One row per output mode: which member's mode it takes, its number and probability."""
    s, c = np.nonzero(merged.keep)  # row-major: by scenario, then output mode (kept modes come first)
    slot = merged.member[s, c]
    probability = merged.probability[s, c]
    total = np.bincount(s, weights=probability, minlength=len(pooled.scenario_ids))[s]
    runs = np.asarray(config.runs, dtype=object)
    return pa.table({
        "scenario_id": pa.array(pooled.scenario_ids[s], pa.string()),
        "run": pa.array(runs[slot // pooled.modes_per_run], pa.string()),
        "member_mode": pa.array(slot % pooled.modes_per_run, pa.int8()),
        "mode": pa.array(c, pa.int8()),
        "probability": pa.array(probability / total),
    })


_ROWS_SQL = """
select s.scenario_id, p.track_id, s.mode, s.probability, p.x, p.y
from chosen_modes s
join (select * from {member_rows}) p on p.run = s.run and p.scenario_id = s.scenario_id and p.mode = s.member_mode
"""


def ensemble(db: Database, config: EnsembleConfig) -> EnsembleResult:
    """Writes run `config.out_run`, the ensemble of `config.runs`; see the module docstring."""
    config.check()
    seconds: dict[str, float] = {}
    start = time.perf_counter()
    with db.require().reader() as con:
        members = _members(con, config)
        left_out = _coverage(con, config)
        query, params = _sql(_POOLED_SQL, config)
        table = con.sql(query, params=params).to_arrow_table()
    modes_per_run = max(m["num_modes"] for m in members)
    pooled = _pool(table, config, modes_per_run)
    if len(pooled.scenario_ids) == 0:
        raise FmaeError(f"runs {', '.join(config.runs)} have no scenario in common; nothing to ensemble")
    seconds["read"] = time.perf_counter() - start
    start = time.perf_counter()
    merged = _merge_all(pooled, config)
    chosen = _selection(pooled, merged, config)
    seconds["merge"] = time.perf_counter() - start
    start = time.perf_counter()
    info = RunInfo(run=config.out_run, kind=ENSEMBLE_KIND, model_config=config.model_config(members, left_out),
                   task=ENSEMBLED.name)
    with db.writer() as con:
        _members(con, config)  # a member may have gone, or the name been taken, since the read
        query, params = _sql(_ROWS_SQL, config)
        with registered(con, chosen_modes=chosen):
            rows = con.sql(query, params=params).to_arrow_table()
        if rows.num_rows != chosen.num_rows:
            raise FmaeError("a member run changed while the ensemble was computed; run the ensemble again")
        written = store_run(con, info, rows)
    seconds["store"] = time.perf_counter() - start
    return EnsembleResult(written, left_out, pooled.endpoints.shape[1], seconds)
