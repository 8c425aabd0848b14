"""Odd option values of `fmae ingest av2` are one-line errors that create no database."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from fmae_eval.cli import app

runner = CliRunner()


@pytest.mark.parametrize("value", ["1KB", "1B", "0KB", "99999TB", "abc", "-5MB", ""])
def test_memory_limit_out_of_range_or_malformed(value: str, synth_dataset: Path, tmp_path: Path) -> None:
    db = tmp_path / "f.duckdb"
    result = runner.invoke(app, ["ingest", "av2", str(synth_dataset), "--db", str(db), "--memory-limit", value])
    assert result.exit_code == 2, result.output
    assert result.output.startswith("error: --memory-limit") and len(result.output.strip().splitlines()) == 1
    assert result.exception is None or isinstance(result.exception, SystemExit)
    assert not db.exists()


@pytest.mark.parametrize("value", ["16MB", "1GiB"])
def test_memory_limit_in_range(value: str, synth_dataset: Path, tmp_path: Path) -> None:
    result = runner.invoke(app, ["ingest", "av2", str(synth_dataset / "val"), "--db", str(tmp_path / "f.duckdb"),
                                 "--memory-limit", value, "--workers", "1"])
    assert result.exit_code == 0, result.output
