"""`torchrun --nproc_per_node 2 -m fmae_eval predict ...`: the ranks split the selection, stage Parquet
parts, rank 0 writes the run once; the run equals a single-process run."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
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
        # the batch a scenario is padded in (ranks batch their own blocks), hence 1e-5 m (docs/runs.md: fast path)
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


def test_torchrun_ranks_read_the_feature_cache(synthetic_datasets, tmp_path: Path) -> None:
    """With the features built, each rank reads its block's features from the cache: a scenario whose raw rows
    moved without a re-ingest (its cache row still current) is forecast as before the move."""
    db = ingest_into(tmp_path / "trc.duckdb", synthetic_datasets(flat=(11, 21)), features=True)
    checkpoint = tiny_forecast_checkpoint(tmp_path / "tiny.ckpt", seed=4)
    model = ["--checkpoint", str(checkpoint), "--batch-size", "4"]
    single = runner.invoke(app, ["predict", "--db", str(db), "--run", "before", *model])
    assert single.exit_code == 0, single.output
    with Database(db).writer() as con:
        moved = con.execute("select min(scenario_id) from scenarios").fetchall()[0][0]
        con.execute("update object_states set position_x = position_x + 3.0 where scenario_id = ?", [moved])
    result = _torchrun_predict(tmp_path, "--db", str(db), "--run", "ranks", *model)
    assert result.returncode == 0, result.stderr[-3000:]
    one, two = _rows(db, "before"), _rows(db, "ranks")
    assert one.keys() == two.keys() and len({k[0] for k in one}) == 11
    for key, (track, probability, x, y, _, _) in one.items():
        other = two[key]
        assert other[0] == track
        np.testing.assert_allclose(np.array([probability, *x, *y]), np.array([other[1], *other[2], *other[3]]),
                                   rtol=0, atol=1e-5)


# holds the database as soon as the predict's staging folder appears: rank 0 then waits for it
# (--lock-wait) while rank 1 waits for rank 0 in a collective, both inside torchrun's group
LOCK_WHEN_STAGED = """
import duckdb, os, sys, time
db = sys.argv[1]
staged = "." + os.path.basename(db) + ".predict-"
while not any(name.startswith(staged) for name in os.listdir(os.path.dirname(db))):
    time.sleep(0.002)
while True:
    try:
        con = duckdb.connect(db)
        break
    except duckdb.Error:  # a rank's read-only connection holds it a moment
        time.sleep(0.002)
print("held", flush=True)
time.sleep(600)
"""


def _children(pid: int) -> list[int]:
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                found.append(int(entry.name))
    return found


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc to find the ranks")
def test_killing_the_torchrun_agent_ends_its_ranks(synthetic_datasets, tmp_path: Path) -> None:
    """Issue 22 #11: the ranks of a killed agent slept in TCPStore retries for minutes; each rank now
    dies with its parent (fmae_eval.processes) within a few seconds."""
    from tests.test_processes import GONE_WITHIN_S, alive, wait_gone

    db = ingest_into(tmp_path / "orphans.duckdb", synthetic_datasets(flat=(11, 21)))
    holder = subprocess.Popen([sys.executable, "-c", LOCK_WHEN_STAGED, str(db)], stdout=subprocess.PIPE, text=True)
    env = {**os.environ, "OMP_NUM_THREADS": "1",
           "PYTHONPATH": os.pathsep.join([str(REPO_ROOT), os.environ.get("PYTHONPATH", "")])}
    agent = subprocess.Popen(
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", "-m", "fmae_eval",
         "--", "predict", "--db", str(db), "--run", "cv", "--model", "cv", "--lock-wait", "300"],
        cwd=tmp_path, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ranks: list[int] = []
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
        ranks = _children(agent.pid)
        assert len(ranks) == 2 and all(alive(r) for r in ranks), ranks
        time.sleep(1.0)  # the ranks are waiting: rank 0 for the lock, rank 1 for rank 0
        assert agent.poll() is None and all(alive(r) for r in ranks)
        agent.send_signal(signal.SIGKILL)
        agent.wait()
        assert wait_gone(ranks, GONE_WITHIN_S) == [], f"ranks outlived the agent by {GONE_WITHIN_S} s"
    finally:
        for process in (agent, holder):
            process.kill()
            process.wait()
        for rank in ranks:
            if alive(rank):
                os.kill(rank, signal.SIGKILL)
    with Database(db).reader() as con:  # nothing was written: the run is written whole or not at all
        assert con.execute("select count(*) from runs").fetchall() == [(0,)]
    assert_consistent(db)
