"""The failure-finding report's database: synthetic AV2 scenarios (lanes, agents, a focal track with its
ground truth) with the constant-velocity run `cv` and two runs whose six modes fan out around the ground
truth, `scratch` (wide) and `pretrain+finetune` (narrow, its name a character that needs escaping in a
selector), their probabilities rising with the mode; `scratch` lacks one scenario, so the report compares
the runs on the others. `mixed_db` adds multi-agent runs to a copy of it."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from fmae_eval import api
from fmae_eval.database.db import connect
from fmae_eval.predict.store import RunInfo, predictions_table, write_run
from fmae_eval.tasks import MULTI_AGENT
from tests.multiagent.helpers import noisy_worlds, scored_scenes, write_joint_run

FAN_RUNS = {"scratch": 1.0, "pretrain+finetune": 0.4}  # run -> the fan's spread
SCENARIOS = 14


def fan_run(db: Path, run: str, spread: float, skip: int = 0) -> None:
    """`run`: six modes fanning out from the ground truth by `spread` (bent further per scenario), mode m with
    probability (1 + m) / 21; the first `skip` scenarios (by id) left out."""
    con = connect(db)
    try:
        rows = con.execute("select scenario_id, track_id, x, y from focal_ground_truth order by scenario_id").fetchall()
        rows = rows[skip:]
        steps = np.arange(1, 61) / 60
        xy = np.zeros((len(rows), 6, 60, 2))
        for i, (_, _, x, y) in enumerate(rows):
            bend = spread * (1 + i % 4)
            for m in range(6):
                xy[i, m, :, 0] = np.asarray(x) + bend * (m - 2.5) * steps * 2
                xy[i, m, :, 1] = np.asarray(y) + bend * (m - 1.5) * steps
        probability = np.tile((1 + np.arange(6)) / 21, (len(rows), 1))
        table = predictions_table([r[0] for r in rows], [r[1] for r in rows], xy, probability)
        write_run(con, RunInfo(run, "submission"), table)
    finally:
        con.close()


@pytest.fixture(scope="session")
def finding_db(synthetic_datasets, tmp_path_factory: pytest.TempPathFactory) -> Path:
    data = synthetic_datasets(flat=(SCENARIOS, 24))
    db = tmp_path_factory.mktemp("report_finding") / "fmae.duckdb"
    api.ingest([data], db, split="val")
    api.predict(db, "cv", cv=True)
    for i, (run, spread) in enumerate(FAN_RUNS.items()):
        fan_run(db, run, spread, skip=1 if i == 0 else 0)
    return db


MA_RUNS = ("cv-ma", "worlds")  # the multi-agent runs of `mixed_db`
MA_WORLDS = 6


@pytest.fixture(scope="session")
def mixed_db(finding_db: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """`finding_db` (copied) with two multi-agent runs beside its single-agent ones: `cv-ma`, the
    constant-velocity baseline of every scored track, and `worlds`, six seeded joint worlds around the scored
    tracks' ground truth (the multi-agent tests' writer)."""
    db = tmp_path_factory.mktemp("report_mixed") / "fmae.duckdb"
    shutil.copy(finding_db, db)
    api.predict(db, MA_RUNS[0], cv=True, task=MULTI_AGENT)
    con = connect(db)
    try:
        scenes = scored_scenes(con)
        write_joint_run(con, MA_RUNS[1], scenes, noisy_worlds(scenes, seed=3, modes=MA_WORLDS))
    finally:
        con.close()
    return db
