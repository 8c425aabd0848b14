"""Pre-training + fine-tuning against training from scratch, on the same data (the paper's Table 3).

Three runs in one folder: ``pretrain`` (masked autoencoder), ``finetune`` (its
last checkpoint's encoder, then the forecasting recipe) and ``scratch`` (the
same forecasting recipe from random init). Each is a normal run (checkpoints,
``train_runs`` / ``train_epochs`` rows named ``<experiment>-<phase>``). The
table reports the validation metrics of each forecaster's final epoch (no
selection on the evaluation set) and the constant-velocity baseline on the same
validation scenarios.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table

from fmae_eval.errors import FmaeError
from fmae_eval.models import sizes
from fmae_eval.models.batch import collate
from fmae_eval.selection import ScenarioSelection
from trainers.config import Recipe, TrainConfig
from trainers import data as data_module
from trainers.data import FeatureReader, Samples, load_run_data
from trainers.finetune import read_init
from trainers.metrics import MetricSums, constant_velocity
from trainers.run import RunResult, train
from trainers.state import atomic_write_json

EVAL_BATCH = 256
TABLE_METRICS = ("minADE6", "minFDE6", "MR6")


@dataclass(frozen=True)
class ExperimentConfig:
    db: Path
    out: Path
    train: ScenarioSelection
    val: ScenarioSelection
    size: str = "small"
    pretrain: Recipe = dataclasses.field(default_factory=Recipe)
    finetune: Recipe = dataclasses.field(default_factory=Recipe)
    scratch: Recipe = dataclasses.field(default_factory=Recipe)
    drop_path: float = sizes.PAPER_DROP_PATH
    seed: int = 0
    workers: int = 0
    bf16: bool = False
    device: str | None = None

    def __post_init__(self) -> None:
        sizes.encoder_config(self.size)  # ValueError for an unknown size


def constant_velocity_metrics(samples: Samples) -> dict[str, float]:
    """minADE/minFDE/MR of the constant-velocity forecast (one mode: K=1 and K=6 agree)."""
    sums = MetricSums.zeros()
    for start in range(0, len(samples), EVAL_BATCH):
        batch = collate([samples[i] for i in range(start, min(start + EVAL_BATCH, len(samples)))])
        sums.add_forecast(constant_velocity(batch), batch)
    return sums.as_dict()


def _run(config: ExperimentConfig, phase: str, model, recipe: Recipe, reader: FeatureReader, console: Console,
         init: Path | None = None) -> tuple[RunResult, float]:
    run_config = TrainConfig(
        phase=phase, db=config.db, out=config.out / phase, model=model, train=config.train, val=config.val,
        recipe=recipe, init=init, name=f"{config.out.name}-{phase}", seed=config.seed, workers=config.workers,
        bf16=config.bf16, device=config.device,
    )
    console.rule(f"{phase}")
    start = time.perf_counter()
    result = train(run_config, reader=reader, console=console)
    return result, time.perf_counter() - start


def pretrain_vs_scratch(
    config: ExperimentConfig, reader: FeatureReader | None = None, console: Console | None = None
) -> dict[str, Any]:
    """Run the three trainings, print the table, write ``results.json``; returns the results."""
    console = console or Console()
    reader = reader or data_module.read_cached_features
    if config.out.exists():
        raise FmaeError(f"{config.out}: already exists; pass another --out or delete it")
    config.out.parent.mkdir(parents=True, exist_ok=True)
    data = load_run_data(config.db, config.train, config.val, reader)  # fails early on a bad selection
    cv = constant_velocity_metrics(data.val.samples)
    counts = {"num_train_scenarios": len(data.train_ids), "num_val_scenarios": len(data.val_ids)}
    del data  # each run reads its own copy
    config.out.mkdir()

    try:
        pre, pre_s = _run(config, "pretrain", sizes.pretrain_config(config.size, config.drop_path),
                          config.pretrain, reader, console)
        init = pre.out / "last.ckpt"
        fine, fine_s = _run(config, "finetune", read_init(init, config.drop_path).model_config, config.finetune,
                            reader, console, init=init)
        scratch, scratch_s = _run(config, "scratch", sizes.forecast_config(config.size, config.drop_path),
                                  config.scratch, reader, console)
    except BaseException:
        # the failed run removed itself; runs that finished before it stay (they are complete)
        console.print(f"[yellow]experiment stopped[/]: finished runs are kept in {config.out}; no results.json")
        raise

    rows = [
        {"method": "constant velocity", "epochs": 0, "train_s": 0.0, **cv},
        {"method": "scratch", "epochs": scratch.epochs_completed, "train_s": scratch_s,
         **scratch.history[-1]["val"]},
        {"method": "pretrain + finetune", "epochs": f"{pre.epochs_completed} + {fine.epochs_completed}",
         "train_s": pre_s + fine_s, **fine.history[-1]["val"]},
    ]
    results = {
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(config).items()},
        **counts,
        "rows": rows,
        "transfer": fine.transfer,
    }
    atomic_write_json(results, config.out / "results.json")
    console.print(results_table(rows, config))
    return results


def results_table(rows: list[dict[str, Any]], config: ExperimentConfig) -> Table:
    table = Table(title=f"pre-training vs scratch ({config.size} model; validation: {config.val.describe()})")
    table.add_column("method")
    for metric in TABLE_METRICS:
        table.add_column(metric, justify="right")
    table.add_column("epochs", justify="right")
    table.add_column("train time", justify="right")
    for row in rows:
        table.add_row(row["method"], *(f"{row[metric]:.3f}" for metric in TABLE_METRICS), str(row["epochs"]),
                      f"{row['train_s']:.0f} s" if row["train_s"] else "-")
    return table

