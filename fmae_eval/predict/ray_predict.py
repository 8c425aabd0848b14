"""`fmae predict --engine ray` (docs/cluster.md): the forecasts made by Ray actors, the run written here.

The driver reads every chunk from the database as a local predict does (short read-only spans,
`fmae_eval.predict.pipeline`) and sends it to a pool of actors (`fmae_eval.ingest.engine.map_on_actors`),
each of which holds the model once (`--num-actors`, `--num-gpus-per-actor`; CPU when no GPU is asked
for). The forecasts come back in the order the chunks were sent, are staged as Parquet parts by the
driver and written by the one `store_staged` transaction, so a retried chunk (its actor's process
died, Ray restarted it) is staged once, and a killed driver leaves only a staging folder that the next
predict removes. The database is only ever opened on the driver.

The constant-velocity baseline is SQL: the driver reads each chunk's rows at the task's current step
(`cv_inputs`) and an actor runs the task's own fragment over them in an in-memory DuckDB
(`CvForecast`), so the forecasts are the local ones to the bit.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from functools import partial
from typing import Any

import duckdb
import pyarrow as pa

from fmae_eval import sql
from fmae_eval.database.sandbox import open_duckdb
from fmae_eval.database.schema import define_sql_constants
from fmae_eval.database.transaction import registered
from fmae_eval.errors import FmaeError
from fmae_eval.ingest.engine import Engine, map_on_actors
from fmae_eval.tasks import TASKS

RAY_BATCHES_PER_CALL = 8  # forward passes (of --batch-size scenarios) per actor call: 256 scenarios by default
RAY_CV_CHUNK = 2048  # scenarios per actor call of the constant-velocity baseline (its rows at one step)


@dataclass(frozen=True)
class RayPredict:
    """Where `fmae predict --engine ray` forecasts: `engine` (the cluster, `--ray-address`), `actors`
    (`--num-actors`; 0: one per cluster CPU, or per GPU share with `gpus_per_actor`), `gpus_per_actor`
    (`--num-gpus-per-actor`; 0: the actors run on CPUs)."""

    engine: Engine = field(default_factory=lambda: Engine("ray"))
    actors: int = 0
    gpus_per_actor: float = 0.0

    @property
    def device(self) -> str:
        """The torch device of each actor's model."""
        return "cuda" if self.gpus_per_actor > 0 else "cpu"

    def check(self) -> None:
        """Raises FmaeError for options the Ray engine cannot take, before any database is opened."""
        self.engine.check()
        if self.actors < 0:
            raise FmaeError(f"--num-actors {self.actors}: give a positive number (0: one per cluster CPU)")
        if self.gpus_per_actor < 0:
            raise FmaeError(f"--num-gpus-per-actor {self.gpus_per_actor:g}: give a share of a GPU (0.5, 1) or 0")
        if int(os.environ.get("WORLD_SIZE", "1")) > 1:
            raise FmaeError("--engine ray spreads predict over a Ray cluster; run it as one process, not under torchrun")

    def forecasts(self, make: Callable[[], Callable[[Any], Any]]) -> Callable[[Iterable[Any]], Iterator[Any]]:
        """What `staged_predict` calls with the chunks read: each chunk's forecast by an actor holding
        `make()`, in order."""
        return lambda payloads: map_on_actors(self.engine, make, payloads, actors=self.actors,
                                              gpus_per_actor=self.gpus_per_actor)


@dataclass(frozen=True)
class CvInputs:
    """What the constant-velocity fragment of a task reads, for one chunk: the chunk's ids, its
    `scenarios` rows and its `object_states` rows at the task's current step."""

    scenario_ids: list[str]
    scenarios: pa.Table
    object_states: pa.Table


def cv_inputs(con: duckdb.DuckDBPyConnection, scenario_ids: list[str], task: str) -> CvInputs:
    """The rows `task`'s constant-velocity fragment reads for `scenario_ids`, from the database."""
    selected = pa.table({"scenario_id": pa.array(scenario_ids, pa.string())})
    with registered(con, _fmae_cv_ids=selected):
        scenarios = con.sql("select s.* from scenarios s semi join _fmae_cv_ids i using (scenario_id)").to_arrow_table()
        states = con.sql("select o.* from object_states o semi join _fmae_cv_ids i using (scenario_id) "
                         "where o.timestep = $step", params={"step": TASKS[task].current_step}).to_arrow_table()
    return CvInputs(list(scenario_ids), scenarios, states)


class CvForecast:
    """A Ray actor's constant-velocity baseline of a task: its sql/internal/ fragment (`Task.cv_fragment`)
    run over a chunk's `CvInputs` in an in-memory DuckDB with the SQL constants."""

    def __init__(self, task: str) -> None:
        self.fragment = sql.internal(TASKS[task].cv_fragment)
        self.steps = {"current_step": TASKS[task].current_step, "future_steps": TASKS[task].future_steps}
        self.con = open_duckdb(":memory:", read_only=False, closed=True)
        define_sql_constants(self.con)

    def __call__(self, inputs: CvInputs) -> pa.Table:
        """The fragment's rows (PREDICTION_COLUMNS) for the chunk."""
        selected = pa.table({"scenario_id": pa.array(inputs.scenario_ids, pa.string())})
        with registered(self.con, selected_scenarios=selected, scenarios=inputs.scenarios,
                        object_states=inputs.object_states):
            return self.con.sql(self.fragment, params=self.steps).to_arrow_table()


def cv_actor(task: str) -> Callable[[], CvForecast]:
    """What each actor builds once for the constant-velocity baseline of `task`."""
    return partial(CvForecast, task)
