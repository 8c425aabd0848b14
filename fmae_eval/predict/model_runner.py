"""Batched inference of a forecasting checkpoint over scenarios of the database (run by `staged_predict`).

The checkpoint's kind says the task (the `Task` whose `model_kind` it is) and how its model forecasts
(`fmae_eval.models.kinds` ModelKind.forecaster): a forecasting model forecasts the focal track
(single-agent, rows in predictions), a multi-agent model every scored track jointly (multi-agent, rows
in joint_predictions: one per scenario, scored track and joint mode). One predictor writes either.
"""

from __future__ import annotations

import tempfile
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, is_dataclass
from functools import partial
from pathlib import Path
from typing import TypeVar

import duckdb
import numpy as np
import pyarrow as pa
import torch
from rich.console import Console
from rich.markup import escape

from fmae_eval.constants import XY
from fmae_eval.database.db import Database
from fmae_eval.database.lockwait import LOCK_WAIT_S
from fmae_eval.distributed import pick_device
from fmae_eval.errors import FmaeError
from fmae_eval.failures import IngestFailure
from fmae_eval.features.constants import FeatureTask, feature_task
from fmae_eval.features.extract import ScenarioFeatures
from fmae_eval.features.fetch import StorageRanges
from fmae_eval.features.reuse import cached_or_extracted
from fmae_eval.features.sample import FeatureFailure
from fmae_eval.models.batch import collate
from fmae_eval.models.checkpoint import CheckpointInfo, load_model
from fmae_eval.models.fast.side_by_side import map_side_by_side
from fmae_eval.models.kinds import MODEL_KINDS, SceneForecast
from fmae_eval.predict.pipeline import ForecastAll, staged_predict
from fmae_eval.predict.ray_predict import RAY_BATCHES_PER_CALL, RayPredict
from fmae_eval.predict.store import (
    RunInfo,
    RunWrite,
    failure_stage,
    file_sha256,
    predictions_table,
)
from fmae_eval.tasks import MODEL_KIND_TASKS

T = TypeVar("T")
R = TypeVar("R")
C = TypeVar("C")
Payload = tuple[list[ScenarioFeatures], list[FeatureFailure]]  # a chunk read: its features, its failures
MODEL_TASKS = {kind: t.name for kind, t in MODEL_KIND_TASKS.items()}  # checkpoint model_kind -> the task it forecasts


def local_to_world(local_xy: np.ndarray, origin_xy: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """(B, ..., 2) points in each scenario's local frame -> world frame: local @ R^T + origin.

    Args:
        local_xy: (B, ..., 2) local coordinates.
        origin_xy: (B, 2) world position of each local origin (float64).
        theta: (B,) world heading of each local x axis.
    """
    cos, sin = np.cos(theta), np.sin(theta)
    shape = (-1,) + (1,) * (local_xy.ndim - 2)
    x, y = local_xy[..., 0], local_xy[..., 1]
    world_x = cos.reshape(shape) * x - sin.reshape(shape) * y + origin_xy[:, 0].reshape(shape)
    world_y = sin.reshape(shape) * x + cos.reshape(shape) * y + origin_xy[:, 1].reshape(shape)
    return np.stack([world_x, world_y], axis=-1)


def _plain(config: object) -> object:
    return asdict(config) if is_dataclass(config) and not isinstance(config, type) else config


def checkpoint_task(checkpoint: Path, model_kind: str, task: str | None) -> str:
    """The task a checkpoint of `model_kind` forecasts; FmaeError when it cannot forecast or `task`
    (the --task asked for, None: whatever it was trained for) is another."""
    if model_kind not in MODEL_TASKS:
        raise FmaeError(f"{checkpoint}: a {model_kind} checkpoint cannot forecast; fine-tune it first "
                        "(`fmae train finetune --init ...`, with --task multi-agent for the multi-agent task)")
    trained = MODEL_TASKS[model_kind]
    if task is not None and task != trained:
        raise FmaeError(f"{checkpoint}: is a {trained} model, but --task {task} was asked; pass --task {trained} "
                        f"(or leave --task out), or train a {task} model (`fmae train finetune|scratch --task {task}`)")
    return trained


def predict_checkpoint(db: Database, checkpoint: Path, run: str, scenario_ids: list[str], batch_size: int,
                       console: Console, lock_wait_s: float = LOCK_WAIT_S, task: str | None = None,
                       device: str | None = "cpu", bf16: bool = False, ray: RayPredict | None = None) -> RunWrite:
    """Forecasts `scenario_ids` with `checkpoint` and writes run `run`: the focal track, or with a
    multi-agent checkpoint every scored track jointly (`task`, when given, must be the checkpoint's).

    Features are read through short read-only connections (from the task's feature cache where it is
    current, `fmae features build`; extracted from the raw tables otherwise) and the forecasts staged on disk
    (`staged_predict`), so other processes can write the database while the model runs.
    A scenario whose forecast is not finite (NaN or infinite positions or probabilities) is left
    out of the run and recorded in ingest_errors (stage predict, source the checkpoint); the
    result lists them. With none left, the old run stays (`EmptyRunError`).
    The model runs on `device` (``--device``: cpu, cuda, cuda:N, None for the GPU if any; checked before
    anything is read), under bfloat16 autocast with `bf16`, through its fast inference path either way.
    `ray`: on Ray actors instead (`RayPredict`: their number and GPU share), the model loaded once per actor.
    """
    torch_device = pick_device("cpu" if ray is not None else device)
    model, info = load_model(checkpoint)
    spec = feature_task(checkpoint_task(checkpoint, info.model_kind, task))
    if info.feature_version is not None and str(info.feature_version) != str(spec.version):
        console.print(f"[yellow]note:[/] {escape(str(checkpoint))} was trained on {spec.task.qualified('features')} "
                      f"{info.feature_version}; this fmae extracts {spec.version}")
    return predict_forecasts(db, checkpoint, model.to(torch_device), info, spec, run, scenario_ids, batch_size, console,
                             lock_wait_s, bf16, ray)


def forecast_rows(features: list[ScenarioFeatures],
                  forecast: SceneForecast) -> tuple[list[str], list[str], np.ndarray, np.ndarray]:
    """One batch's forecasts as (scenario ids, track ids, xy, probabilities), one entry per scenario and
    forecast track (``SceneForecast.agents``), in scene then agent order: xy (R, K, 60, 2) world frame,
    probabilities (R, K) of the scenario's modes (joint worlds)."""
    origin = np.array([f.origin_xy for f in features], dtype=np.float64)
    theta = np.array([f.theta for f in features], dtype=np.float64)
    world = local_to_world(forecast.y_hat.double().cpu().numpy(), origin, theta)  # (B, K, A, 60, 2)
    probabilities = torch.softmax(forecast.pi.double(), dim=-1).cpu().numpy()
    agents = forecast.agents.cpu().numpy()
    scenes, slots = np.nonzero(agents >= 0)
    ids = [features[b].scenario_id for b in scenes]
    tracks = [features[b].track_ids[n] for b, n in zip(scenes, agents[scenes, slots])]
    return ids, tracks, world[scenes, :, slots], probabilities[scenes]


def _to_device(batch: dict, device: torch.device) -> dict:
    """The batch's tensors on `device` (the rest as it is)."""
    if device.type == "cpu":
        return batch
    return {k: v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


class ChunkForecast:
    """One chunk's forecasts from its features (what `staged_predict` calls with the file closed): the
    model's rows, and the scenarios its task could not featurise as rejections. The same object runs in
    this process and, with `--engine ray`, once per Ray actor (`actor_forecast`)."""

    def __init__(self, model: torch.nn.Module, model_kind: str, spec: FeatureTask, source: str, batch_size: int,
                 bf16: bool = False) -> None:
        kind = MODEL_KINDS[model_kind]
        if kind.forecaster is None:  # checkpoint_task refused it: a kind without a task forecasts nothing
            raise FmaeError(f"{source}: a {kind.name} checkpoint cannot forecast")
        first = next(model.parameters(), None)
        self.device = first.device if first is not None else torch.device("cpu")
        self.forecaster = kind.forecaster(model.eval())
        self.spec = spec
        self.source = source
        self.batch_size = batch_size
        self.bf16 = bf16

    def __call__(self, payload: Payload) -> tuple[pa.Table, list[IngestFailure]]:
        """The prediction rows of `payload`'s featurised scenarios and its failures as rejections."""
        rejected, parts = self._split(payload)
        return self._rows(_map_batches(self._batch_rows, parts, self.device), rejected)

    def forecast_all(self, payloads: Iterator[Payload]) -> Iterator[tuple[pa.Table, list[IngestFailure]]]:
        """`map(self, payloads)`, the batches of consecutive chunks streamed through the same threads
        (`_stream_batches`): no thread waits at a chunk's end for the chunk's last batch."""
        split = (self._split(payload) for payload in payloads)
        for rejected, done in _stream_batches(self._batch_rows, split, self.device):
            yield self._rows(done, rejected)

    def _split(self, payload: Payload) -> tuple[list[IngestFailure], list[list[ScenarioFeatures]]]:
        """`payload`'s failures as rejections, and its featurised scenarios cut into batches."""
        features, failures = payload
        rejected = [IngestFailure(self.source, f.scenario_id, failure_stage("checkpoint"),
                                  f"{self.spec.task.qualified('features')}: {f.error}")
                    for f in failures]
        return rejected, [features[b : b + self.batch_size] for b in range(0, len(features), self.batch_size)]

    def _rows(self, done: list[tuple[list[str], list[str], np.ndarray, np.ndarray]],
              rejected: list[IngestFailure]) -> tuple[pa.Table, list[IngestFailure]]:
        """A chunk's prediction rows from its batches' (`_batch_rows`, in order), with its rejections."""
        if not done:
            return predictions_table([], [], np.zeros((0, 1, self.spec.task.future_steps, XY)), np.zeros((0, 1))), rejected
        ids = [i for part_ids, _, _, _ in done for i in part_ids]
        tracks = [t for _, part_tracks, _, _ in done for t in part_tracks]
        return predictions_table(ids, tracks, np.concatenate([d[2] for d in done]),
                                 np.concatenate([d[3] for d in done])), rejected

    def _batch_rows(self, part: list[ScenarioFeatures]) -> tuple[list[str], list[str], np.ndarray, np.ndarray]:
        """One batch's forecast rows (`forecast_rows`); inference mode and autocast are per thread, so set here."""
        device = self.device
        with torch.inference_mode(), torch.autocast(device.type, dtype=torch.bfloat16, enabled=self.bf16):
            batch = _to_device(collate([f.to_sample() for f in part]), device)
            return forecast_rows(part, self.forecaster(batch))


def _map_batches(work: Callable[[T], R], parts: list[T], device: torch.device) -> list[R]:
    """`work` over `parts`, in order. On the CPU, S = min(T, len(parts)) batches at a time, each on a thread
    of its own with T // S torch threads (``map_side_by_side``): separate batches need no waiting between
    them (measured: docs/performance.md, "fmae predict's own time"); elsewhere one after the other."""
    if device.type != "cpu":
        return [work(part) for part in parts]
    return map_side_by_side(work, parts)


def _stream_batches(work: Callable[[T], R], chunks: Iterator[tuple[C, list[T]]],
                    device: torch.device) -> Iterator[tuple[C, list[R]]]:
    """For each (tag, parts) of `chunks`, in order: the tag and `work` over its parts, in order. On the CPU
    with T > 1 torch threads, as `_map_batches` runs one chunk but across chunks: T threads of one torch
    thread each take the parts as they come, the next chunk's queued behind this one's (taken from
    `chunks` before this one's results are given), so that a thread done with its last part of a chunk
    goes on with the next chunk's first instead of waiting for the chunk's slowest part. A chunk of fewer
    than T parts, with the threads idle (a run of one small chunk), runs as `_map_batches` runs it."""
    threads = torch.get_num_threads()
    if device.type != "cpu" or threads < 2:
        for tag, parts in chunks:
            yield tag, [work(part) for part in parts]
        return
    pending: deque[tuple[C, list[Future[R]]]] = deque()
    torch.set_num_threads(1)  # before the threads' first operation: theirs from then on
    pool = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="fmae-forecast")
    try:
        for tag, parts in chunks:
            if not pending and len(parts) < threads:
                torch.set_num_threads(threads)
                try:
                    done = _map_batches(work, parts, device)
                finally:
                    torch.set_num_threads(1)
                yield tag, done
                continue
            pending.append((tag, [pool.submit(work, part) for part in parts]))
            while len(pending) > 1:
                first, futures = pending.popleft()
                yield first, [future.result() for future in futures]
        while pending:
            first, futures = pending.popleft()
            yield first, [future.result() for future in futures]
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
        torch.set_num_threads(threads)


def actor_forecast(checkpoint: bytes, source: str, task: str, batch_size: int, bf16: bool,
                   device: str) -> ChunkForecast:
    """A Ray actor's `ChunkForecast` (`--engine ray`): the checkpoint's bytes (sent by the driver, so
    the workers need not see its file) loaded once, checked as a local load is, onto `device`."""
    with tempfile.TemporaryDirectory(prefix="fmae-actor-") as folder:
        path = Path(folder) / "checkpoint.pt"
        path.write_bytes(checkpoint)
        model, info = load_model(path)
    return ChunkForecast(model.to(pick_device(device)), info.model_kind, feature_task(task), source, batch_size, bf16)


def predict_forecasts(db: Database, checkpoint: Path, model: torch.nn.Module, info: CheckpointInfo, spec: FeatureTask,
                      run: str, scenario_ids: list[str], batch_size: int, console: Console,
                      lock_wait_s: float = LOCK_WAIT_S, bf16: bool = False,
                      ray: RayPredict | None = None) -> RunWrite:
    """Forecasts of `spec`'s task by `model` (of `info.model_kind`, its ``ModelKind.forecaster``), one row
    per scenario, forecast track and mode (world frame), in the task's predictions table. A scenario that
    cannot be featurised for the task is left out and recorded in ingest_errors (stage predict) where the
    kind says so (``ModelKind.leaves_out_unfeaturisable``: the multi-agent task, e.g. without a scored
    track); otherwise it fails the run (the single-agent task). Batches go to the device of `model`'s
    parameters; `bf16`: the model runs under bfloat16 autocast there. `ray`: the forecasts are made by
    Ray actors, each holding the model once (`RayPredict`); the features are read here either way."""
    kind = MODEL_KINDS[info.model_kind]
    source = str(Path(checkpoint).resolve())
    forecast = ChunkForecast(model, info.model_kind, spec, source, batch_size, bf16)
    info_row = RunInfo(run=run, kind="checkpoint", checkpoint_path=source, checkpoint_sha256=file_sha256(checkpoint),
                       model_config={"kind": info.model_kind, "format": info.source_format,
                                     "config": _plain(info.model_config), "feature_version": info.feature_version},
                       task=spec.name)

    def read(con: duckdb.DuckDBPyConnection, chunk: list[str],
             ranges: StorageRanges) -> tuple[list[ScenarioFeatures], list[FeatureFailure]]:
        features, failures = cached_or_extracted(con, chunk, ranges, spec)  # current cache rows, the rest extracted
        if failures and not kind.leaves_out_unfeaturisable:
            raise FmaeError(f"cannot featurise {len(failures)} scenario(s): {failures[0].message()}")
        return features, failures

    forecast_all: ForecastAll = forecast.forecast_all
    chunk_size = None
    if ray is not None:
        chunk_size = batch_size * RAY_BATCHES_PER_CALL
        make = partial(actor_forecast, Path(checkpoint).read_bytes(), source, spec.name, batch_size, bf16,
                       ray.device)
        forecast_all = ray.forecasts(make)
    # the reads (the cache and raw tables, `cached_or_extracted`) use no macro or view
    return staged_predict(db, info_row, scenario_ids, read, forecast, console, lock_wait_s, chunk_size=chunk_size,
                          forecast_all=forecast_all, sql_objects=False)
