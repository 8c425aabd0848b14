"""The run folder and the training state, both written so a crash never leaves a torn file.

A run is built in ``<parent>/.<name>.partial/`` and renamed to ``--out`` when it
finishes, so a folder at ``--out`` is always a complete run. Inside:

- ``config.json``: every setting of the run (written first);
- ``last.ckpt`` / ``best.ckpt``: model checkpoints in the project's format
  (``fmae_eval.models.save_checkpoint``), the latest epoch and the best by validation;
- ``state.pt``: what ``--resume`` needs: model, optimiser, schedule, every
  rank's RNG state, the epoch, the best so far, and every committed epoch's
  history row (so rows the database could not take are written on resume). It is written last each epoch,
  so it is the commit point: resuming repeats the epoch whose state was not
  written, with the same result;
- ``transfer.json`` (fine-tuning): which tensors came from the pre-trained checkpoint.

Every file is written to a temp file in the same folder, fsynced, and renamed.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from fmae_eval.errors import FmaeError
from fmae_eval.files import atomic_write
from fmae_eval.models.checkpoint import save_torch_file

STATE_FORMAT = "fmae-train-state"
STATE_VERSION = 1
CONFIG_FILE = "config.json"
STATE_FILE = "state.pt"
LAST_CHECKPOINT = "last.ckpt"
BEST_CHECKPOINT = "best.ckpt"
TRANSFER_FILE = "transfer.json"


def atomic_torch_save(obj: Any, path: Path) -> None:
    """torch.save of `obj` to `path`, atomically and durably; a full disk is the OSError behind
    torch's RuntimeError (fmae_eval.models.checkpoint.save_torch_file)."""
    save_torch_file(obj, path)


def atomic_write_json(obj: Any, path: Path) -> None:
    """Writes `obj` to `path` as indented, sorted JSON, atomically and durably."""
    text = json.dumps(obj, indent=2, sort_keys=True) + "\n"
    atomic_write(path, lambda tmp: Path(tmp).write_text(text), durable=True)


def partial_dir(out: Path) -> Path:
    """The hidden folder beside `out` that a run is written to until it finishes."""
    return out.parent / f".{out.name}.partial"


@dataclass(frozen=True)
class RunFolder:
    """A run's final folder and the work folder it is written in meanwhile."""
    out: Path  # where the finished run goes
    work: Path  # where it is written meanwhile

    @property
    def state(self) -> Path:
        """The training state file in the work folder."""
        return self.work / STATE_FILE

    @property
    def last(self) -> Path:
        """The last checkpoint in the work folder."""
        return self.work / LAST_CHECKPOINT

    @property
    def best(self) -> Path:
        """The best checkpoint in the work folder."""
        return self.work / BEST_CHECKPOINT


def check_run_folder(out: Path, resume: bool, config_key: dict[str, Any],
                     read_saved: Callable[[dict[str, Any]], dict[str, Any]] | None = None) -> None:
    """Raise unless ``out`` can be started (or, with ``resume``, continued with ``config_key``); makes nothing.

    ``config_key`` is ``TrainConfig.resume_key()``: a resumed run must match it; ``read_saved``
    (``TrainConfig.read_resume_key``) reads the key the run saved as this fmae does (a setting added since
    the run began as its default). Called before the features are read, so a refusal comes at once;
    `open_run_folder` checks again.
    """
    out = Path(out)
    work = partial_dir(out)
    if out.exists():
        raise FmaeError(f"{out}: already exists (a finished run); pass another --out or delete it")
    if work.exists():
        if not resume:
            raise FmaeError(f"{work}: an unfinished run of {out} is there; pass --resume to continue it, "
                            "or delete that folder to start over")
        saved = _saved_resume_key(work / CONFIG_FILE)
        if read_saved is not None:
            saved = read_saved(saved)
        differ = settings_differences(saved, config_key)
        if differ:
            raise FmaeError(f"{work}: --resume needs the same settings as the run it continues; these differ: "
                            f"{'; '.join(differ)}")


def open_run_folder(out: Path, resume: bool, config_key: dict[str, Any],
                    read_saved: Callable[[dict[str, Any]], dict[str, Any]] | None = None) -> tuple[RunFolder, bool]:
    """`check_run_folder`, then make (or find, with ``resume``) the work folder; returns (folder, resuming)."""
    check_run_folder(out, resume, config_key, read_saved)
    folder = RunFolder(Path(out), partial_dir(Path(out)))
    if folder.work.exists():
        return folder, folder.state.exists()
    folder.out.parent.mkdir(parents=True, exist_ok=True)  # e.g. runs/ on a first run
    folder.work.mkdir()
    return folder, False


def _saved_resume_key(path: Path) -> dict[str, Any]:
    """The settings recorded in a run folder's config.json (raises, naming the file, when it is unreadable)."""
    if not path.exists():
        raise FmaeError(f"{path.parent}: has no {CONFIG_FILE}, so it cannot be resumed; delete it and start over")
    try:
        saved = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) else f"not valid JSON: {exc}"
        raise FmaeError(f"{path}: cannot read the run's settings ({reason}); restore the file, or delete "
                        f"{path.parent} to start over") from None
    if not isinstance(saved, dict) or not isinstance(saved.get("resume_key"), dict):
        raise FmaeError(f"{path}: has no resume_key object, so the run's settings cannot be checked; restore the "
                        f"file, or delete {path.parent} to start over")
    return saved["resume_key"]


_UNSET = object()


def settings_differences(saved: Any, now: Any, where: str = "") -> list[str]:
    """Each setting that differs, as ``recipe.lr (0.001 in the run, 0.002 now)``; nested dicts by dotted name."""
    if isinstance(saved, dict) and isinstance(now, dict):
        found: list[str] = []
        for key in sorted(set(saved) | set(now), key=str):
            found += settings_differences(saved.get(key, _UNSET), now.get(key, _UNSET), f"{where}{key}.")
        return found
    if saved == now:
        return []
    return [f"{where.rstrip('.')} ({_setting_text(saved)} in the run, {_setting_text(now)} now)"]


def _setting_text(value: Any) -> str:
    return "unset" if value is _UNSET else json.dumps(value)


def write_run_config(folder: RunFolder, config: dict[str, Any], config_key: dict[str, Any]) -> None:
    """Writes config.json: the run's config and the key a resume must match."""
    atomic_write_json({"config": config, "resume_key": config_key}, folder.work / CONFIG_FILE)


def finish_run_folder(folder: RunFolder) -> None:
    """Moves the work folder to `out`; raises FmaeError if `out` appeared meanwhile."""
    if folder.out.exists():
        raise FmaeError(f"{folder.out}: appeared while training; the run is left at {folder.work}")
    os.replace(folder.work, folder.out)


def discard_run_folder(folder: RunFolder) -> None:
    """Deletes the work folder."""
    shutil.rmtree(folder.work, ignore_errors=True)


@contextmanager
def write_errors(path: Path) -> Iterator[None]:
    """An OSError writing ``path`` becomes an FmaeError naming it (atomic writes leave the file as it was)."""
    try:
        yield
    except OSError as exc:
        if exc.errno == errno.ENOSPC:
            advice = "the disk is full; free some space"
        else:
            advice = f"{exc.strerror or exc}; check the folder"
        raise FmaeError(f"{path}: cannot be written ({advice})") from exc


def rng_state(device: torch.device) -> dict[str, torch.Tensor]:
    """The CPU RNG state, and the CUDA one of `device` on a GPU."""
    state = {"cpu": torch.get_rng_state()}
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def set_rng_state(state: dict[str, torch.Tensor], device: torch.device) -> None:
    """Restores the RNG states of `rng_state` (CUDA only on a GPU)."""
    torch.set_rng_state(state["cpu"])
    if "cuda" in state and device.type == "cuda":
        torch.cuda.set_rng_state(state["cuda"], device)


def save_training_state(
    path: Path,
    *,
    phase: str,
    epoch: int,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    rng_states: list[dict[str, torch.Tensor]],
    best: dict[str, Any] | None,
    elapsed_s: float,
    history: list[dict[str, Any]],
) -> None:
    """``epoch`` = the last completed epoch (0-based); ``rng_states`` one per rank; ``history`` the
    ``train_epochs`` row of every epoch up to ``epoch`` (plain values), written again on ``--resume``
    where the database lacks them."""
    atomic_torch_save(
        {
            "format": STATE_FORMAT,
            "version": STATE_VERSION,
            "phase": phase,
            "epoch": epoch,
            "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
            "optimizer": optimizer.state_dict(),
            "scheduler": scheduler.state_dict(),
            "rng": rng_states,
            "best": best,
            "elapsed_s": elapsed_s,
            "history": history,
        },
        path,
    )


def load_training_state(path: Path, phase: str, world_size: int) -> dict[str, Any]:
    """The training state at `path`; raises FmaeError if unreadable, or of another version, phase or world size."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torn or foreign file
        raise FmaeError(f"{path}: cannot read the training state ({type(exc).__name__}); delete the run folder "
                        "and start over") from exc
    if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
        raise FmaeError(f"{path}: not an fmae training state")
    if state.get("version") != STATE_VERSION:
        raise FmaeError(f"{path}: training state version {state.get('version')} is not supported")
    if state["phase"] != phase:
        raise FmaeError(f"{path}: is the state of a {state['phase']} run, not {phase}; resume with `fmae train "
                        f"{state['phase']}`")
    if len(state["rng"]) != world_size:
        raise FmaeError(f"{path}: was written by {len(state['rng'])} processes; resume with the same "
                        f"--nproc_per_node ({len(state['rng'])}) to continue it exactly")
    return state
