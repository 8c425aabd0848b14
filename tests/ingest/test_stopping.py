"""Stopping an ingest: SIGKILL, SIGTERM or Ctrl-C at any point leaves no reader process and no
spill folder behind (a later run removes a killed run's), says in one line what was kept, and
records no false error rows."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import pytest

from fmae_eval.database.db import connect
from fmae_eval.ingest import loop as run
from fmae_eval.sources.av2 import ingest as av2_ingest
from fmae_eval.sources.av2 import readers
from fmae_eval.sources.av2.discover import discover_av2
from tests.consistency import assert_consistent
from tests.helpers import StopLostInQuery, message_lines, scenario_and_error_counts, start_fmae

pytestmark = pytest.mark.slow  # subprocesses and signals

SPILL_BASES = (readers.SHM, Path(os.environ.get("TMPDIR", "/tmp")))


def _children(pid: int) -> set[int]:
    found = set()
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            text = stat.read_text()
        except OSError:
            continue
        fields = text[text.rindex(")") + 2 :].split()
        if int(fields[1]) == pid:
            found.add(int(stat.parent.name))
    return found


def _running(pid: int) -> bool:
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return text[text.rindex(")") + 2 :].split()[0] != "Z"


def _wait_for_readers(process, count: int = 2, timeout_s: float = 30.0) -> set[int]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        readers = _children(process.pid)
        if len(readers) >= count:
            return readers
        assert process.poll() is None, process.communicate()
        time.sleep(0.01)
    pytest.fail(f"no {count} reader processes after {timeout_s} s")


def _spill_folders(pid: int) -> list[Path]:
    return [f for base in SPILL_BASES if base.is_dir() for f in base.glob(f"{readers.SPILL_PREFIX}{pid}-*")]


def _assert_gone(pids: set[int], within_s: float = 5.0) -> None:
    deadline = time.monotonic() + within_s
    while any(_running(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not [p for p in pids if _running(p)], "reader processes outlived the ingest"


def _ingest(data: Path, db: Path):
    return start_fmae("ingest", "av2", str(data), "--db", str(db), "--workers", "2", "--batch-size", "32")


def test_sigkill_kills_the_readers_and_the_next_run_removes_the_spill_folder(long_run, synth_dataset,
                                                                           tmp_path) -> None:
    process = _ingest(long_run, tmp_path / "k.duckdb")
    readers = _wait_for_readers(process)
    spill = _spill_folders(process.pid)
    assert len(spill) == 1  # named after its owner
    process.kill()
    process.communicate()
    _assert_gone(readers)
    assert spill[0].exists()  # nobody could clean up: the owner was killed outright
    later = start_fmae("ingest", "av2", str(synth_dataset / "val"), "--db", str(tmp_path / "other.duckdb"))
    later.communicate(timeout=60)
    assert later.returncode == 0
    assert not spill[0].exists()


def test_stale_spill_folders_of_live_processes_stay(tmp_path: Path) -> None:
    mine = tmp_path / f"{readers.SPILL_PREFIX}{os.getpid()}-abc"
    other = tmp_path / f"{readers.SPILL_PREFIX}not-a-pid"
    dead_pid = max(int(p.name) for p in Path("/proc").glob("[0-9]*")) + 10_000  # beyond any live pid
    dead = tmp_path / f"{readers.SPILL_PREFIX}{dead_pid}-abc"
    for folder in (mine, other, dead):
        folder.mkdir()
        (folder / "0-object_states.arrow").write_bytes(b"x")
    assert readers.remove_stale_spill_folders([tmp_path]) == [dead]
    assert mine.exists() and other.exists() and not dead.exists()


def test_sigterm_cleans_up_and_says_what_was_kept(long_run, tmp_path) -> None:
    db = tmp_path / "t.duckdb"
    process = _ingest(long_run, db)
    readers = _wait_for_readers(process)
    time.sleep(0.3)
    process.send_signal(signal.SIGTERM)
    _, stderr = process.communicate(timeout=60)
    lines = message_lines(stderr)
    if process.returncode == 0:
        pytest.skip("the ingest finished before SIGTERM arrived (a very fast machine)")
    assert process.returncode == 143, stderr
    assert len(lines) == 1 and lines[0].startswith("error: stopped by SIGTERM:"), stderr
    kept = int(lines[0].split(": ")[2].split(" ")[0])
    _assert_gone(readers)
    assert _spill_folders(process.pid) == []
    assert scenario_and_error_counts(db) == (kept, 0)
    assert_consistent(db)


@pytest.mark.parametrize("delay_s", [0.0, 0.25, 0.6])
def test_ctrl_c_at_any_point(long_run, tmp_path, delay_s: float) -> None:
    db = tmp_path / "c.duckdb"
    process = _ingest(long_run, db)
    readers = _wait_for_readers(process)
    time.sleep(delay_s)
    process.send_signal(signal.SIGINT)
    _, stderr = process.communicate(timeout=60)
    assert "Traceback" not in stderr and "KeyboardInterrupt" not in stderr, stderr
    if process.returncode == 0:
        assert scenario_and_error_counts(db) == (240, 0)  # it finished first
        assert_consistent(db)
    else:
        assert process.returncode == 130, stderr
        lines = message_lines(stderr)
        assert len(lines) == 1 and lines[0].startswith("error: interrupted (Ctrl-C): "), stderr
        kept = int(lines[0].split(": ")[2].split(" ")[0])
        assert scenario_and_error_counts(db) == (kept, 0)
        assert_consistent(db)
    _assert_gone(readers)
    assert _spill_folders(process.pid) == []
    again = _ingest(long_run, db)  # goes on: what was committed is skipped, nothing is a failure
    stdout, stderr = again.communicate(timeout=60)
    assert again.returncode == 0, stdout + stderr
    assert scenario_and_error_counts(db) == (240, 0)
    assert_consistent(db)


class _InterruptedOnCommit:
    """A connection on which Ctrl-C lands during the `at`-th commit (just as it completes)."""

    def __init__(self, con, at: int) -> None:
        self._con, self._at, self.commits = con, at, 0

    def execute(self, sql: str, *args):
        result = self._con.execute(sql, *args)
        if sql == "commit":
            self.commits += 1
            if self.commits == self._at:
                os.kill(os.getpid(), signal.SIGINT)
        return result

    def __getattr__(self, name: str):
        return getattr(self._con, name)


@pytest.mark.parametrize("workers", [1, 2])
def test_ctrl_c_on_a_commit_counts_that_batch(two_chunks: Path, tmp_path: Path, workers: int) -> None:
    db = tmp_path / "i.duckdb"
    con = connect(db)
    sources = discover_av2([two_chunks])
    with pytest.raises(run.IngestStopped) as stopped:
        av2_ingest.ingest_av2(_InterruptedOnCommit(con, at=1), sources,
                       run.IngestConfig(workers=workers, batch_size=readers.READ_CHUNK))
    assert stopped.value.exit_code == 130
    assert str(stopped.value).startswith(f"interrupted (Ctrl-C): {readers.READ_CHUNK} scenarios committed by this run")
    con.close()
    assert scenario_and_error_counts(db) == (readers.READ_CHUNK, 0)
    assert_consistent(db)


def test_a_stop_lost_in_a_query_still_stops_the_ingest(two_chunks: Path, tmp_path: Path) -> None:
    """SIGTERM whose exception is lost inside the query for the scenarios already present (the first one
    the writing loop makes): the ingest stops at its next step with nothing written, instead of running
    to its end as if no signal had come."""
    db = tmp_path / "lost.duckdb"
    con = connect(db)
    lost = StopLostInQuery(con, when=lambda sql: "from scenarios where scenario_id in" in sql)
    with pytest.raises(run.IngestStopped) as stopped:
        av2_ingest.ingest_av2(lost, discover_av2([two_chunks]), run.IngestConfig(workers=1))
    assert lost.lost
    assert stopped.value.exit_code == 143
    assert str(stopped.value).startswith("stopped by SIGTERM: 0 scenarios committed by this run")
    con.close()
    assert scenario_and_error_counts(db) == (0, 0)
    assert_consistent(db)
