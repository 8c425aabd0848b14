"""Shared by the trainer tests: a database of scenario rows, random samples for them, tiny runs."""

from __future__ import annotations

import zlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from fmae_eval.database.db import connect
from fmae_eval.database.selection import ScenarioSelection
from fmae_eval.models.sizes import forecast_config, pretrain_config
from tests.models.helpers import random_sample
from trainers.config import Recipe, TrainConfig

CITIES = ("miami", "pittsburgh", "austin", "dearborn", "palo-alto", "washington-dc")
MAX_AGENTS = 6
NUM_LANES = 4
NUM_TRAIN = 8  # the session database of the feature_db fixture
NUM_VAL = 3  # odd, so two processes get uneven validation shards


def make_db(path: Path, num_train: int = 24, num_val: int = 8) -> Path:
    """A database whose scenarios table lists s000.. (train first), cities in turn; no other rows."""
    con = connect(path)
    try:
        for i in range(num_train + num_val):
            con.execute(
                "insert into scenarios (scenario_id, split, city, focal_track_id, source, source_uri, map_uri, "
                "num_timesteps, num_tracks, num_lane_segments, start_timestamp_ns, end_timestamp_ns, ingested_at) "
                "values (?, ?, ?, 'focal', 'av2', 'memory', null, 110, 1, 1, null, null, current_timestamp)",
                [f"s{i:03d}", "train" if i < num_train else "val", CITIES[i % len(CITIES)]],
            )
    finally:
        con.close()
    return path


def sample_for(scenario_id: str) -> dict[str, Any]:
    seed = zlib.crc32(scenario_id.encode())
    return random_sample(1 + seed % MAX_AGENTS, NUM_LANES, torch.Generator().manual_seed(seed), scenario_id)


def random_reader(db: Path, scenario_ids: Sequence[str]) -> list[dict[str, Any]]:
    """A feature reader for tests: the same random sample for an id every time."""
    return [sample_for(i) for i in scenario_ids]


def tiny_config(db: Path, out: Path, phase: str = "scratch", epochs: int = 2, init: Path | None = None,
                **overrides: Any) -> TrainConfig:
    init_checkpoint = None
    if phase == "pretrain":
        model = pretrain_config("tiny", 0.2)
    elif init is not None:
        from trainers.finetune import read_init

        init_checkpoint = read_init(init, 0.2)  # as the command does: the run does not read it again
        model = init_checkpoint.model_config
    else:
        model = forecast_config("tiny", 0.2)
    values = dict(phase=phase, db=db, out=out, model=model, init=init, init_checkpoint=init_checkpoint,
                  train=ScenarioSelection(split="train"), val=ScenarioSelection(split="val"),
                  recipe=Recipe(epochs=epochs, batch_size=8, warmup_epochs=1))
    values.update(overrides)
    return TrainConfig(**values)


def rows(db: Path, sql: str, params: list | None = None) -> list[tuple]:
    con = connect(db, read_only=True)
    try:
        return con.execute(sql, params or []).fetchall()
    finally:
        con.close()
