"""`--engine ray` under faults (docs/cluster.md, "Exactly once"): a Ray worker process killed by its PID
while it forecasts or reads is restarted and its work retried, no row twice; a predict whose driver is
SIGKILLed leaves no run and no half-written table, and the same command then completes. Each kill waits
for an observable event (the worker's process running the call, a staged part appearing), never a sleep.

Slow (each run starts a local Ray); skipped when the ray extra is not installed (CI installs it).
"""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from fmae_eval import api
from tests.consistency import assert_consistent
from tests.helpers import ingest_into, query_rows, start_fmae
from tests.ingest.test_ray_engine import _contents, needs_ray
from tests.predict.helpers import tiny_forecast_checkpoint

pytestmark = [pytest.mark.slow, needs_ray]

POLL_S = 0.005
WAIT_S = 300.0


def _descendants(root: int) -> dict[int, str]:
    """The processes under `root` (its children, theirs, ...) with their command lines (Ray's workers
    carry their task's name there: `ray::_Holder.run` while an actor forecasts)."""
    parents: dict[int, int] = {}
    titles: dict[int, str] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
            titles[int(entry)] = Path(f"/proc/{entry}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        parents[int(entry)] = int(stat.rsplit(")", 1)[1].split()[1])
    found: dict[int, str] = {}
    frontier = [root]
    while frontier:
        parent = frontier.pop()
        for pid, ppid in parents.items():
            if ppid == parent and pid not in found:
                found[pid] = titles.get(pid, "")
                frontier.append(pid)
    return found


def _kill_when(process, event: Callable[[], int | None]) -> int:
    """SIGKILLs the PID `event()` returns once it returns one; fails if `process` ends first."""
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        pid = event()
        if pid is not None:
            os.kill(pid, signal.SIGKILL)
            return pid
        if process.poll() is not None:
            pytest.fail(f"the run ended before the event: {process.stderr.read()[-2000:]}")
        time.sleep(POLL_S)
    pytest.fail("the event never came")


def _worker_running(process, title: str) -> Callable[[], int | None]:
    def event() -> int | None:
        return next((pid for pid, line in _descendants(process.pid).items() if line.startswith(title)), None)
    return event


def _finish(process) -> tuple[int, str]:
    _, stderr = process.communicate(timeout=WAIT_S)
    return process.returncode, stderr


def _end_leftovers(pids: dict[int, str]) -> None:
    """The processes of a Ray whose driver was killed (ours: started by the run under test)."""
    for pid in pids:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def _forecasts(db: Path, run: str) -> dict[tuple[str, int], tuple]:
    rows = query_rows(db, f"select scenario_id, mode, x, y, probability from predictions where run = '{run}'")
    assert len(rows) == len({(r[0], r[1]) for r in rows})  # no row twice
    return {(r[0], r[1]): r[2:] for r in rows}


def _assert_close(db: Path, run: str, reference: str) -> None:
    one, two = _forecasts(db, reference), _forecasts(db, run)
    assert one and one.keys() == two.keys()
    for key, (x, y, p) in one.items():
        np.testing.assert_allclose(p, two[key][2], rtol=0, atol=1e-5)
        np.testing.assert_allclose(np.array([x, y]), np.array([two[key][0], two[key][1]]), rtol=0, atol=1e-5)


@pytest.fixture(scope="module")
def scenes(synthetic_datasets, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """60 synthetic scenarios with a local run `local` of a tiny model, and the model."""
    root = tmp_path_factory.mktemp("ray_faults")
    db = ingest_into(root / "faults.duckdb", synthetic_datasets(flat=(60, 71)))
    checkpoint = tiny_forecast_checkpoint(root / "tiny.ckpt", seed=5)
    api.predict(db, "local", checkpoint=checkpoint, batch_size=2)
    return db, checkpoint


def _predict(db: Path, checkpoint: Path, run: str):
    # --batch-size 2: 16-scenario chunks, 4 of them, 2 to each actor
    return start_fmae("predict", "--db", str(db), "--run", run, "--checkpoint", str(checkpoint), "--batch-size", "2",
                      "--engine", "ray", "--ray-cpus", "2", "--num-actors", "2")


def test_an_actor_killed_while_it_forecasts_is_retried(scenes) -> None:
    db, checkpoint = scenes
    process = _predict(db, checkpoint, "killed_actor")
    _kill_when(process, _worker_running(process, "ray::_Holder.run"))
    code, stderr = _finish(process)
    assert code == 0, stderr[-3000:]
    _assert_close(db, "killed_actor", "local")
    assert query_rows(db, "select num_scenarios from runs where run = 'killed_actor'") == [(60,)]
    assert sorted(db.parent.glob(f".{db.name}.predict-*")) == []
    assert_consistent(db)


def test_a_killed_driver_leaves_no_run_and_a_rerun_completes(scenes) -> None:
    db, checkpoint = scenes
    process = _predict(db, checkpoint, "killed_driver")
    staged = f".{db.name}.predict-"
    ray_processes: dict[int, str] = {}

    def first_part() -> int | None:
        ray_processes.update(_descendants(process.pid))
        parts = [p for folder in db.parent.glob(staged + "*") for p in folder.glob("part-*.parquet")]
        return process.pid if parts else None

    _kill_when(process, first_part)
    process.communicate(timeout=WAIT_S)
    _end_leftovers(ray_processes)
    assert process.returncode == -signal.SIGKILL
    assert query_rows(db, "select count(*) from runs where run = 'killed_driver'") == [(0,)]
    assert query_rows(db, "select count(*) from predictions where run = 'killed_driver'") == [(0,)]
    assert_consistent(db)
    assert sorted(db.parent.glob(staged + "*"))  # the killed run's folder, removed by the next predict
    code, stderr = _finish(_predict(db, checkpoint, "killed_driver"))
    assert code == 0, stderr[-3000:]
    _assert_close(db, "killed_driver", "local")
    assert sorted(db.parent.glob(staged + "*")) == []
    assert_consistent(db)


def test_a_worker_killed_while_it_reads_is_retried(synthetic_datasets, tmp_path: Path) -> None:
    data = synthetic_datasets(flat=(40, 73))  # 3 read tasks of 16 scenarios
    local = tmp_path / "local.duckdb"
    api.ingest([data], local, workers=1)
    db = tmp_path / "ray.duckdb"
    process = start_fmae("ingest", "av2", str(data), "--db", str(db), "--engine", "ray", "--ray-cpus", "2")
    _kill_when(process, _worker_running(process, "ray::read_to_parts"))
    code, stderr = _finish(process)
    assert code == 0, stderr[-3000:]
    assert _contents(db) == _contents(local)
    assert_consistent(db)
