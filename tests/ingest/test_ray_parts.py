"""Ingest's staged parts (`--engine ray`, fmae_eval/ingest/parts.py, docs/cluster.md "Exactly once"): a task
run again replaces its own parts, a batch whose insert fails is written scenario by scenario, and the parts a
killed driver left are never loaded by the run that goes on.

The first two run a Ray task's function in this process (real readers, real Parquet parts, a real database);
the last is slow (a local Ray, a driver killed by its PID) and skips without the ray extra.
"""

from __future__ import annotations

import signal
import time
from pathlib import Path

import pytest

from fmae_eval import api
from fmae_eval.database.db import Database
from fmae_eval.ingest.parts import STAGED_TABLES, StagedBatch, write_staged
from fmae_eval.ingest.tables import TableBatch, scenarios_table
from fmae_eval.ingest.writer import write_batch
from fmae_eval.sources.av2.discover import discover_av2
from fmae_eval.sources.av2.readers import StageTask, read_to_parts
from tests.consistency import assert_consistent
from tests.helpers import query_rows, start_fmae
from tests.ingest.test_ray_engine import _contents, needs_ray
from tests.test_ray_faults import _descendants, _end_leftovers

POLL_S = 0.005
WAIT_S = 300.0


def _sources(data: Path) -> list:
    return sorted(discover_av2([data]), key=lambda s: s.scenario_id)


def _staged_five(synthetic_datasets, tmp_path: Path, task: str) -> tuple[list, StagedBatch]:
    """Five synthetic scenarios' sources and their rows staged by one task in tmp_path/staging."""
    sources = _sources(synthetic_datasets(flat=(5, 92)))
    folder = tmp_path / "staging"
    folder.mkdir()
    staged, _ = read_to_parts(StageTask(sources, str(folder), task))
    assert isinstance(staged, StagedBatch)
    return sources, staged


def test_a_task_run_again_replaces_its_own_parts(synthetic_datasets, tmp_path: Path) -> None:
    data = synthetic_datasets(flat=(6, 91))
    local = tmp_path / "local.duckdb"
    api.ingest([data], local, workers=1)
    folder = tmp_path / "staging"
    folder.mkdir()
    task = StageTask(_sources(data), str(folder), "0000003")
    first, failures = read_to_parts(task)
    again, _ = read_to_parts(task)  # what Ray does when the task's worker died after staging
    assert first is not None and again is not None and failures == [] and first.paths == again.paths
    tables = [table for table, _ in again.paths]
    assert tables == [*STAGED_TABLES, "ground_truth"]
    assert sorted(p.name for p in folder.iterdir()) == sorted(f"0000003-{t}.arrow" for t in tables)
    db = tmp_path / "staged.duckdb"
    with Database(db).writer() as con:
        assert write_staged(con, [again], replace_present=False) == []
    assert list(folder.iterdir()) == []  # committed parts are removed
    assert _contents(db) == _contents(local)
    assert_consistent(db)


def test_a_batch_that_fails_to_insert_is_written_scenario_by_scenario(synthetic_datasets, tmp_path: Path) -> None:
    sources, staged = _staged_five(synthetic_datasets, tmp_path, "0000000")
    db = tmp_path / "x.duckdb"
    taken = sources[2].scenario_id
    with Database(db).writer() as con:
        # the scenario's id taken by a row of another source: its insert violates the primary key
        con.register("taken", scenarios_table([s for s in staged.scenarios if s["scenario_id"] == taken]))
        con.execute("insert into scenarios by name select * replace ('elsewhere' as source_uri), "
                    "now()::timestamp as ingested_at from taken")
        con.unregister("taken")
        failures = write_staged(con, [staged], replace_present=False)
    assert [(f.scenario_id, f.stage) for f in failures] == [(taken, "write")]
    assert query_rows(db, "select count(*) from scenarios") == [(5,)]
    assert query_rows(db, "select count(distinct scenario_id) from object_states") == [(4,)]


def test_a_worker_that_cannot_see_the_folder_sends_its_rows_back(synthetic_datasets, tmp_path: Path) -> None:
    # a node that does not mount the database's folder: the task's rows come back for the driver's writer
    sources = _sources(synthetic_datasets(flat=(5, 92)))
    sent, failures = read_to_parts(StageTask(sources, str(tmp_path / "not-mounted-here"), "0000000"))
    assert isinstance(sent, TableBatch) and failures == []
    assert [s["scenario_id"] for s in sent.scenarios] == [s.scenario_id for s in sources]
    assert not (tmp_path / "not-mounted-here").exists()


def test_only_the_screened_scenarios_of_a_part_are_loaded(synthetic_datasets, tmp_path: Path) -> None:
    # a log's chunk of which the driver's screening keeps some windows (the others present, or cut from
    # another log): only those are loaded from the chunk's parts, with all their rows
    sources, staged = _staged_five(synthetic_datasets, tmp_path, "0000001")
    kept = {sources[0].scenario_id, sources[3].scenario_id}
    part = staged.only(kept)
    assert part is not None and len(part) == 2 and staged.only(set()) is None
    db, reference = tmp_path / "kept.duckdb", tmp_path / "reference.duckdb"
    with Database(reference).writer() as con:  # the same rows through the local writer
        assert write_batch(con, TableBatch.of([t for t in staged.table().split() if t.scenario_id in kept]),
                           replace=False) == []
    with Database(db).writer() as con:
        assert write_staged(con, [part], replace_present=False) == []
    assert query_rows(db, "select scenario_id from scenarios order by 1") == sorted((i,) for i in kept)
    assert _contents(db) == _contents(reference)
    assert query_rows(db, "select * from ground_truth order by all") == query_rows(
        reference, "select * from ground_truth order by all")


@pytest.mark.slow
@needs_ray
def test_a_killed_drivers_parts_are_never_loaded_and_the_rerun_completes(synthetic_datasets, tmp_path: Path) -> None:
    data = synthetic_datasets(flat=(40, 93))  # 3 read tasks, 3 batches of 16
    local = tmp_path / "local.duckdb"
    api.ingest([data], local, workers=1)
    db = tmp_path / "ray.duckdb"
    args = ("ingest", "av2", str(data), "--db", str(db), "--engine", "ray", "--ray-cpus", "2", "--batch-size", "16")
    process = start_fmae(*args)
    ray_processes: dict[int, str] = {}
    staged = f".{db.name}.ingest-"
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline and process.poll() is None:
        ray_processes.update(_descendants(process.pid))
        if [p for folder in tmp_path.glob(staged + "*") for p in folder.glob("*.arrow")]:
            process.send_signal(signal.SIGKILL)
            break
        time.sleep(POLL_S)
    process.communicate(timeout=WAIT_S)
    _end_leftovers(ray_processes)
    assert process.returncode == -signal.SIGKILL, "the ingest ended before a part was staged"
    assert sorted(tmp_path.glob(staged + "*"))  # the killed driver's folder, with its parts
    assert_consistent(db)
    done = start_fmae(*args)
    _, stderr = done.communicate(timeout=WAIT_S)
    assert done.returncode == 0, stderr[-3000:]
    assert _contents(db) == _contents(local)  # nothing twice, nothing missing
    assert sorted(tmp_path.glob(staged + "*")) == []
    assert_consistent(db)
