"""A database or disk that fails mid-ingest: the real cause, once, what was kept, no false error rows."""

from __future__ import annotations

import subprocess
import uuid
from pathlib import Path

import duckdb
import pytest

from fmae_eval.database.db import connect
from fmae_eval.ingest import loop as run
from fmae_eval.sources.av2 import ingest as av2_ingest
from fmae_eval.sources.av2 import readers
from fmae_eval.sources.av2.discover import discover_av2
from tests.consistency import assert_consistent
from tests.helpers import message_lines, scenario_and_error_counts, start_fmae

pytestmark = pytest.mark.slow  # subprocesses and signals


@pytest.fixture
def small_disk(tmp_path: Path):
    """A 12 MB tmpfs: room for the schema and a batch or two of synthetic scenarios, not for 64."""
    mount_point = tmp_path / f"disk-{uuid.uuid4().hex[:8]}"
    mount_point.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=12m", "tmpfs", str(mount_point)],
                             capture_output=True, text=True, check=False)
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here ({mounted.stderr.strip() or 'mount failed'}); "
                    "the injected-error test covers the same path")
    try:
        yield mount_point
    finally:
        subprocess.run(["umount", "-l", str(mount_point)], capture_output=True, check=False)


def test_disk_full_during_ingest(long_run: Path, small_disk: Path) -> None:
    db = small_disk / "fmae.duckdb"
    process = start_fmae("ingest", "av2", str(long_run), "--db", str(db), "--workers", "2", "--batch-size", "16")
    stdout, stderr = process.communicate(timeout=120)
    assert process.returncode == 2, stdout + stderr
    lines = message_lines(stderr)
    assert len(lines) == 1 and lines[0].startswith("error:"), stderr
    assert "No space left on device" in lines[0] and "cannot rollback" not in lines[0]
    kept = int(lines[0].split(" scenarios committed by this run are kept")[0].rsplit(" ", 1)[1])
    assert scenario_and_error_counts(db) == (kept, 0)  # the committed batches, and no false error rows
    assert_consistent(db)


class _FailingConnection:
    """A connection whose commits fail from the `fails_at`-th on, as DuckDB's do once the disk is
    full; after the first failure the database is invalidated, as DuckDB does after a fatal error."""

    def __init__(self, con: duckdb.DuckDBPyConnection, fails_at: int, error: duckdb.Error) -> None:
        self._con, self._fails_at, self._error = con, fails_at, error
        self.commits = 0
        self.failed = False

    def execute(self, sql: str, *args):
        if self.failed and sql.strip().lower() != "rollback":
            raise duckdb.FatalException("FATAL Error: Failed: database has been invalidated because of a previous "
                                        "fatal error. The database must be restarted prior to being used again.")
        if sql == "commit":
            self.commits += 1
            if self.commits >= self._fails_at:
                self.failed = True
                raise self._error
        return self._con.execute(sql, *args)

    def __getattr__(self, name: str):
        return getattr(self._con, name)


@pytest.mark.parametrize("error", [
    duckdb.IOException('IO Error: Could not write file "fmae.duckdb.wal": No space left on device'),
    duckdb.TransactionException('TransactionContext Error: Failed to commit: Could not write file "x.wal": '
                                "No space left on device"),
], ids=["io_error", "failed_commit"])
def test_write_failure_of_the_database_stops_the_run(two_chunks: Path, tmp_path: Path, error) -> None:
    con = connect(tmp_path / "f.duckdb")
    failing = _FailingConnection(con, fails_at=2, error=error)
    sources = discover_av2([two_chunks])
    config = run.IngestConfig(workers=2, batch_size=readers.READ_CHUNK)
    with pytest.raises(run.IngestStopped) as stopped:
        av2_ingest.ingest_av2(failing, sources, config)
    message = str(stopped.value)
    assert stopped.value.exit_code == 2 and "\n" not in message
    assert "No space left on device" in message and "invalidated" not in message and "rollback" not in message
    assert f"{readers.READ_CHUNK} scenarios committed by this run are kept" in message
    con.close()
    assert scenario_and_error_counts(tmp_path / "f.duckdb") == (readers.READ_CHUNK, 0)
    assert_consistent(tmp_path / "f.duckdb")
