"""`fmae predict --model cv` on ingested synthetic scenarios."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from typer.testing import CliRunner

from fmae_eval.cli import app
from fmae_eval.database.db import connect

runner = CliRunner()


def test_constant_velocity_run(synth_dataset: Path, tmp_path: Path) -> None:
    db = tmp_path / "cv.duckdb"
    assert runner.invoke(app, ["ingest", "av2", str(synth_dataset), "--db", str(db)]).exit_code == 0
    result = runner.invoke(app, ["predict", "--db", str(db), "--run", "cv", "--model", "cv", "--split", "val"])
    assert result.exit_code == 0, result.output
    con = connect(db, read_only=True)
    assert con.execute("select kind, num_scenarios, num_modes from runs").fetchall() == [("cv", 2, 1)]
    rows = con.execute(
        "select p.x, p.y, p.probability, o.position_x, o.position_y, o.velocity_x, o.velocity_y "
        "from predictions p join scenarios s using (scenario_id) "
        "join object_states o on o.scenario_id = s.scenario_id and o.track_id = s.focal_track_id and o.timestep = 49"
    ).fetchall()
    assert len(rows) == 2
    steps = np.arange(1, 61) * 0.1
    for x, y, probability, px, py, vx, vy in rows:
        np.testing.assert_allclose(x, px + vx * steps, atol=1e-9)
        np.testing.assert_allclose(y, py + vy * steps, atol=1e-9)
        assert probability == 1.0
    scored = runner.invoke(app, ["metrics", "--db", str(db), "--run", "cv", "--split", "city", "--format", "csv"])
    assert scored.exit_code == 0 and scored.stdout.startswith('"run","city","count"')
    # one mode: minFDE6 is minFDE1, and the command says so (on stderr, beside the results)
    assert "note: run cv has 1 mode: its K=6 metrics are over 1 mode" in scored.stderr
    assert "note" not in scored.stdout


def test_predict_needs_a_model_and_a_selection(synth_dataset: Path, tmp_path: Path) -> None:
    db = tmp_path / "cv.duckdb"
    assert runner.invoke(app, ["ingest", "av2", str(synth_dataset / "val"), "--db", str(db)]).exit_code == 0
    no_model = runner.invoke(app, ["predict", "--db", str(db), "--run", "x"])
    assert no_model.exit_code == 2 and "--checkpoint" in no_model.output
    empty = runner.invoke(app, ["predict", "--db", str(db), "--run", "x", "--model", "cv", "--cities", "atlantis"])
    assert empty.exit_code == 2 and "no scenarios match" in empty.output
    bad_where = runner.invoke(app, ["predict", "--db", str(db), "--run", "x", "--model", "cv",
                                    "--where", "exists (select 1 from object_states)"])
    assert bad_where.exit_code == 2 and "subqueries are not allowed" in bad_where.output
