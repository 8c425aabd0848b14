"""What a run prints: the epoch's progress bar, its loss terms and validation metrics."""

from __future__ import annotations

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
)

from fmae_eval.progress import RateColumn


def _forecast_validation(val: dict[str, float]) -> str:
    return (f"val minADE6 {val['minADE6']:.3f} minFDE6 {val['minFDE6']:.3f} MR6 {val['MR6']:.3f} · "
            f"minADE1 {val['minADE1']:.3f} minFDE1 {val['minFDE1']:.3f} MR1 {val['MR1']:.3f}")


def _multiagent_validation(val: dict[str, float]) -> str:
    return (f"val AvgMinADE6 {val['AvgMinADE6']:.3f} AvgMinFDE6 {val['AvgMinFDE6']:.3f} "
            f"ActorMR6 {val['ActorMR6']:.3f}")


VALIDATION_LINES = {"forecast": _forecast_validation, "multiagent": _multiagent_validation}
"""Model kind (Task.model_kind) -> its validation line; any other kind (pre-training) shows its loss."""


def describe_validation(val: dict[str, float], kind: str) -> str:
    """The validation metrics in one line: displacement metrics (forecast, multiagent), else the loss."""
    line = VALIDATION_LINES.get(kind)
    return line(val) if line is not None else f"val loss {val['val_loss']:.4f}"


def loss_text(losses: dict[str, float]) -> str:
    """The loss terms in one line, e.g. "loss 1.234 future 0.567" (the `_loss` suffix dropped)."""
    return " ".join(f"{name.removesuffix('_loss') if name != 'loss' else 'loss'} {value:.3f}"
                    for name, value in losses.items())


def epoch_progress(console: Console) -> Progress:
    """The shared rate bar's columns, then the running loss terms."""
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(bar_width=24),
        MofNCompleteColumn(),
        RateColumn("scenarios"),
        TimeElapsedColumn(),
        TextColumn("{task.fields[losses]}"),
        console=console,
    )
