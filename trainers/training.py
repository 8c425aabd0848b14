"""A training run from start to finish: data, model, loop, checkpoints, history.

Read top to bottom: rank 0 builds the features the selection lacks; every
process selects its scenarios and reads their features (read-only, then
closed); the model is built (fine-tuning: with the pre-trained encoder); rank 0
takes the run folder, and with ``--resume`` every rank restores its state; each
epoch trains, validates, writes ``last.ckpt`` / ``best.ckpt`` / ``state.pt`` and
one ``train_epochs`` row; the finished folder is renamed into place.

A failure never deletes a committed epoch: once ``state.pt`` is written, a run
that fails (a full disk, a database locked to the end, a bug), is interrupted
(Ctrl-C) or is killed keeps its work folder and its ``train_runs`` row, and says
in one line where it is and that ``--resume`` continues it (rows the database
could not take are written then, from ``state.pt``). Only a fresh run that fails
before its first epoch commits removes its folder and rows.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar, cast

import torch
from rich.console import Console
from rich.markup import escape
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DistributedSampler

from fmae_eval import distributed
from fmae_eval.allocator import tune_for_training
from fmae_eval.distributed import Dist
from fmae_eval.errors import FmaeError
from fmae_eval.models import fast, save_checkpoint
from fmae_eval.stopping import Stopped
from trainers import data as data_module
from trainers.config import TrainConfig, config_json
from trainers.data import (
    FeatureReader,
    RunData,
    eval_loader,
    feature_version,
    load_run_data,
    per_rank_batch_size,
    train_loader,
)
from trainers.engine import EpochStats, evaluate, train_one_epoch
from trainers.finetune import transfer_encoder, transfer_report, transfer_summary
from trainers.history import History, plain_epoch_row
from trainers.optim import build_optimizer, build_scheduler
from trainers.phases import build_model, phase_for
from trainers.report import describe_validation, epoch_progress, loss_text
from trainers.state import (
    TRANSFER_FILE,
    RunFolder,
    atomic_write_json,
    check_run_folder,
    discard_run_folder,
    finish_run_folder,
    load_training_state,
    open_run_folder,
    rng_state,
    save_training_state,
    set_rng_state,
    write_errors,
    write_run_config,
)

T = TypeVar("T")


class RunKeptError(FmaeError):
    """A run failed after committing an epoch; its work folder ``work`` is kept for ``--resume``."""

    def __init__(self, message: str, work: Path) -> None:
        super().__init__(message)
        self.work = work


@dataclass(frozen=True)
class RunResult:
    """A finished run: name, folder, epochs done, the best epoch, this call's epochs, the transfer, why it stopped."""
    name: str
    out: Path
    epochs_completed: int
    best: dict[str, Any]
    history: list[dict[str, Any]] = field(default_factory=list)  # epochs run by this call
    transfer: dict[str, object] | None = None
    stop_reason: str = "epochs"  # or "time budget"

    def describe(self) -> str:
        """One line: where the run is and how it did."""
        return (f"finished {self.out}: best {self.best['name']} {self.best['metric']:.4f} at epoch "
                f"{self.best['epoch'] + 1} ({self.stop_reason})")


def _on_main(dist: Dist, work: Callable[[], T]) -> T:
    """Run ``work`` on rank 0 and hand its result (or its FmaeError) to every rank."""
    result: Any = None
    error = None
    if dist.is_main:
        try:
            result = work()
        except FmaeError as exc:
            error = str(exc)
    result, error = dist.broadcast_object((result, error))
    if error is not None:
        raise FmaeError(error)
    return result


def train(
    config: TrainConfig,
    *,
    resume: bool = False,
    reader: FeatureReader | None = None,
    console: Console | None = None,
    on_epoch_end: Callable[[int], None] | None = None,
) -> RunResult:
    """Train as ``config`` says, alone or as one process of ``torchrun``; returns on every rank.

    ``reader`` reads the samples (default: the database's cached features, after rank 0 has
    built those the selections lack, with the other ranks waiting for it; in memory, or for a large
    selection from a feature pack rank 0 writes beside the database and removes at the end); ``on_epoch_end(epoch)`` is called on every rank after each committed epoch. Progress and
    notes go to ``console`` (default: stderr); the caller reports the result.
    """
    tune_for_training()  # the step's largest tensors reused from step to step (fmae_eval/allocator.py)
    dist = distributed.setup(config.device)
    console = console or Console(stderr=True)
    packed: data_module.PackedReader | None = None
    try:
        # --out taken, or --resume with other settings: refused before any feature is built or read
        _on_main(dist, lambda: check_run_folder(config.out, resume, config.resume_key(),
                                                    config.read_resume_key))
        if reader is None:
            _on_main(dist, lambda: data_module.build_missing_features(config.db, config.train, config.val, console,
                                                                      task=config.task))
            reader = _on_main(dist, lambda: data_module.choose_reader(config.db, config.train, config.val, console,
                                                                      task=config.task))
            if isinstance(reader, data_module.PackedReader):
                packed = reader
        return _train(config, dist, resume, reader, console, on_epoch_end)
    finally:
        if packed is not None and dist.is_main:
            packed.remove()  # the other ranks' open files stay readable until they close them
        dist.close()


@dataclass
class _Model:
    """The model being trained, its optimiser and schedule, and what its init took from a checkpoint."""

    raw: torch.nn.Module  # the model itself (checkpoints, validation)
    optimizer: torch.optim.Optimizer
    scheduler: Any
    transfer_report: dict[str, object] | None  # fine-tuning: the encoder transfer, else None


@dataclass
class _Progress:
    """Where training stands: the first epoch to run, the best so far, time spent in earlier calls."""

    start_epoch: int = 0
    best: dict[str, Any] | None = None
    elapsed_before_s: float = 0.0
    history: list[dict[str, Any]] | None = None  # every committed epoch's row (None: a state that lacks them)
    committed_epoch: int = -1  # the last epoch whose state.pt is written (-1: none yet)


@dataclass(frozen=True)
class _Epochs:
    rows: list[dict[str, Any]]  # one per epoch run by this call
    best: dict[str, Any]
    completed: int
    stop_reason: str


def _train(
    config: TrainConfig,
    dist: Dist,
    resume: bool,
    reader: FeatureReader,
    console: Console,
    on_epoch_end: Callable[[int], None] | None,
) -> RunResult:
    per_rank_batch_size(config.recipe.batch_size, dist)  # fail early on an uneven split
    data = _read_data(config, dist, reader, console)
    model = _build(config, dist, console)

    key = config.resume_key()
    folder, resuming = _on_main(dist, lambda: open_run_folder(config.out, resume, key, config.read_resume_key))
    history = History(config.db, config.run_name)
    progress = _restore(config, dist, folder, model, console) if resuming else _Progress()
    try:
        _on_main(dist, lambda: _take_run(config, dist, folder, key, history, data, model.transfer_report,
                                         progress, resuming, console))
        epochs = _run_epochs(config, dist, data, model, progress, folder, history, console, on_epoch_end)
        _on_main(dist, lambda: _finish(history, folder, epochs))
        return RunResult(config.run_name, folder.out, epochs.completed, epochs.best, epochs.rows,
                         model.transfer_report, epochs.stop_reason)
    except (KeyboardInterrupt, Stopped) as exc:  # Ctrl-C, or SIGTERM where the command holds it (a scheduler's stop)
        if dist.is_main:
            how = exc.how if isinstance(exc, Stopped) else "interrupted"
            console.print(f"[yellow]{how}[/]: {escape(_kept(folder, progress, config))}", highlight=False,
                          soft_wrap=True)
        raise
    except BaseException as exc:
        if not dist.is_main:
            raise
        if not resuming and not folder.state.exists():  # nothing committed: a fresh run cleans up after itself
            _discard(history, folder, console)
            raise
        kept = _kept(folder, progress, config)
        if isinstance(exc, FmaeError):
            raise RunKeptError(f"{exc}; {kept}", folder.work) from exc
        console.print(f"[red]failed[/]: {escape(kept)}", highlight=False, soft_wrap=True)
        raise


def _kept(folder: RunFolder, progress: _Progress, config: TrainConfig) -> str:
    """One line: what of the run is kept, and how to continue it."""
    if progress.committed_epoch < 0:
        what = "before its first epoch committed"
    else:
        what = f"after epoch {progress.committed_epoch + 1} of {config.recipe.epochs} (state.pt)"
    return f"the run is kept at {folder.work} {what}; continue it with the same command and --resume"


def _read_data(config: TrainConfig, dist: Dist, reader: FeatureReader, console: Console) -> RunData:
    """Every rank reads its copy read-only and closes the database again."""
    data = load_run_data(config.db, config.train, config.val, reader)
    dist.barrier()  # nobody holds the database from here on; rank 0 may open it for writing
    if dist.is_main:
        console.print(f"{config.phase}: {len(data.train_ids)} training and {len(data.val_ids)} validation scenarios "
                      f"({escape(config.train.describe())} / {escape(config.val.describe())}); {dist.world_size} process(es) on "
                      f"{dist.device.type}{' with bf16 autocast' if config.bf16 else ''}")
    return data


def _build(config: TrainConfig, dist: Dist, console: Console) -> _Model:
    """The model (seeded identically on every rank; fine-tuning: with the pre-trained encoder), optimiser, schedule."""
    torch.manual_seed(config.seed)
    raw_model = build_model(config.model)
    report = None
    if config.init is not None:
        # the checkpoint the command read (read_init) is not read again; a config made without it reads it here
        init = config.init if config.init_checkpoint is None else config.init_checkpoint
        transfer, init_format = transfer_encoder(raw_model, init, config.allow_partial_init)
        report = transfer_report(transfer, config.init, init_format)
        if dist.is_main:
            console.print(f"init {config.init}: {transfer_summary(transfer)}")
    raw_model.to(dist.device)
    optimizer = build_optimizer(raw_model, config.recipe)
    scheduler = build_scheduler(optimizer, config.recipe)
    torch.manual_seed(config.seed + dist.rank)  # drop path and masking differ between ranks
    return _Model(raw_model, optimizer, scheduler, report)


def _restore(config: TrainConfig, dist: Dist, folder: RunFolder, model: _Model, console: Console) -> _Progress:
    """``--resume``: the model, optimiser, schedule and this rank's RNG as of the last committed epoch."""
    state = load_training_state(folder.state, config.phase, dist.world_size)
    model.raw.load_state_dict(state["model"])
    model.optimizer.load_state_dict(state["optimizer"])
    model.scheduler.load_state_dict(state["scheduler"])
    set_rng_state(state["rng"][dist.rank], dist.device)
    progress = _Progress(state["epoch"] + 1, state["best"], state["elapsed_s"], state.get("history"),
                         committed_epoch=state["epoch"])
    if dist.is_main:
        console.print(f"resuming {escape(str(folder.work))} after epoch {progress.start_epoch}", highlight=False)
    return progress


def _take_run(config: TrainConfig, dist: Dist, folder: RunFolder, key: dict[str, Any], history: History,
              data: RunData, report: dict[str, Any] | None, progress: _Progress, resuming: bool,
              console: Console) -> None:
    """Rank 0: the run's config and transfer report in its folder, its train_runs row started (resuming:
    with the committed epochs' rows the database lacks)."""
    if not resuming:
        write_run_config(folder, config.to_dict(), key)
    if report is not None:
        atomic_write_json(report, folder.work / TRANSFER_FILE)
    replaced = history.start(
        {
            "phase": config.phase,
            "config": config_json(config),
            "run_dir": str(folder.work.resolve()),
            "init_checkpoint": str(Path(config.init).resolve()) if config.init else None,  # as checkpoints are
            "init_format": report["format"] if report else None,
            "transfer_loaded": report["loaded_count"] if report else None,
            "transfer_left_at_init": report["left_at_init_count"] if report else None,
            "transfer_ignored": report["ignored_count"] if report else None,
            "num_train_scenarios": len(data.train_ids),
            "num_val_scenarios": len(data.val_ids),
            "world_size": dist.world_size,
            "device": dist.device.type,
            "feature_version": feature_version(config.task),
        },
        resume_from_epoch=progress.start_epoch if resuming else None,
        committed=progress.history,
    )
    if replaced is not None:
        console.print(f"[yellow]note[/]: train_runs row {escape(repr(config.run_name))} belonged to "
                      f"{escape(replaced)}, whose process is gone; this run replaces its history",
                      highlight=False, soft_wrap=True)


def _run_epochs(config: TrainConfig, dist: Dist, data: RunData, model: _Model, progress: _Progress,
                folder: RunFolder, history: History, console: Console,
                on_epoch_end: Callable[[int], None] | None) -> _Epochs:
    """Train, validate and commit each epoch until the epochs or the time budget run out."""
    recipe, phase = config.recipe, phase_for(config.model_kind)
    # the step: the model's exact fast training path (fmae_eval.models.fast), or its reference modules
    trained = model.raw if config.reference_step else fast.training_forward(model.raw)
    # validation likewise: the fast eval path where the model has one (the forecasting model), or its modules
    validated = model.raw if config.reference_step else fast.evaluation_forward(model.raw)
    if dist.distributed:
        device_ids = [dist.device.index] if dist.device.type == "cuda" else None
        trained = DistributedDataParallel(trained, device_ids=device_ids, find_unused_parameters=True)
    loader = train_loader(data.train, recipe.batch_size, dist, config.seed, config.workers)
    val_loader = eval_loader(data.val, recipe.batch_size, dist, config.workers)

    rows: list[dict[str, Any]] = []
    committed = list(progress.history or [])  # every committed epoch's row, earlier calls' included
    best = progress.best
    stop_reason = "epochs"
    run_start = time.perf_counter() - progress.elapsed_before_s
    epoch = progress.start_epoch - 1
    budget_spent = recipe.time_budget_s is not None and progress.elapsed_before_s > recipe.time_budget_s
    if progress.start_epoch > 0 and budget_spent:
        return _Epochs(rows, _best_epoch(best), progress.start_epoch, "time budget")  # resumed after the budget was spent
    for epoch in range(progress.start_epoch, recipe.epochs):
        cast(DistributedSampler, loader.sampler).set_epoch(epoch)  # train_loader's sampler
        lr = model.optimizer.param_groups[0]["lr"]
        epoch_start = time.perf_counter()
        stats = _train_epoch(trained, phase, loader, model.optimizer, config, dist, epoch, console, len(data.train))
        val = evaluate(model.raw, phase, val_loader, dist, config.bf16, validated)
        model.scheduler.step()
        metric = val[phase.best_metric]
        is_best = best is None or metric < best["metric"]
        if is_best:
            best = {"epoch": epoch, "metric": metric, "name": phase.best_metric}
        rng_states = dist.all_gather_object(rng_state(dist.device))
        elapsed = time.perf_counter() - run_start
        row = {"epoch": epoch, "lr": lr, "train": stats.losses, "val": val,
               "scenarios_per_s": stats.scenarios_per_s, "wall_s": time.perf_counter() - epoch_start,
               "data_wait_share": stats.data_wait_share, "is_best": is_best,
               "scenarios": stats.scenarios, "steps": stats.steps}  # the epoch's compute (not in train_epochs)
        if dist.is_main:
            committed.append(plain_epoch_row(row))
            _commit_epoch(config, folder, model.raw, model.optimizer, model.scheduler, rng_states, best, elapsed,
                          row, committed)
            progress.committed_epoch = epoch
            if not history.epoch(row):
                console.print(f"[yellow]{escape(str(config.db))} is busy; epoch {epoch + 1} will be recorded later[/]",
                              highlight=False)
            console.print(
                f"epoch {epoch + 1}/{recipe.epochs} lr {lr:.2e} · train {loss_text(stats.losses)} · "
                f"{describe_validation(val, phase.kind)} · {stats.scenarios_per_s:.1f} scenarios/s · "
                f"data wait {100 * stats.data_wait_share:.1f}%{' · best' if is_best else ''}",
                highlight=False,
            )
        rows.append(row)
        if on_epoch_end is not None:
            on_epoch_end(epoch)
        over_budget = recipe.time_budget_s is not None and elapsed > recipe.time_budget_s
        if dist.broadcast_object(over_budget) and epoch + 1 < recipe.epochs:
            stop_reason = "time budget"
            break
    return _Epochs(rows, _best_epoch(best), epoch + 1, stop_reason)


def _best_epoch(best: dict[str, Any] | None) -> dict[str, Any]:
    """The best epoch so far, which a run that returns always has: each epoch validates, and a resumed
    run's state holds the best of the epochs before it."""
    if best is None:
        raise RuntimeError("no epoch was validated, so there is no best epoch")
    return best


def _finish(history: History, folder: RunFolder, epochs: _Epochs) -> None:
    """Rank 0: the train_runs row finished, the run folder renamed into place."""
    history.finish({
        "run_dir": str(folder.out.resolve()),
        "last_checkpoint": str((folder.out / folder.last.name).resolve()),
        "best_checkpoint": str((folder.out / folder.best.name).resolve()),
        "best_epoch": epochs.best["epoch"],
        "best_metric_name": epochs.best["name"],
        "best_metric": epochs.best["metric"],
        "epochs_completed": epochs.completed,
        "stop_reason": epochs.stop_reason,
    })
    finish_run_folder(folder)


def _train_epoch(model, phase, loader, optimizer, config: TrainConfig, dist: Dist, epoch: int, console: Console,
                 total: int) -> EpochStats:
    if not dist.is_main:
        return train_one_epoch(model, phase, loader, optimizer, config.recipe, dist, epoch, config.bf16)
    with epoch_progress(console) as progress:
        task = progress.add_task(f"epoch {epoch + 1}/{config.recipe.epochs}", total=total, losses="")

        def on_step(scenarios: int, losses: dict[str, float]) -> None:
            progress.update(task, advance=scenarios, losses=loss_text(losses))

        return train_one_epoch(model, phase, loader, optimizer, config.recipe, dist, epoch, config.bf16, on_step)


def _commit_epoch(config: TrainConfig, folder: RunFolder, model, optimizer, scheduler, rng_states, best, elapsed,
                  row: dict[str, Any], committed: list[dict[str, Any]]) -> None:
    """last.ckpt, best.ckpt if it is, then state.pt (the commit point of the epoch, with every committed row)."""
    epoch = row["epoch"]
    train_run = {"name": config.run_name, "phase": config.phase, "epoch": epoch, "val": row["val"]}
    version = feature_version(config.task)
    with write_errors(folder.last):
        save_checkpoint(folder.last, model, config.model_kind, model.config, version, train_run)
    if row["is_best"]:
        with write_errors(folder.best):
            save_checkpoint(folder.best, model, config.model_kind, model.config, version, train_run)
    with write_errors(folder.state):
        save_training_state(folder.state, phase=config.phase, epoch=epoch, model=model, optimizer=optimizer,
                            scheduler=scheduler, rng_states=rng_states, best=best, elapsed_s=elapsed,
                            history=committed)


def _discard(history: History, folder: RunFolder, console: Console) -> None:
    try:
        history.discard()
    except FmaeError as exc:
        console.print(f"[red]could not remove the failed run's train_runs row[/] (running the command again "
                      f"replaces it): {escape(str(exc))}", highlight=False)
    discard_run_folder(folder)
