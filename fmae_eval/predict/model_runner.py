"""Batched inference of a forecasting checkpoint over scenarios of the database (run by `staged_predict`)."""

from __future__ import annotations

from dataclasses import asdict, is_dataclass
from pathlib import Path

import numpy as np
from rich.markup import escape
import torch
from rich.console import Console

import duckdb
import pyarrow as pa

from fmae_eval.db import Database
from fmae_eval.errors import FmaeError
from fmae_eval.features import FEATURE_VERSION, extract_batch
from fmae_eval.features.fetch import StorageRanges
from fmae_eval.lockwait import LOCK_WAIT_S
from fmae_eval.models.batch import collate
from fmae_eval.models.checkpoint import load_model
from fmae_eval.models.fast_forecast import fast_forecaster
from fmae_eval.predict.staged import staged_predict
from fmae_eval.predict.store import RunInfo, RunWrite, file_sha256, predictions_table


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
    return asdict(config) if is_dataclass(config) else config


def predict_checkpoint(db: Database, checkpoint: Path, run: str, scenario_ids: list[str], batch_size: int,
                       console: Console, lock_wait_s: float = LOCK_WAIT_S) -> RunWrite:
    """Forecasts the focal track of `scenario_ids` with `checkpoint` and writes run `run`.

    Features are extracted through short read-only connections and the forecasts staged on disk
    (`staged_predict`), so other processes can write the database while the model runs.
    A scenario whose forecast is not finite (NaN or infinite positions or probabilities) is left
    out of the run and recorded in ingest_errors (stage predict, source the checkpoint); the
    result lists them. With none left, the old run stays (`EmptyRunError`).
    """
    model, info = load_model(checkpoint)
    if info.model_kind != "forecast":
        raise FmaeError(f"{checkpoint}: a {info.model_kind} checkpoint cannot forecast; fine-tune it first "
                        "(`fmae train finetune --init ...`)")
    if info.feature_version is not None and str(info.feature_version) != str(FEATURE_VERSION):
        console.print(f"[yellow]note:[/] {escape(str(checkpoint))} was trained on features {info.feature_version}; "
                      f"this fmae extracts {FEATURE_VERSION}")
    forecaster = fast_forecaster(model.eval())
    info_row = RunInfo(run=run, kind="checkpoint", checkpoint_path=str(Path(checkpoint).resolve()),
                       checkpoint_sha256=file_sha256(checkpoint),
                       model_config={"kind": info.model_kind, "format": info.source_format,
                                     "config": _plain(info.model_config), "feature_version": info.feature_version})

    def read(con: duckdb.DuckDBPyConnection, chunk: list[str], ranges: StorageRanges) -> list:
        features, failures = extract_batch(con, chunk, ranges)
        if failures:
            raise FmaeError(f"cannot featurise {len(failures)} scenario(s): {failures[0].message()}")
        return features

    def forecast(features: list) -> pa.Table:
        ids_out, tracks_out, xy_out, prob_out = [], [], [], []
        with torch.inference_mode():
            for b in range(0, len(features), batch_size):
                part = features[b : b + batch_size]
                out = forecaster.forecast_focal(collate([f.to_sample() for f in part]))  # y_hat, pi only
                origin = np.array([f.origin_xy for f in part], dtype=np.float64)
                theta = np.array([f.theta for f in part], dtype=np.float64)
                xy_out.append(local_to_world(out["y_hat"].double().numpy(), origin, theta))
                prob_out.append(torch.softmax(out["pi"].double(), dim=-1).numpy())
                ids_out.extend(f.scenario_id for f in part)
                tracks_out.extend(f.focal_track_id for f in part)
        return predictions_table(ids_out, tracks_out, np.concatenate(xy_out), np.concatenate(prob_out))

    return staged_predict(db, info_row, scenario_ids, read, forecast, console, lock_wait_s)
