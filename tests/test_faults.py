"""kill -9 at several points of ingest, features build, predict and import: the database stays
consistent (fmae check's invariants), nothing partial is visible, and running the same command
again finishes the job. (Training's kill tests are in tests/trainers/test_faults.py.)"""

from __future__ import annotations

import os
import shutil
import signal
import time
from pathlib import Path

import pytest

from fmae_eval.database.db import Database
from tests.consistency import assert_consistent
from tests.helpers import start_fmae

pytestmark = pytest.mark.slow  # subprocesses killed with SIGKILL

# seconds after the command starts (Python start and imports take most of the first second)
KILL_AFTER_S = (0.9, 2.0)


def _run_to_the_end(*args: str) -> None:
    process = start_fmae(*args)
    out, err = process.communicate(timeout=300)
    assert process.returncode == 0, (args, out, err)


def _kill_after(delay_s: float, *args: str) -> int | None:
    """Starts `fmae ARGS`, SIGKILLs it after `delay_s` (unless it finished); returns its exit code if it finished."""
    process = start_fmae(*args)
    deadline = time.monotonic() + delay_s
    while time.monotonic() < deadline and process.poll() is None:
        time.sleep(0.01)
    if process.poll() is None:
        os.kill(process.pid, signal.SIGKILL)
    process.communicate(timeout=60)
    return process.returncode


def _count(db: Path, query: str) -> int:
    with Database(db).reader() as con:
        return con.execute(query).fetchall()[0][0]


@pytest.fixture(scope="module")
def scored(synthetic_datasets, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(data folder, database): 240 scenarios ingested, features built, a run `cv` and its submission file."""
    data = synthetic_datasets(flat=(240, 6))  # the ingest tests' long_run: written once
    folder = tmp_path_factory.mktemp("faults")
    db = folder / "base.duckdb"
    _run_to_the_end("ingest", "av2", str(data), "--db", str(db), "--workers", "2")
    _run_to_the_end("predict", "--db", str(db), "--run", "cv", "--model", "cv")
    _run_to_the_end("export", "submission", "--db", str(db), "--run", "cv", "--out", str(folder / "cv.parquet"))
    return data, db


@pytest.mark.parametrize("delay_s", KILL_AFTER_S)
def test_kill_during_ingest(delay_s: float, scored: tuple[Path, Path], tmp_path: Path) -> None:
    data, _ = scored
    db = tmp_path / "f.duckdb"
    _kill_after(delay_s, "ingest", "av2", str(data), "--db", str(db), "--workers", "2", "--batch-size", "32")
    if db.exists():
        assert_consistent(db)
        assert _count(db, "select count(*) from ingest_errors") == 0  # a kill is not a bad scenario
    _run_to_the_end("ingest", "av2", str(data), "--db", str(db), "--workers", "2")
    assert _count(db, "select count(*) from scenarios") == 240
    assert_consistent(db)


@pytest.mark.parametrize("delay_s", KILL_AFTER_S)
def test_kill_during_features_build(delay_s: float, scored: tuple[Path, Path], tmp_path: Path) -> None:
    db = tmp_path / "f.duckdb"
    shutil.copy(scored[1], db)
    _kill_after(delay_s, "features", "build", "--db", str(db), "--batch-size", "16")
    assert_consistent(db)
    _run_to_the_end("features", "build", "--db", str(db))
    assert _count(db, "select count(*) from scenario_features") == 240
    assert_consistent(db)


@pytest.mark.parametrize("delay_s", KILL_AFTER_S)
def test_kill_during_predict(delay_s: float, scored: tuple[Path, Path], tmp_path: Path) -> None:
    db = tmp_path / "f.duckdb"
    shutil.copy(scored[1], db)
    before = _count(db, "select count(*) from predictions where run = 'cv'")
    _kill_after(delay_s, "predict", "--db", str(db), "--run", "cv", "--model", "cv")
    assert_consistent(db)
    assert _count(db, "select count(*) from predictions where run = 'cv'") == before  # old run or new, whole
    _run_to_the_end("predict", "--db", str(db), "--run", "again", "--model", "cv")
    assert _count(db, "select num_scenarios from runs where run = 'again'") == 240
    assert_consistent(db)


@pytest.mark.parametrize("delay_s", KILL_AFTER_S)
def test_kill_during_import(delay_s: float, scored: tuple[Path, Path], tmp_path: Path) -> None:
    db = tmp_path / "f.duckdb"
    shutil.copy(scored[1], db)
    submission = scored[1].parent / "cv.parquet"
    _kill_after(delay_s, "import", "submission", str(submission), "--db", str(db), "--run", "imported")
    assert_consistent(db)
    landed = _count(db, "select count(*) from runs where run = 'imported'")
    assert landed in (0, 1)
    if landed:
        assert _count(db, "select num_scenarios from runs where run = 'imported'") == 240
    _run_to_the_end("import", "submission", str(submission), "--db", str(db), "--run", "imported")
    assert _count(db, "select count(distinct scenario_id) from predictions where run = 'imported'") == 240
    assert_consistent(db)
