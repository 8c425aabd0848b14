"""`fmae export|import submission --task multi-agent`: the AV2 multi-agent challenge file, checked with
av2's own ChallengeSubmission; the round trip gives back the run; bad scenarios are rejected one by one."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from av2.datasets.motion_forecasting.eval.submission import ChallengeSubmission
from typer.testing import CliRunner

from fmae_eval.cli import app
from fmae_eval.database.db import Database
from fmae_eval.metrics import compute_metrics
from fmae_eval.tasks import MULTI_AGENT
from tests.helpers import ingest_into
from tests.multiagent.helpers import (
    aggregate,
    noisy_worlds,
    reference,
    scored_scenes,
    write_joint_run,
)

runner = CliRunner()
COLUMNS = ["scenario_id", "track_id", "probability", "predicted_trajectory_x", "predicted_trajectory_y"]


@pytest.fixture(scope="module")
def sub_db(tmp_path_factory, synthetic_datasets) -> Path:
    """6 synthetic scenarios with a 6-world run 'noisy'."""
    db = ingest_into(tmp_path_factory.mktemp("masub") / "sub.duckdb", synthetic_datasets(flat=(6, 41)))
    with Database(db).writer() as con:
        scenes = scored_scenes(con)
        write_joint_run(con, "noisy", scenes, noisy_worlds(scenes, seed=3))
    return db


@pytest.fixture
def db(sub_db: Path, tmp_path: Path) -> Path:
    copy = tmp_path / "copy.duckdb"
    shutil.copy(sub_db, copy)
    return copy


def _rows(db: Path, run: str) -> list[tuple]:
    with Database(db).reader() as con:
        return con.execute("select scenario_id, track_id, mode, probability, x, y from joint_predictions "
                           "where run = ? order by scenario_id, track_id, mode", [run]).fetchall()


def _invoke(*args: str):
    return runner.invoke(app, list(args))


def test_export_then_import_gives_back_the_run(db: Path, tmp_path: Path) -> None:
    out = tmp_path / "ma.parquet"
    result = _invoke("export", "submission", "--db", str(db), "--run", "noisy", "--out", str(out), "--task",
                     "multi-agent")
    assert result.exit_code == 0, result.output
    assert "wrote 6 scenarios" in result.stdout
    # av2 reads it as a valid multi-agent submission: one probability vector per scenario, every scored track
    back = ChallengeSubmission.from_parquet(out)
    with Database(db).reader() as con:
        scenes = scored_scenes(con)
    assert set(back.predictions) == set(scenes)
    for scenario_id, (probabilities, tracks) in back.predictions.items():
        assert sorted(tracks) == scenes[scenario_id].track_ids
        assert probabilities.shape == (6,) and all(t.shape == (6, 60, 2) for t in tracks.values())
    result = _invoke("import", "submission", str(out), "--db", str(db), "--run", "back", "--task", "multi-agent")
    assert result.exit_code == 0, result.output
    assert _rows(db, "back") == _rows(db, "noisy")
    with Database(db).reader() as con:
        assert con.execute("select task, kind, num_modes from runs where run = 'back'").fetchall() == [
            (MULTI_AGENT, "submission", 6)]
        a, b = (compute_metrics(con, [r], "city", task=MULTI_AGENT).drop_columns(["run"]).to_pylist()
                for r in ("noisy", "back"))
    assert len(a) == len(b) > 0
    for x, y in zip(a, b):  # sums in another order at most: equal to the last bits
        assert x == {k: pytest.approx(v, rel=1e-12) if isinstance(v, float) else v for k, v in y.items()}


def test_a_file_written_by_av2_scores_as_av2_computes(db: Path, tmp_path: Path) -> None:
    with Database(db).reader() as con:
        scenes = scored_scenes(con)
    worlds = noisy_worlds(scenes, seed=9, modes=4)
    predictions = {s: (p, dict(zip(scenes[s].track_ids, f))) for s, (f, p) in worlds.items()}
    path = tmp_path / "av2.parquet"
    ChallengeSubmission(predictions).to_parquet(path)
    result = _invoke("import", "submission", str(path), "--db", str(db), "--run", "av2", "--task", "multi-agent")
    assert result.exit_code == 0, result.output
    expected = aggregate([reference(f, scenes[s].future, p) for s, (f, p) in worlds.items()])
    with Database(db).reader() as con:
        (row,) = compute_metrics(con, ["av2"], task=MULTI_AGENT).to_pylist()
    for name, value in expected.items():
        assert row[name] == pytest.approx(value, abs=1e-6), name


def test_bad_scenarios_are_rejected_one_by_one(db: Path, tmp_path: Path) -> None:
    with Database(db).reader() as con:
        scenes = scored_scenes(con)
    ids = sorted(scenes)
    rows = []

    def add(scenario_id: str, tracks: list[str], probabilities: list[float], length: int = 60,
            per_track: dict[str, list[float]] | None = None) -> None:
        for track in tracks:
            for p in (per_track or {}).get(track, probabilities):
                rows.append((scenario_id, track, p, np.zeros(length), np.zeros(length)))

    tracks = {s: scenes[s].track_ids for s in ids}
    add(ids[0], tracks[ids[0]], [0.6, 0.4])  # fine
    add(ids[1], tracks[ids[1]][1:], [1.0])  # a scored track missing
    add(ids[2], tracks[ids[2]] + ["stranger"], [1.0])  # a track that is not scored
    add(ids[3], tracks[ids[3]], [0.5, 0.5], per_track={tracks[ids[3]][0]: [1.0]})  # worlds differ in number
    add(ids[4], tracks[ids[4]], [0.5, 0.5], per_track={tracks[ids[4]][0]: [0.7, 0.3]})  # probabilities differ
    add(ids[5], tracks[ids[5]], [0.5, 0.4])  # sums to 0.9
    add("nowhere", ["x"], [1.0])  # unknown scenario
    path = tmp_path / "bad.parquet"
    pd.DataFrame(rows, columns=COLUMNS).to_parquet(path)
    result = _invoke("import", "submission", str(path), "--db", str(db), "--run", "bad", "--task", "multi-agent")
    assert result.exit_code == 1, result.output
    assert "6 scenarios rejected" in result.output
    with Database(db).reader() as con:
        recorded = dict(con.execute("select scenario_id, error from ingest_errors where stage = 'import_submission'"
                                    ).fetchall())
        kept = con.execute("select scenario_id, count(distinct track_id), max(mode) + 1 from joint_predictions "
                           "where run = 'bad' group by all").fetchall()
    assert set(recorded) == {*ids[1:], "nowhere"}
    assert "no forecast for scored track(s)" in recorded[ids[1]]
    assert "stranger are not scored tracks" in recorded[ids[2]]
    assert "1 to 2 forecasts" in recorded[ids[3]]
    assert "different probabilities" in recorded[ids[4]]
    assert "sum to 0.9" in recorded[ids[5]] and "unknown scenario" in recorded["nowhere"]
    assert kept == [(ids[0], len(tracks[ids[0]]), 2)]
    result = _invoke("metrics", "--db", str(db), "--run", "bad", "--task", "multi-agent")
    assert result.exit_code == 0, result.output


def test_wrong_shapes_and_too_many_worlds(db: Path, tmp_path: Path) -> None:
    with Database(db).reader() as con:
        scenes = scored_scenes(con)
    ids = sorted(scenes)
    rows = [(ids[0], t, 1 / 7, np.zeros(60), np.zeros(60)) for t in scenes[ids[0]].track_ids for _ in range(7)]
    rows += [(ids[1], t, 1.0, np.zeros(59), np.zeros(59)) for t in scenes[ids[1]].track_ids]
    path = tmp_path / "shapes.parquet"
    pd.DataFrame(rows, columns=COLUMNS).to_parquet(path)
    result = _invoke("import", "submission", str(path), "--db", str(db), "--run", "shapes", "--task", "multi-agent")
    assert result.exit_code == 1 and "nothing to write" in result.output, result.output
    with Database(db).reader() as con:
        recorded = dict(con.execute("select scenario_id, error from ingest_errors").fetchall())
        assert con.execute("select count(*) from runs where run = 'shapes'").fetchall() == [(0,)]
    assert "at most 6" in recorded[ids[0]] and "59..59 steps" in recorded[ids[1]]


def test_the_task_must_match_the_run(db: Path, tmp_path: Path) -> None:
    assert _invoke("predict", "--db", str(db), "--run", "cv", "--model", "cv").exit_code == 0
    out = tmp_path / "x.parquet"
    result = _invoke("export", "submission", "--db", str(db), "--run", "noisy", "--out", str(out))
    assert result.exit_code == 2 and "run noisy is a multi-agent run" in result.output
    assert "--task multi-agent" in result.output and not out.exists()
    result = _invoke("export", "submission", "--db", str(db), "--run", "cv", "--out", str(out), "--task",
                     "multi-agent")
    assert result.exit_code == 2 and "run cv is a single-agent run" in result.output and not out.exists()
