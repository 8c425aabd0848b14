"""`fmae features build` and `fmae features status` through typer's CliRunner."""

from __future__ import annotations

import shutil
from pathlib import Path

from typer.testing import CliRunner

from fmae_eval.cli import app
from fmae_eval.database.db import connect

runner = CliRunner()


def test_help_names_the_options() -> None:
    result = runner.invoke(app, ["features", "build", "--help"])
    assert result.exit_code == 0
    for option in ("--db", "--split", "--rebuild", "--batch-size", "feature_errors"):
        assert option in result.output


def test_build_then_status(synth_db: Path, tmp_path: Path) -> None:
    db = tmp_path / "cli.duckdb"
    shutil.copy(synth_db, db)
    result = runner.invoke(app, ["features", "build", "--db", str(db), "--split", "val"])
    assert result.exit_code == 0, result.output
    assert "2 built" in result.output
    result = runner.invoke(app, ["features", "status", "--db", str(db)])
    assert result.exit_code == 0, result.output
    assert "2 current" in result.output and "6 missing" in result.output and "fmae features build" in result.output
    result = runner.invoke(app, ["features", "build", "--db", str(db)])
    assert result.exit_code == 0 and "6 built" in result.output and "2 already current" in result.output


def test_failures_exit_1_and_are_listed(synth_db: Path, tmp_path: Path) -> None:
    db = tmp_path / "cli.duckdb"
    shutil.copy(synth_db, db)
    con = connect(db)
    try:
        con.execute("delete from object_states o using scenarios s where o.scenario_id = s.scenario_id "
                    "and s.split = 'val' and o.track_id = s.focal_track_id and o.timestep = 49")
    finally:
        con.close()
    result = runner.invoke(app, ["features", "build", "--db", str(db)])
    assert result.exit_code == 1, result.output
    assert "6 built" in result.output and "2 failed" in result.output
    assert "has no state at the current step" in result.output and "feature_errors" in result.output


def test_bad_input_exits_2(synth_db: Path, tmp_path: Path) -> None:
    result = runner.invoke(app, ["features", "build", "--db", str(tmp_path / "absent.duckdb")])
    assert result.exit_code == 2 and "no such database" in result.output
    assert not (tmp_path / "absent.duckdb").exists()
    db = tmp_path / "cli.duckdb"
    shutil.copy(synth_db, db)
    result = runner.invoke(app, ["features", "build", "--db", str(db), "--split", "nope"])
    assert result.exit_code == 2 and "splits present: train, val" in result.output
