"""One run of forecasts from the selected scenarios: the checks and the choice between a checkpoint and
the constant-velocity baseline that `fmae predict` (through `fmae_eval.api.predict`) and the sweeps'
validation runs share."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from rich.console import Console

from fmae_eval.allocator import tune_for_batch_work
from fmae_eval.constants import CV_RUN_KIND
from fmae_eval.database.db import Database
from fmae_eval.database.lockwait import LOCK_WAIT_S
from fmae_eval.database.selection import ScenarioSelection, select_scenario_ids
from fmae_eval.errors import FmaeError
from fmae_eval.ingest.engine import Engine
from fmae_eval.predict.pipeline import SQL_CHUNK, staged_predict
from fmae_eval.predict.ray_predict import RAY_CV_CHUNK, CvForecast, RayPredict, cv_actor, cv_inputs
from fmae_eval.predict.store import RunInfo, RunWrite, cv_forecasts
from fmae_eval.tasks import SINGLE_AGENT, TASKS


def predict_run(db: str | Path | Database, run: str, *, checkpoint: str | Path | None = None, cv: bool = False,
                split: str | None = None, cities: Sequence[str] = (), where: str | None = None, batch_size: int = 32,
                lock_wait_s: float | None = None, console: Console | None = None,
                task: str | None = None, device: str | None = "cpu", bf16: bool = False, engine: str = "local",
                ray_address: str | None = None, ray_cpus: int = 0, num_actors: int = 0,
                num_gpus_per_actor: float = 0.0) -> RunWrite:
    """The forecasts of the selected scenarios written as run `run`: `fmae_eval.api.predict` (whose
    docstring says what each argument does)."""
    where_run = Engine(engine, ray_address, ray_cpus)
    ray: RayPredict | None = None
    if where_run.is_ray:
        ray = RayPredict(where_run, num_actors, num_gpus_per_actor)
        ray.check()
        if checkpoint is not None and device not in ("cpu", None):
            raise FmaeError(f"--device {device} goes with --engine local; with --engine ray the actors run on "
                            "--num-gpus-per-actor of a GPU each (CPUs without it)")
    else:
        where_run.check()
        if num_actors or num_gpus_per_actor:
            raise FmaeError("--num-actors and --num-gpus-per-actor go with --engine ray")
    with where_run.joined():  # Ray joined (or started) before the database is opened
        return _predict_run(db, run, checkpoint=checkpoint, cv=cv, split=split, cities=cities, where=where,
                            batch_size=batch_size, lock_wait_s=lock_wait_s, console=console, task=task,
                            device=device, bf16=bf16, ray=ray)


def _predict_run(db: str | Path | Database, run: str, *, checkpoint: str | Path | None, cv: bool,
                 split: str | None, cities: Sequence[str], where: str | None, batch_size: int,
                 lock_wait_s: float | None, console: Console | None, task: str | None, device: str | None,
                 bf16: bool, ray: RayPredict | None) -> RunWrite:
    if task is not None and task not in TASKS:
        raise FmaeError(f"task={task!r}: choose one of {', '.join(TASKS)}")
    if cv == (checkpoint is not None):
        raise FmaeError("give a checkpoint, or cv=True (--model cv) for the constant-velocity baseline, not both")
    if checkpoint is not None:
        TASKS[task or SINGLE_AGENT].built("model")
    tune_for_batch_work()
    database = db if isinstance(db, Database) else Database(db)
    wait_s = LOCK_WAIT_S if lock_wait_s is None else lock_wait_s
    ids = select_scenario_ids(database, ScenarioSelection(split=split, cities=tuple(cities), where=where))
    console = console or Console(stderr=True)
    if cv:
        spec = TASKS[task or SINGLE_AGENT]
        info = RunInfo(run=run, kind=CV_RUN_KIND, task=spec.name)
        if ray is not None:  # the rows read here, the fragment run on the actors
            return staged_predict(database, info, ids, lambda con, chunk, _: cv_inputs(con, chunk, spec.name),
                                  CvForecast(spec.name), console, wait_s, chunk_size=RAY_CV_CHUNK,
                                  forecast_all=ray.forecasts(cv_actor(spec.name)))
        return staged_predict(database, info, ids,
                              lambda con, chunk, _: cv_forecasts(con, chunk, spec), lambda rows: rows, console, wait_s,
                              chunk_size=SQL_CHUNK)
    from fmae_eval.predict.model_runner import predict_checkpoint  # lazy: torch, only for a checkpoint

    assert checkpoint is not None  # checked above: a checkpoint or cv
    return predict_checkpoint(database, Path(checkpoint), run, ids, batch_size, console, wait_s, task=task,
                              device=device, bf16=bf16, ray=ray)
