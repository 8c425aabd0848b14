"""`torchrun --nproc_per_node 2 -m fmae_eval predict ...`: the ranks split the selection, stage Parquet
parts, rank 0 writes the run once; the run equals a single-process run."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from fmae_eval.cli import app
from fmae_eval.database.db import Database
from tests.consistency import assert_consistent
from tests.helpers import REPO_ROOT, ingest_into
from tests.predict.helpers import tiny_forecast_checkpoint

runner = CliRunner()
pytestmark = pytest.mark.slow  # torchrun


def _torchrun_predict(tmp_path: Path, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "COLUMNS": "200",
           "PYTHONPATH": os.pathsep.join([str(REPO_ROOT), os.environ.get("PYTHONPATH", "")])}
    return subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
         "-m", "fmae_eval", "--", "predict", *args],  # without --, torchrun takes --run for its --run-path
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300,
    )


def _rows(db: Path, run: str) -> dict[tuple[str, int], tuple]:
    with Database(db).reader() as con:
        rows = con.execute("select scenario_id, mode, track_id, probability, x, y, ade_m, fde_m from predictions "
                           "where run = ?", [run]).fetchall()
    return {(r[0], r[1]): r[2:] for r in rows}


def test_torchrun_predict_equals_a_single_process_run(synthetic_datasets, tmp_path: Path) -> None:
    data = synthetic_datasets(flat=(11, 21))  # an odd count: the two ranks get 5 and 6
    db = ingest_into(tmp_path / "tr.duckdb", data)
    checkpoint = tiny_forecast_checkpoint(tmp_path / "tiny.ckpt", seed=4)
    for model in (["--checkpoint", str(checkpoint)], ["--model", "cv"]):
        name = "cv" if "cv" in model else "model"
        single = runner.invoke(app, ["predict", "--db", str(db), "--run", f"{name}_1", *model, "--batch-size", "4"])
        assert single.exit_code == 0, single.output
        result = _torchrun_predict(tmp_path, "--db", str(db), "--run", f"{name}_2", *model, "--batch-size", "4")
        assert result.returncode == 0, result.stderr[-3000:]
        assert result.stdout.count("scenarios forecast") == 1  # rank 0 reports, once
        assert f"run {name}_2: 11 scenarios forecast" in result.stdout
        one, two = _rows(db, f"{name}_1"), _rows(db, f"{name}_2")
        # cv is the same SQL: equal to the bit; the model's float32 outputs change in their last bits with
        # the batch a scenario is padded in (ranks batch their own blocks), hence 1e-5 m (README: fast path)
        atol = 0.0 if name == "cv" else 1e-5
        assert one.keys() == two.keys() and len({k[0] for k in one}) == 11
        for key, (track, probability, x, y, ade, fde) in one.items():
            other = two[key]
            assert other[0] == track
            np.testing.assert_allclose([probability, ade, fde], [other[1], other[4], other[5]], rtol=0, atol=atol)
            np.testing.assert_allclose(np.array([x, y]), np.array([other[2], other[3]]), rtol=0, atol=atol)
    with Database(db).reader() as con:
        counts = con.execute("select run, num_scenarios, num_modes from runs order by run").fetchall()
    assert counts == [("cv_1", 11, 1), ("cv_2", 11, 1), ("model_1", 11, 6), ("model_2", 11, 6)]
    assert sorted(db.parent.glob(f".{db.name}.predict-*")) == []
    assert_consistent(db)
