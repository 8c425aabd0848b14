"""ingest_errors: many rows recorded in one insert; paths that are not UTF-8 recorded, not fatal."""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from fmae_eval.cli import app
from fmae_eval.database.db import connect
from fmae_eval.failures import IngestFailure, record_failures

runner = CliRunner()


@pytest.mark.slow  # timed (under 2 s)
def test_twenty_thousand_failures_in_one_insert(tmp_path: Path) -> None:
    """One row per statement cost ~1 ms a row (20,000 rejected scenarios: 18 s)."""
    con = connect(tmp_path / "e.duckdb")
    failures = [IngestFailure(f"/data/scenario_{i}.parquet", f"id-{i}", "validate", f"reason {i}") for i in range(20_000)]
    failures[7] = IngestFailure("/data/no-id.parquet", None, "discover", "no id")
    start = time.perf_counter()
    record_failures(con, failures)
    assert time.perf_counter() - start < 2.0
    assert con.execute("select count(*), count(distinct \"at\") from ingest_errors").fetchall() == [(20_000, 1)]
    assert con.execute("select source_uri, scenario_id, stage, error from ingest_errors where error = 'reason 12345'"
                       ).fetchall() == [("/data/scenario_12345.parquet", "id-12345", "validate", "reason 12345")]
    assert con.execute("select scenario_id from ingest_errors where stage = 'discover'").fetchall() == [(None,)]
    record_failures(con, [])
    con.close()


def _rename_bytes(path: Path, new_name: bytes) -> Path:
    target = os.path.join(os.fsencode(path.parent), new_name)
    os.rename(os.fsencode(path), target)
    return Path(os.fsdecode(target))


def test_paths_that_are_not_utf8(synth_dataset: Path, tmp_path: Path) -> None:
    data = tmp_path / "data"
    shutil.copytree(synth_dataset / "train", data)
    dirs = sorted(data.iterdir())
    bad_folder = _rename_bytes(dirs[0], b"caf\xe9")  # Latin-1, as an old archive tool would write it
    parquet = next(dirs[1].glob("scenario_*.parquet"))
    _rename_bytes(parquet, b"scenario_\xff\xfe.parquet")
    db = tmp_path / "u.duckdb"
    result = runner.invoke(app, ["ingest", "av2", str(data), "--db", str(db)])
    assert result.exit_code == 1, result.output
    assert "Traceback" not in result.output and "4 ingested" in result.output and "2 failed" in result.output
    con = connect(db, read_only=True)
    errors = con.execute("select source_uri, stage, error from ingest_errors order by source_uri").fetchall()
    assert [e[1] for e in errors] == ["discover", "discover"]
    assert {Path(e[0]).parent.name for e in errors} == {r"caf\xe9", dirs[1].name}
    assert all("is not valid UTF-8" in e[2] and "rename it" in e[2] for e in errors)
    assert con.execute("select count(*) from scenarios").fetchall() == [(4,)]
    assert bad_folder.exists()
