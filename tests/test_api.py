"""The Python API (`import fmae_eval as fmae`): each function against what the CLI gives."""

from __future__ import annotations

import io
from pathlib import Path

import polars as pl
import pytest
from typer.testing import CliRunner

import fmae_eval as fmae
from fmae_eval import api
from fmae_eval.cli import app
from fmae_eval.database.db import Database
from fmae_eval.errors import FmaeError

runner = CliRunner()


@pytest.fixture(scope="module")
def db(synth_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("api") / "f.duckdb"
    seen: list[int] = []
    ws = fmae.open(path, create=True)
    summary = ws.ingest([synth_dataset], workers=1, on_progress=seen.append)
    assert (summary.ingested, summary.failed) == (8, 0) and sum(seen) == 8 and summary.seconds > 0
    assert ws.predict("cv", cv=True).scenarios == 8
    assert api.predict(path, "cv_val", cv=True, split="val").scenarios == 2
    return path


def test_ingest_again_skips_what_is_present(db: Path, synth_dataset: Path) -> None:
    summary = api.ingest([synth_dataset], db, workers=1)
    assert (summary.ingested, summary.skipped_present) == (0, 8)


def test_metrics_equal_the_command_line(db: Path) -> None:
    ws = fmae.open(db)
    frame = ws.metrics(["cv", "cv_val"], by="city")
    assert isinstance(frame, pl.DataFrame)
    assert frame.columns[:3] == ["run", "city", "count"]
    cli = runner.invoke(app, ["metrics", "--db", str(db), "--run", "cv", "--run", "cv_val", "--split", "city",
                              "--format", "csv"])
    assert cli.exit_code == 0
    expected = pl.read_csv(io.StringIO(cli.stdout))
    assert frame.columns == expected.columns and frame.height == expected.height
    for name in expected.columns:
        if expected[name].dtype.is_numeric():  # NULL where the other does (the baseline's differences)
            got, want = frame[name].to_list(), expected[name].to_list()
            assert [g is None for g in got] == [w is None for w in want], name
            assert [g for g in got if g is not None] == pytest.approx([w for w in want if w is not None],
                                                                      rel=1e-12), name
        else:
            assert frame[name].to_list() == expected[name].to_list(), name
    overall = ws.metrics("cv")
    assert overall.height == 1 and overall["count"][0] == 8
    groups = ws.metrics("cv", by="city_group", city_groups={"all": ["austin", "dearborn", "miami", "palo-alto",
                                                                         "pittsburgh", "washington-dc"]})
    assert groups["city_group"].to_list() == ["all"] and groups["count"][0] == 8


def test_scenario_metrics_predictions_scenarios_and_sql(db: Path) -> None:
    ws = fmae.open(db)
    per_scenario = ws.scenario_metrics("cv")
    assert per_scenario.height == 8
    assert {"minADE6", "minFDE6", "MR6", "brier_minFDE6", "city", "trajectory_type"} <= set(per_scenario.columns)
    assert per_scenario["minFDE6"].mean() == pytest.approx(ws.metrics("cv")["minFDE6"][0])
    scenario_id = per_scenario["scenario_id"][0]
    modes = ws.predictions("cv", scenario_id)
    assert modes.height == 1 and modes["probability"][0] == 1.0 and len(modes["x"][0]) == 60
    assert modes["fde_m"][0] == pytest.approx(per_scenario["minFDE6"][0])
    assert ws.scenarios(split="val").height == 2
    assert ws.scenarios(where="num_tracks > 0").height == 8
    assert ws.runs()["run"].to_list() == ["cv", "cv_val"]
    counted = ws.sql("select count(*) as n from scenarios where split = $split", split="train")
    assert counted["n"].to_list() == [6]


def test_reads_hold_no_lock_between_calls(db: Path) -> None:
    ws = fmae.open(db)
    ws.metrics("cv")
    Database(db).connect(read_only=False).close()  # a writer can open the file right away


def test_errors_are_one_line_fmae_errors(db: Path, tmp_path: Path) -> None:
    with pytest.raises(FmaeError, match="no such database"):
        fmae.open(tmp_path / "absent.duckdb")
    ws = fmae.open(db)
    with pytest.raises(FmaeError, match="no run named nope"):
        ws.metrics("nope")
    with pytest.raises(FmaeError, match="by='town'"):
        ws.metrics("cv", by="town")
    with pytest.raises(FmaeError, match="no forecast for scenario"):
        ws.predictions("cv", "not-a-scenario")
    with pytest.raises(FmaeError, match="not both"):
        fmae.open(db).predict("x", cv=True, checkpoint=tmp_path / "m.ckpt")


def test_importing_the_package_does_not_import_the_api() -> None:
    import subprocess
    import sys

    code = "import sys, fmae_eval.cli; print('polars' in sys.modules, 'fmae_eval.api' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["False", "False"]


def test_the_api_imports_polars_only_for_a_workspace_read(tmp_path: Path) -> None:
    """Every command that runs through the API imports it; polars (a few tenths of a second) comes only
    with the first read that returns a DataFrame."""
    import subprocess
    import sys

    from fmae_eval.database.db import connect

    connect(tmp_path / "w.duckdb").close()  # a database with fmae's schema
    code = ("import sys, fmae_eval.api as fmae; before = 'polars' in sys.modules; "
            f"ws = fmae.open({str(tmp_path / 'w.duckdb')!r}); frame = ws.sql('select 1 as one'); "
            "print(before, 'polars' in sys.modules, type(frame).__module__.split('.')[0])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["False", "True", "polars"]
