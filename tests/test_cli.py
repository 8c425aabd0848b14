"""The command line as a whole: its command order, shared options, and what goes to stdout and stderr."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from fmae_eval.cli import app

runner = CliRunner()


@pytest.fixture(scope="module")
def db(synth_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("cli") / "fmae.duckdb"
    assert runner.invoke(app, ["ingest", "av2", str(synth_dataset), "--db", str(path)]).exit_code == 0
    assert runner.invoke(app, ["predict", "--db", str(path), "--run", "cv", "--model", "cv"]).exit_code == 0
    return path


def test_size_choices_are_the_trainers_sizes() -> None:
    from fmae_eval.commands.options import ModelSize
    from trainers.sizes import SIZES

    assert tuple(size.value for size in ModelSize) == SIZES


def test_sql_needs_db() -> None:
    result = runner.invoke(app, ["sql", "select 1"])
    assert result.exit_code == 2
    assert "--db" in result.stderr and "Missing option" in result.stderr


def test_metrics_by_is_split(db: Path) -> None:
    by = runner.invoke(app, ["metrics", "--db", str(db), "--run", "cv", "--by", "city", "--format", "csv"])
    split = runner.invoke(app, ["metrics", "--db", str(db), "--run", "cv", "--split", "city", "--format", "csv"])
    assert by.exit_code == 0 and split.exit_code == 0, by.output + split.output
    assert by.stdout == split.stdout and by.stdout.startswith('"run","city","count"')
    assert "--by" in runner.invoke(app, ["metrics", "--help"]).stdout


def test_help_lists_the_commands_in_pipeline_order() -> None:
    result = runner.invoke(app, ["--help"])
    assert result.exit_code == 0
    panel = result.stdout[result.stdout.index("Commands"):]
    listed = [line.strip("│ ").split()[0] for line in panel.splitlines()[1:] if line.startswith("│ ") and
              not line.startswith("│  ")]
    assert listed == ["ingest", "features", "train", "predict", "metrics", "sql", "import", "export", "synth",
                      "experiment"]
