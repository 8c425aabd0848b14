"""Text that looks like rich markup ("[/bold]") in names, folders and values is data: printed as it is."""

from __future__ import annotations

import shutil
from pathlib import Path

from typer.testing import CliRunner

from fmae_eval.cli import app

runner = CliRunner()

HOSTILE = "[/bold][red]x[/red]"


def test_markup_in_run_names_splits_and_paths_is_printed_verbatim(synth_dataset: Path, tmp_path: Path) -> None:
    data = tmp_path / HOSTILE
    shutil.copytree(synth_dataset / "val", data)
    db = tmp_path / f"{HOSTILE}.duckdb"
    steps = [
        ["ingest", "av2", str(data), "--db", str(db), "--split", HOSTILE, "--workers", "1"],
        ["predict", "--db", str(db), "--run", HOSTILE, "--model", "cv", "--split", HOSTILE],
        ["metrics", "--db", str(db), "--run", HOSTILE, "--by", "city"],
        ["export", "submission", "--db", str(db), "--run", HOSTILE, "--out", str(tmp_path / f"{HOSTILE}.parquet")],
        ["import", "submission", str(tmp_path / f"{HOSTILE}.parquet"), "--db", str(db), "--run", f"{HOSTILE}2"],
        ["features", "build", "--db", str(db)],
        ["sql", "select split, count(*) from scenarios group by split", "--db", str(db)],
        ["check", "--db", str(db)],
    ]
    for args in steps:
        result = runner.invoke(app, args)
        assert result.exit_code == 0, (args, result.output, result.exception)
    predicted = runner.invoke(app, steps[1])
    assert f"run {HOSTILE}: 2 scenarios forecast" in predicted.stdout
    listed = runner.invoke(app, steps[6])
    assert HOSTILE in listed.stdout


def test_markup_in_an_error_message_is_printed_verbatim(tmp_path: Path) -> None:
    result = runner.invoke(app, ["metrics", "--db", str(tmp_path / f"{HOSTILE}.duckdb"), "--run", "x"])
    assert result.exit_code == 2 and f"{HOSTILE}.duckdb: no such database" in result.output


def test_markup_in_compared_runs_and_slice_values_is_printed_verbatim(synth_dataset: Path, tmp_path: Path) -> None:
    """Issue 22 #14: the comparison table of `fmae metrics` shows run names and slice values (a city
    `[/u]`) as they are, where rich raised MarkupError."""
    db = tmp_path / "f.duckdb"
    assert runner.invoke(app, ["ingest", "av2", str(synth_dataset / "val"), "--db", str(db), "--workers", "1"]).exit_code == 0
    assert runner.invoke(app, ["sql", "update scenarios set city = '[/u]'", "--db", str(db), "--write"]).exit_code == 0
    runs = ["[/u]", HOSTILE]
    for run in runs:
        assert runner.invoke(app, ["predict", "--db", str(db), "--run", run, "--model", "cv"]).exit_code == 0
    for by in ("city", "overall"):
        result = runner.invoke(app, ["metrics", "--db", str(db), "--run", runs[0], "--run", runs[1], "--by", by])
        assert result.exit_code == 0, (by, result.output, result.exception)
        assert HOSTILE in result.stdout and "[/u]" in result.stdout
