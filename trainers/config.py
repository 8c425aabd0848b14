"""Frozen training configurations, built by the CLI (or a script) and passed explicitly.

``Recipe`` holds the optimisation recipe with the paper's defaults; ``TrainConfig``
says what to train on what, and where to write the run. Both round-trip to JSON
(``config_json``) so a run records exactly how it was made.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fmae_eval.database.db import Database
from fmae_eval.database.selection import ScenarioSelection
from fmae_eval.models.config import ModelConfig, config_from_dict, config_to_dict
from fmae_eval.models.constants import NUM_MODES
from fmae_eval.models.kinds import MODEL_KINDS, forecasting_kinds, kind_of_config
from fmae_eval.models.sizes import config_steps
from fmae_eval.tasks import MODEL_KIND_TASKS, SINGLE_AGENT, TASKS, Task
from trainers.finetune import InitCheckpoint

PHASES = ("pretrain", "finetune", "scratch")
_READ = ("init_checkpoint",)  # fields holding what was read from a file, not settings: never in to_dict


def _check(condition: bool, message: str) -> None:
    if not condition:
        raise ValueError(message)


@dataclass(frozen=True)
class Recipe:
    """Optimisation recipe; defaults are the paper's (AdamW, 60 epochs, 10 warm-up epochs)."""

    epochs: int = 60
    batch_size: int = 128  # scenarios per optimiser step over all processes together
    lr: float = 1e-3
    min_lr: float = 1e-6  # the cosine decay ends here
    weight_decay: float = 1e-4  # on Linear / Conv / attention weights only (see optim.param_groups)
    warmup_epochs: int = 10  # linear warm-up, then cosine decay
    grad_clip_norm: float = 5.0
    betas: tuple[float, float] = (0.9, 0.999)
    time_budget_s: float | None = None  # stop after the epoch that crosses this (None: run all epochs)

    def __post_init__(self) -> None:
        _check(self.epochs >= 1, "epochs must be positive")
        _check(self.batch_size >= 1, "batch size must be positive")
        _check(0 <= self.warmup_epochs <= self.epochs, "warm-up epochs must be between 0 and the epochs")
        _check(0.0 < self.min_lr <= self.lr, "need 0 < min_lr <= lr")
        _check(self.weight_decay >= 0.0, "weight decay must not be negative")
        _check(self.grad_clip_norm > 0.0, "the gradient clipping norm must be positive")


@dataclass(frozen=True)
class TrainConfig:
    """One training run.

    ``phase`` is "pretrain" (masked autoencoder), "finetune" (forecasting model
    whose encoder starts from ``init``) or "scratch" (forecasting model from
    random init). The run is written to ``out``; ``name`` identifies it in the
    database (default: the folder name).
    """

    phase: str
    db: Database  # a Path is accepted and turned into one
    out: Path
    model: ModelConfig  # pretrain: the pre-training kind's; else a forecasting kind's (its task's model)
    train: ScenarioSelection = field(default_factory=lambda: ScenarioSelection(split="train"))
    val: ScenarioSelection = field(default_factory=lambda: ScenarioSelection(split="val"))
    recipe: Recipe = field(default_factory=Recipe)
    init: Path | None = None  # pre-training checkpoint (finetune only)
    allow_partial_init: bool = False  # finetune: accept an encoder with some tensors missing
    name: str | None = None
    seed: int = 0
    workers: int = 0  # DataLoader worker processes per training process
    bf16: bool = False  # bfloat16 autocast (GPU or CPU)
    device: str | None = None  # None: the GPU when there is one, else the CPU
    # the models' reference training computation instead of its exact fast rewrite
    # (fmae_eval/models/fast/train_fast.py); the same losses and gradients up to float rounding
    reference_step: bool = False
    # finetune: the --init checkpoint as ``read_init`` read it (for the command, which needed its sizes),
    # so that the run does not read the file again; None: the run reads ``init`` itself. Not a setting.
    init_checkpoint: InitCheckpoint | None = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not isinstance(self.db, Database):
            object.__setattr__(self, "db", Database(self.db))
        _check(self.phase in PHASES, f"phase must be one of {', '.join(PHASES)}, got {self.phase!r}")
        kinds = [k for k in MODEL_KINDS.values() if k.pretraining] if self.phase == "pretrain" else forecasting_kinds()
        wanted = tuple(dict.fromkeys(k.config_class for k in kinds))
        _check(isinstance(self.model, wanted), f"a {self.phase} run needs a {' or a '.join(w.__name__ for w in wanted)}")
        try:
            kind_of_config(self.model)  # a config class kinds share (the joint head's): on one task's steps
        except TypeError as exc:
            raise ValueError(str(exc)) from None
        _check((self.init is not None) == (self.phase == "finetune"), "an --init checkpoint is needed for "
               "finetune and only there")
        _check(self.init_checkpoint is None
               or (self.init is not None and Path(self.init_checkpoint.path) == Path(self.init)),
               "the init checkpoint read must be the one of --init")
        _check(self.workers >= 0, "workers must not be negative")
        modes = getattr(self.model, "num_modes", None)  # a forecasting model's (pre-training has none)
        if modes is not None:
            _check(1 <= modes <= NUM_MODES, f"num_modes must be between 1 and {NUM_MODES} (the AV2 "
                   f"metrics and challenge score at most {NUM_MODES} modes), got {modes}")

    @property
    def run_name(self) -> str:
        """The run's name in the database: `name`, else the output folder's name."""
        return self.name or self.out.name

    @property
    def model_kind(self) -> str:
        """The model kind trained (``MODEL_KINDS``): the kind of the model's config ("pretrain", "forecast", ...)."""
        return kind_of_config(self.model).name

    @property
    def task(self) -> str:
        """The forecasting task trained: the task of the model kind (multi-agent for a MultiAgentConfig);
        for pre-training the first task whose step layout is the model's (single-agent, the default, for
        Argoverse 2's, whose features it reads; the WOMD task for WOMD's)."""
        task = MODEL_KIND_TASKS.get(self.model_kind)
        if task is None:
            return pretraining_task(self.model).name
        return task.name

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict of every setting."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            if f.name in _READ:
                continue
            value = getattr(self, f.name)
            if f.name == "model":
                value = config_to_dict(value)
            elif isinstance(value, (Path, Database)):
                value = str(value)
            elif dataclasses.is_dataclass(value) and not isinstance(value, type):
                value = dataclasses.asdict(value)
            out[f.name] = value
        if self.task != SINGLE_AGENT:  # runs of the default task keep the keys of runs made before tasks existed
            out["task"] = self.task
        return out

    def read_resume_key(self, saved: dict[str, Any]) -> dict[str, Any]:
        """The resume key a run folder saved, read as this fmae reads the run's settings: its model config
        through this run's config class, so a field a config class gained since the run began (the joint
        head's steps, ``MultiAgentConfig.history_steps`` / ``future_steps``) reads as its default, as the
        run's checkpoints load; a model config this class cannot read is left as saved (the comparison
        names what differs)."""
        model = saved.get("model")
        if not isinstance(model, dict):
            return saved
        try:
            read = config_to_dict(config_from_dict(type(self.model), model))
        except (TypeError, ValueError):
            return saved
        return {**saved, "model": json.loads(json.dumps(read))}

    def resume_key(self) -> dict[str, Any]:
        """The settings a resumed run must share with the run it continues."""
        values = self.to_dict()
        for transient in ("workers", "device", "db", "out", "reference_step"):
            values.pop(transient)
        return json.loads(json.dumps(values))  # tuples -> lists, as read back from config.json


def pretraining_task(model: ModelConfig) -> Task:
    """The task whose scenes a pre-training model of `model`'s step layout reads: the first task with
    features whose (history_steps, future_steps) are the model's (the single-agent task for Argoverse 2's)."""
    steps = config_steps(model)
    for task in TASKS.values():
        if task.has_model and (task.history_steps, task.future_steps) == steps:
            return task
    return TASKS[SINGLE_AGENT]


def config_json(config: TrainConfig) -> str:
    """The config's `to_dict()` as JSON with sorted keys."""
    return json.dumps(config.to_dict(), sort_keys=True)
