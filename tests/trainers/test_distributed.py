"""`fmae train` as two CPU processes of torch.distributed.run (gloo): shards, reduced metrics, one writer."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from fmae_eval.database.db import Database
from fmae_eval.features.dataset import load_features
from fmae_eval.models import load_model
from fmae_eval.models.batch import collate
from tests.trainers.helpers import NUM_TRAIN, NUM_VAL, rows
from trainers.metrics import MetricSums

pytestmark = pytest.mark.slow  # subprocesses (torchrun, kills)


def test_two_processes_train_together(feature_db: Path, tmp_path: Path) -> None:
    out = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "COLUMNS": "200"}
    result = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
         "-m", "fmae_eval", "train", "scratch", "--db", str(feature_db), "--out", str(out), "--size", "tiny",
         "--epochs", "2", "--batch-size", "4", "--warmup-epochs", "1"],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300,
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert result.stdout.count("finished") == 1  # only rank 0 reports, on stdout
    assert "2 process(es)" in result.stderr  # a note
    assert rows(feature_db, "select world_size, num_train_scenarios, num_val_scenarios, status from train_runs") == [
        (2, NUM_TRAIN, NUM_VAL, "finished")]
    logged = rows(feature_db, "select epoch, minADE6, minFDE6, MR1 from train_epochs order by epoch")
    assert [r[0] for r in logged] == [0, 1]

    # the logged metrics cover all validation scenarios (uneven shards of 2 and 1), each once
    model, _ = load_model(out / "last.ckpt")
    val_ids = [r[0] for r in rows(feature_db, "select scenario_id from scenarios where split = 'val' order by 1")]
    batch = collate(load_features(Database(feature_db), val_ids))
    sums = MetricSums.zeros()
    with torch.no_grad():
        sums.add_forecast(model(batch), batch)
    alone = sums.as_dict()
    assert float(sums.count) == NUM_VAL
    assert logged[-1][1:] == pytest.approx((alone["minADE6"], alone["minFDE6"], alone["MR1"]), rel=1e-4)
