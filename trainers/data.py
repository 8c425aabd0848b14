"""Training data: the selected scenarios' features, in memory or streamed from a feature pack, and their loaders.

Missing or stale cached features of the selection are built first, by one
process with the database open for writing (``build_missing_features``). Every
process then reads its features through a read-only connection and closes it, so no process holds the database while rank 0 writes the run's
history (DuckDB allows one writer or many readers, never both). Training
batches come from a ``DistributedSampler`` (one shard per rank, reshuffled each
epoch from the run's seed); validation shards are disjoint and unpadded so
summed metrics count every scenario once.

Small selections are read into memory (``read_cached_features``); from
``STREAM_MIN_SCENARIOS`` on, rank 0 packs the cached features into flat files
beside the database once (``pack_features``) and every process, DataLoader
workers included, reads samples from them as batches ask (``PackedReader``), so
memory stays flat however large the selection. Both give the same samples in the
same order, so the same seed gives the same batches.
"""

from __future__ import annotations

import functools
import hashlib
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import duckdb
import torch
from rich.console import Console
from torch.utils.data import DataLoader, Dataset, DistributedSampler, Sampler

from fmae_eval.database.db import Database, DatabaseLockedError
from fmae_eval.database.scratch import make_folder, remove_orphans
from fmae_eval.database.selection import ScenarioSelection, select_scenario_ids
from fmae_eval.distributed import Dist
from fmae_eval.errors import FmaeError
from fmae_eval.features.cache import FeatureBuildConfig, build_features, current_ids
from fmae_eval.features.constants import feature_task
from fmae_eval.features.dataset import FeatureDataset
from fmae_eval.features.packed import PackedFeatures, write_pack_in_child
from fmae_eval.models.batch import collate
from fmae_eval.progress import rate_progress
from fmae_eval.tasks import MULTI_AGENT, SINGLE_AGENT, get_task

Sample = dict[str, Any]
LOCK_WAIT_S = 30.0  # how long reading waits for a writer of the database to finish
LOCK_RETRY_PAUSE_S = 0.5


class Samples(Protocol):
    """Samples by index, in memory: a list, or the feature cache's preloaded dataset."""

    def __len__(self) -> int: ...

    def __getitem__(self, index: int) -> Sample: ...


FeatureReader = Callable[[Database, Sequence[str]], Samples]
"""(database, scenario ids) -> one sample per id, in that order (``fmae_eval.models.batch`` contract),
read into memory with the database closed again."""


def feature_version(task: str = SINGLE_AGENT) -> str:
    """The feature extractor's version (of `task`'s features), recorded with every checkpoint."""
    return str(feature_task(task).version)


STREAM_MIN_SCENARIOS = 4096  # selections (training + validation) this large are streamed from a pack


def read_cached_features(db: Database, scenario_ids: Sequence[str], task: str = SINGLE_AGENT) -> Samples:
    """The default reader: the cached features (``build_missing_features``, ``fmae features build``), preloaded.

    Raises ``FeatureError`` (an FmaeError) naming the scenarios without current features.
    """

    return FeatureDataset(db, list(scenario_ids), preload=True, task=task)


def read_multiagent_features(db: Database, scenario_ids: Sequence[str]) -> Samples:
    """The multi-agent task's reader: its cached features (``scenario_features_multiagent``), preloaded."""
    return read_cached_features(db, scenario_ids, MULTI_AGENT)


def _ids_key(scenario_ids: Sequence[str]) -> str:
    return hashlib.sha1("\n".join(scenario_ids).encode()).hexdigest()[:16]


@dataclass(frozen=True)
class PackedReader:
    """A FeatureReader over feature packs (``fmae_eval.features.packed``) in ``folder``, one per id list:
    samples are read from files as batches ask for them, so memory does not grow with the selection."""

    folder: Path

    def __call__(self, db: Database, scenario_ids: Sequence[str]) -> Samples:
        """The pack of `scenario_ids`; raises FmaeError if it is missing or holds other scenarios."""
        pack = self.folder / _ids_key(scenario_ids)
        if not pack.is_dir():
            raise FmaeError(f"{pack}: no feature pack for these {len(scenario_ids)} scenarios (the selection "
                            f"changed while the run started?); run the command again")
        samples = PackedFeatures(pack)
        if len(samples) != len(scenario_ids) or (scenario_ids and samples.scenario_id(0) != scenario_ids[0]):
            raise FmaeError(f"{pack}: the feature pack does not hold these {len(scenario_ids)} scenarios; run the "
                            "command again")
        return samples

    def remove(self) -> None:
        """Deletes the packs folder."""
        shutil.rmtree(self.folder, ignore_errors=True)


def _pack_prefix(db: Database) -> str:
    return f".{db.path.name}.train-features-"


def pack_features(db: Database, train: ScenarioSelection, val: ScenarioSelection, console: Console) -> PackedReader:
    """Packs the selections' cached features into a folder beside the database (read-only, one
    batch in memory at a time, in a spawned process whose memory goes with it); the caller removes it (``PackedReader.remove``) when training ends."""

    train_ids, val_ids = select_run_ids(db, train, val)
    remove_orphans(db.path.parent, _pack_prefix(db))
    folder = make_folder(db.path.parent, _pack_prefix(db), "training packs its features in")
    try:
        with rate_progress("scenarios", console) as progress:
            task = progress.add_task("pack features", total=len(train_ids) + len(val_ids))
            for ids in (train_ids, val_ids):
                write_pack_in_child(db, ids, folder / _ids_key(ids), lambda n: progress.advance(task, n))
    except BaseException:
        shutil.rmtree(folder, ignore_errors=True)
        raise
    return PackedReader(folder)


def choose_reader(db: Database, train: ScenarioSelection, val: ScenarioSelection, console: Console,
                  stream_min: int | None = None, task: str = SINGLE_AGENT) -> FeatureReader:
    """In memory for a selection under ``stream_min`` scenarios (default STREAM_MIN_SCENARIOS), else a feature pack.
    A task whose features feature packs do not hold (Task.packed_features: the multi-agent task) always
    reads into memory."""
    spec = get_task(task)
    if not spec.packed_features:
        return functools.partial(read_cached_features, task=spec.name)
    train_ids, val_ids = select_run_ids(db, train, val)
    if len(train_ids) + len(val_ids) < (STREAM_MIN_SCENARIOS if stream_min is None else stream_min):
        return read_cached_features
    return pack_features(db, train, val, console)


class ScenarioSamples(Dataset):
    """Samples held in memory, in selection order."""

    def __init__(self, samples: Samples) -> None:
        self.samples = samples

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, index: int) -> Sample:
        return self.samples[index]

    def __iter__(self):
        return (self.samples[i] for i in range(len(self.samples)))


class ShardSampler(Sampler[int]):
    """Indices rank, rank + world, ... in order: disjoint, unpadded shards for evaluation."""

    def __init__(self, size: int, rank: int, world_size: int) -> None:
        self.indices = list(range(rank, size, world_size))

    def __iter__(self):
        return iter(self.indices)

    def __len__(self) -> int:
        return len(self.indices)


@dataclass(frozen=True)
class RunData:
    """A run's train and validation scenario ids and their samples."""
    train_ids: tuple[str, ...]
    val_ids: tuple[str, ...]
    train: ScenarioSamples
    val: ScenarioSamples


def _select(db: Database, selection: ScenarioSelection, what: str) -> list[str]:
    try:
        return select_scenario_ids(db, selection)
    except FmaeError as exc:
        raise FmaeError(f"{what} scenarios: {exc}") from None


def load_run_data(db: Database, train: ScenarioSelection, val: ScenarioSelection, reader: FeatureReader,
                  lock_wait_s: float = LOCK_WAIT_S) -> RunData:
    """Select both sets and read their features (read-only; nothing stays open).

    While another process writes the database (e.g. another run's rank 0 recording an
    epoch, for a moment), reading is retried for up to ``lock_wait_s`` seconds.
    """
    deadline = time.monotonic() + lock_wait_s
    while True:
        try:
            return _load_run_data(db, train, val, reader)
        except FmaeError as exc:
            if not isinstance(exc, DatabaseLockedError) or time.monotonic() > deadline:
                raise
            time.sleep(LOCK_RETRY_PAUSE_S)


def select_run_ids(db: Database, train: ScenarioSelection, val: ScenarioSelection) -> tuple[list[str], list[str]]:
    """The training and the validation scenario ids; FmaeError if either is empty or they overlap."""
    train_ids = _select(db, train, "training")
    val_ids = _select(db, val, "validation")
    overlap = set(train_ids) & set(val_ids)
    if overlap:
        raise FmaeError(
            f"{len(overlap)} scenarios are in both the training and the validation selection "
            f"(e.g. {sorted(overlap)[0]}); make --split/--cities/--where and their --val-* forms disjoint"
        )
    return train_ids, val_ids


def _without_current_features(db: Database, scenario_ids: Sequence[str], task: str = SINGLE_AGENT) -> list[str]:
    """The scenarios among ``scenario_ids`` whose cached features are missing or stale (looked up read-only)."""
    with db.reader() as con:
        try:
            current = current_ids(con, scenario_ids, task)
        except duckdb.CatalogException:  # a database from before the feature cache: nothing is current
            current = set()
    return [i for i in scenario_ids if i not in current]


def build_missing_features(db: Database, train: ScenarioSelection, val: ScenarioSelection,
                           console: Console, task: str = SINGLE_AGENT) -> int:
    """Build the cached features the selections lack (missing or stale), with a progress bar; returns how many.

    The database is opened for writing only when there is something to build, and closed
    again before anyone reads it. Batches that were built stay built; a scenario that cannot
    be featurised stops the run with an FmaeError naming it and where the others are listed.
    """

    train_ids, val_ids = select_run_ids(db, train, val)
    todo = _without_current_features(db, train_ids + val_ids, task)
    if not todo:
        return 0
    with db.writer() as con, rate_progress("scenarios", console) as progress:
        bar = progress.add_task(get_task(task).qualified("features"), total=len(todo))
        summary = build_features(con, todo, lambda n: progress.advance(bar, n), FeatureBuildConfig(task=task))
    console.print(f"features: built {summary.built} of the selection's {len(train_ids) + len(val_ids)} scenarios "
                  "(missing or stale)", highlight=False)
    if summary.failed:
        raise FmaeError(
            f"{summary.failed} selected scenarios cannot be featurised, e.g. {summary.failures[0].message()}; "
            f"all of them: fmae sql \"select * from feature_errors\" --db {db}; fix or re-ingest them, or leave "
            "them out with --where (the features built so far are kept)"
        )
    return summary.built


def _load_run_data(db: Database, train: ScenarioSelection, val: ScenarioSelection, reader: FeatureReader) -> RunData:
    train_ids, val_ids = select_run_ids(db, train, val)
    train_samples = reader(db, train_ids)
    val_samples = reader(db, val_ids)
    for ids, samples in ((train_ids, train_samples), (val_ids, val_samples)):
        if len(samples) != len(ids):
            raise FmaeError(f"{db}: the feature reader returned {len(samples)} samples for {len(ids)} scenarios")
    return RunData(tuple(train_ids), tuple(val_ids), ScenarioSamples(train_samples), ScenarioSamples(val_samples))


def per_rank_batch_size(batch_size: int, dist: Dist) -> int:
    """`batch_size` split over the processes; raises FmaeError unless it divides evenly."""
    if batch_size % dist.world_size:
        raise FmaeError(
            f"--batch-size {batch_size} does not split evenly over {dist.world_size} processes; "
            f"use a multiple of {dist.world_size}"
        )
    return batch_size // dist.world_size


def train_loader(data: ScenarioSamples, batch_size: int, dist: Dist, seed: int, workers: int) -> DataLoader:
    """Workers are started afresh each epoch (not persistent): each epoch then draws from the RNG alike,
    so a resumed run matches an uninterrupted one."""
    sampler: DistributedSampler[int] = DistributedSampler(data, num_replicas=dist.world_size, rank=dist.rank, shuffle=True, seed=seed)
    return DataLoader(
        data,
        batch_size=per_rank_batch_size(batch_size, dist),
        sampler=sampler,
        collate_fn=collate,
        num_workers=workers,
        pin_memory=dist.device.type == "cuda",
    )


def eval_loader(data: ScenarioSamples, batch_size: int, dist: Dist, workers: int) -> DataLoader:
    """An unshuffled DataLoader over this rank's shard of `data` (per-rank batch size)."""
    return DataLoader(
        data,
        batch_size=per_rank_batch_size(batch_size, dist),
        sampler=ShardSampler(len(data), dist.rank, dist.world_size),
        collate_fn=collate,
        num_workers=workers,
        pin_memory=dist.device.type == "cuda",
    )


def to_device(batch: dict[str, Any], device: torch.device) -> dict[str, Any]:
    """`batch` with its tensors moved to `device` (non-blocking; as is on CPU)."""
    if device.type == "cpu":
        return batch
    return {k: v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
