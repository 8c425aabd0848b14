"""Helpers every test package shares (fixtures stay in the conftest modules)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from fmae_eval.database.db import connect

REPO_ROOT = Path(__file__).resolve().parents[1]
REAL_SCENARIO_ID = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"  # the real scenario in the shared data


def ingest_into(db: Path, *paths: Path, split: str | None = None, features: bool = False) -> Path:
    """Ingests AV2 `paths` into `db` in this process (one reader), building the features too if asked."""
    from fmae_eval.database.db import Database
    from fmae_eval.features.cache import build_features
    from fmae_eval.ingest.loop import IngestConfig
    from fmae_eval.sources.av2.discover import discover_av2
    from fmae_eval.sources.av2.ingest import ingest_av2

    with Database(db).writer() as con:
        summary = ingest_av2(con, discover_av2(list(paths), split), IngestConfig(workers=1))
        assert summary.failed == 0, summary.failures
        if features:
            built = build_features(con)
            assert built.failed == 0, built.failures
    return db


def start_fmae(*args: str) -> subprocess.Popen:
    """`fmae ARGS...` as a subprocess of this checkout, its output piped (text)."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO_ROOT), os.environ.get("PYTHONPATH", "")]))
    return subprocess.Popen([sys.executable, "-m", "fmae_eval", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, cwd=REPO_ROOT)


def run_fmae(*args: str, timeout_s: float = 120.0) -> subprocess.CompletedProcess:
    """`fmae ARGS...` run to its end in a subprocess; a run past `timeout_s` (a hang, say on a FIFO) is
    killed and fails the test instead of blocking the suite."""
    import pytest

    process = start_fmae(*args)
    try:
        stdout, stderr = process.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        process.kill()
        process.communicate()
        pytest.fail(f"fmae {' '.join(args)} still ran after {timeout_s} s (hung); killed")
    return subprocess.CompletedProcess(process.args, process.returncode, stdout, stderr)


def message_lines(stderr: str) -> list[str]:
    """stderr without the progress bar's lines."""
    return [line for line in stderr.splitlines() if line.strip() and "scenarios/s" not in line]


def scenario_and_error_counts(db: Path) -> tuple[int, int]:
    """(scenarios, ingest_errors) rows in `db`."""
    from fmae_eval.database.db import Database

    with Database(db).reader() as con:
        return (con.execute("select count(*) from scenarios").fetchall()[0][0],
                con.execute("select count(*) from ingest_errors").fetchall()[0][0])


def approx_rows(rows: list, rel: float = 1e-12) -> list:
    """`rows` (tuples or dicts) with each float cell as pytest.approx(cell, rel=rel): for rows of SQL
    aggregates (sums and averages over floats), which DuckDB adds in whatever order its threads finish,
    so the last bits vary from one query to the next."""
    import pytest

    def cell(value):
        return pytest.approx(value, rel=rel) if isinstance(value, float) else value

    return [{k: cell(v) for k, v in row.items()} if isinstance(row, dict) else tuple(map(cell, row)) for row in rows]


def query_rows(db: Path, sql: str, params=()) -> list[tuple]:
    """The rows of `sql` on the database file `db`, opened read-only for this one query."""
    con = connect(db, read_only=True)
    try:
        return con.execute(sql, list(params)).fetchall()
    finally:
        con.close()


class StopLostInQuery:
    """A DuckDB connection on which a SIGTERM lands during the first query that `when(sql)` picks and its
    handler's exception is lost there, as DuckDB loses it when the signal arrives while a query imports a
    module (seen in a real `--engine ray` ingest); `lost` says it happened."""

    def __init__(self, con, when) -> None:
        self._con, self._when, self.lost = con, when, False

    def _maybe_lose_a_stop(self, sql: str) -> None:
        import contextlib
        import signal

        from fmae_eval.stopping import Stopped

        if not self.lost and self._when(sql):
            with contextlib.suppress(Stopped):
                os.kill(os.getpid(), signal.SIGTERM)
                for _ in range(1000):  # the handler runs at the interpreter's next check
                    pass
                return  # not raised: the handler in place only noted it (a deferred section)
            self.lost = True

    def execute(self, sql: str, *args, **kwargs):
        self._maybe_lose_a_stop(sql)
        return self._con.execute(sql, *args, **kwargs)

    def sql(self, sql: str, *args, **kwargs):
        self._maybe_lose_a_stop(sql)
        return self._con.sql(sql, *args, **kwargs)

    def __getattr__(self, name: str):
        return getattr(self._con, name)
