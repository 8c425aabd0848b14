"""The command line as a whole: its command order, shared options, and what goes to stdout and stderr."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from fmae_eval import __version__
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
    from fmae_eval.models.sizes import SIZES

    assert tuple(size.value for size in ModelSize) == SIZES


def test_sql_needs_db() -> None:
    result = runner.invoke(app, ["sql", "select 1"])
    assert result.exit_code == 2
    assert "--db" in result.stderr and "Missing option" in result.stderr


def test_metrics_by_is_split(db: Path) -> None:
    by = runner.invoke(app, ["metrics", "--db", str(db), "--run", "cv", "--by", "city", "--format", "csv"])
    split = runner.invoke(app, ["metrics", "--db", str(db), "--run", "cv", "--split", "city", "--format", "csv"])
    assert by.exit_code == 0 and split.exit_code == 0, by.output + split.output
    assert by.stdout.startswith('"run","city","count"')
    by_rows, split_rows = (list(csv.reader(io.StringIO(r.stdout))) for r in (by, split))
    assert by_rows[0] == split_rows[0] and len(by_rows) == len(split_rows)
    for a, b in zip(by_rows[1:], split_rows[1:]):  # averages computed twice: equal to the last bits
        assert a[:3] == b[:3] and [float(v) for v in a[3:]] == pytest.approx([float(v) for v in b[3:]], rel=1e-12)
    assert "--by" in runner.invoke(app, ["metrics", "--help"]).stdout


def test_help_lists_the_commands_in_pipeline_order() -> None:
    result = runner.invoke(app, ["--help"])
    assert result.exit_code == 0
    panel = result.stdout[result.stdout.index("Commands"):]
    listed = [line.strip("│ ").split()[0] for line in panel.splitlines()[1:] if line.startswith("│ ") and
              not line.startswith("│  ")]
    assert listed == ["ingest", "merge", "features", "train", "predict", "ensemble", "runs", "metrics", "viz", "report", "sql", "import",
                      "export", "synth", "experiment", "check"]


# results on stdout, progress bars and notes on stderr

def test_version_is_on_stdout() -> None:
    result = runner.invoke(app, ["--version"])
    assert result.exit_code == 0
    assert result.stdout == f"fmae {__version__}\n" and result.stderr == ""


def test_ingest_reports_on_stdout_and_shows_progress_on_stderr(synth_dataset: Path, tmp_path: Path) -> None:
    result = runner.invoke(app, ["ingest", "av2", str(synth_dataset), "--db", str(tmp_path / "i.duckdb")])
    assert result.exit_code == 0, result.output
    assert result.stdout.startswith("8 ingested") and "ingest av2" not in result.stdout
    assert "ingest av2" in result.stderr and "scenarios/s" in result.stderr


def test_features_build_reports_on_stdout_and_shows_progress_on_stderr(db: Path) -> None:
    result = runner.invoke(app, ["features", "build", "--db", str(db)])
    assert result.exit_code == 0, result.output
    assert result.stdout.strip() == "8 built"
    assert "features" in result.stderr and "scenarios/s" in result.stderr


def test_predict_reports_on_stdout_and_shows_progress_on_stderr(db: Path, tmp_path: Path) -> None:
    from fmae_eval.models import ForecastModel, save_checkpoint
    from fmae_eval.models.sizes import forecast_config

    model = ForecastModel(forecast_config("tiny"))
    checkpoint = save_checkpoint(tmp_path / "tiny.ckpt", model, "forecast", model.config, None)
    result = runner.invoke(app, ["predict", "--db", str(db), "--run", "tiny", "--checkpoint", str(checkpoint)])
    assert result.exit_code == 0, result.output
    assert result.stdout.startswith("run tiny: 8 scenarios forecast")
    assert "predict tiny" not in result.stdout and "scenarios/s" not in result.stdout
    assert "predict tiny" in result.stderr and "scenarios/s" in result.stderr


def test_metrics_csv_is_only_the_data(db: Path) -> None:
    result = runner.invoke(app, ["metrics", "--db", str(db), "--run", "cv", "--by", "city", "--format", "csv"])
    assert result.exit_code == 0, result.output
    table = list(csv.reader(io.StringIO(result.stdout)))
    assert table[0][:3] == ["run", "city", "count"] and len(table) > 1
    assert all(len(row) == len(table[0]) for row in table)


def test_metrics_notes_go_to_stderr(db: Path, tmp_path: Path) -> None:
    from fmae_eval.database.db import connect

    copy = tmp_path / "no_truth.duckdb"
    copy.write_bytes(db.read_bytes())
    con = connect(copy)
    try:
        con.execute("delete from ground_truth where focal and scenario_id in "
                    "(select scenario_id from scenarios where split = 'val')")
    finally:
        con.close()
    assert runner.invoke(app, ["predict", "--db", str(copy), "--run", "cv", "--model", "cv"]).exit_code == 0
    result = runner.invoke(app, ["metrics", "--db", str(copy), "--run", "cv", "--format", "json"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)[0]["count"] == 6
    assert "2 of 8 scenarios have no ground truth" in result.stderr


def test_sql_json_is_only_the_data(db: Path) -> None:
    result = runner.invoke(app, ["sql", "select split, count(*) as n from scenarios group by split order by split",
                                 "--db", str(db), "--format", "json"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout) == [{"split": "train", "n": 6}, {"split": "val", "n": 2}]
    assert result.stderr == ""


def test_the_command_line_starts_without_torch() -> None:
    """torch takes seconds to import: only the commands that run a model import it."""
    import subprocess
    import sys

    code = "import sys, fmae_eval.cli; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "False"
