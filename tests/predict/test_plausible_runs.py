"""Nothing implausible is stored in a run, whoever writes it (the one run store: predict's staged
parts, imports, ensembles): a probability outside [0, 1], modes whose probabilities do not sum to 1,
a position beyond |x|, |y| < 1e7 m. Each such scenario is left out and recorded; the rest land."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from fmae_eval.cli import app
from fmae_eval.database.db import Database
from fmae_eval.errors import FmaeError
from fmae_eval.metrics import compute_metrics
from fmae_eval.predict import store
from tests.consistency import assert_consistent

runner = CliRunner()


@pytest.fixture
def truth(synth_dataset: Path, tmp_path: Path) -> tuple[Path, list[str], list[str], np.ndarray]:
    db = tmp_path / "r.duckdb"
    assert runner.invoke(app, ["ingest", "av2", str(synth_dataset), "--db", str(db), "--workers", "1"]).exit_code == 0
    with Database(db).reader() as con:
        rows = con.sql("select scenario_id, track_id, x, y from focal_ground_truth order by scenario_id").fetchnumpy()
    gt = np.stack([np.stack(rows["x"]), np.stack(rows["y"])], -1)
    return db, list(rows["scenario_id"]), list(rows["track_id"]), gt


def _forecasts(gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    xy = np.repeat(gt[:, None], 2, axis=1) + np.array([0.0, 1.5])[None, :, None, None]
    return xy, np.full((len(gt), 2), 0.5)


def test_the_store_refuses_implausible_scenarios(truth) -> None:
    db, ids, tracks, gt = truth
    xy, probabilities = _forecasts(gt)
    probabilities[0] = [2.0, -1.0]  # what `fmae import ros2-predictions` stored from confidences 1.0 and -0.5
    probabilities[1] = [0.5, 0.4]  # sums to 0.9
    xy[2, 1, 30, 0] = 1e300  # finite but far beyond any city
    xy[3, 0, :, 1] = -2e7
    with Database(db).writer() as con:
        written = store.store_run(con, store.RunInfo("sub", "submission", checkpoint_path="/in.parquet"),
                                  store.predictions_table(ids, tracks, xy, probabilities))
        reasons = {f.scenario_id: f.error for f in written.rejected}
        assert set(reasons) == set(ids[:4]) and written.scenarios == len(ids) - 4
        assert "probability 2.0 is outside [0, 1]" in reasons[ids[0]]
        assert "sum to 0.9, not 1" in reasons[ids[1]]
        assert "beyond the plausible bound |x|, |y| < 1e7 m" in reasons[ids[2]] and "|x|, |y| < 1e7 m" in reasons[ids[3]]
        stored = {r[0] for r in con.execute("select distinct scenario_id from predictions where run = 'sub'").fetchall()}
        assert stored == set(ids[4:])
        errors = con.execute("select scenario_id, stage from ingest_errors order by scenario_id").fetchall()
        assert errors == [(i, "import_submission") for i in sorted(ids[:4])]
        overall = compute_metrics(con, ["sub"]).to_pylist()[0]
        assert all(np.isfinite(v) for k, v in overall.items() if k not in ("run", "count"))
    assert_consistent(db)


def test_staged_parts_are_checked_across_parts(truth, tmp_path: Path) -> None:
    """predict writes through store_staged: a scenario's modes in two parts are summed together."""
    db, ids, tracks, gt = truth
    xy, probabilities = _forecasts(gt)
    probabilities[0] = [0.7, 0.7]  # each part alone looks fine; together they sum to 1.4
    probabilities[1] = [1.5, -0.5]
    rows = store.predictions_table(ids, tracks, xy, probabilities)
    parts = tmp_path / "parts"
    parts.mkdir()
    first = rows.filter(np.asarray(rows.column("mode").to_numpy() == 0))
    second = rows.filter(np.asarray(rows.column("mode").to_numpy() == 1))
    pq.write_table(first, parts / "a.parquet")
    pq.write_table(second, parts / "b.parquet")
    with Database(db).writer() as con:
        written = store.store_staged(con, store.RunInfo("staged", "checkpoint", checkpoint_path="/m.pt"),
                                     sorted(parts.glob("*.parquet")))
        reasons = {f.scenario_id: f.error for f in written.rejected}
        assert set(reasons) == {ids[0], ids[1]} and written.scenarios == len(ids) - 2
        assert "sum to 1.4, not 1" in reasons[ids[0]] and "outside [0, 1]" in reasons[ids[1]]
    assert_consistent(db)


@pytest.mark.parametrize("spoil", ["not parquet", "no probability", "mode out of range"])
def test_a_staged_part_that_is_not_one_is_named_and_nothing_is_written(truth, tmp_path: Path, spoil: str) -> None:
    """A folder of parts made elsewhere (`fmae import parts`): a file that is not Parquet, lacks a column, or holds
    a value its column's type cannot: one FmaeError naming that part, and the database as it was."""
    db, ids, tracks, gt = truth
    xy, probabilities = _forecasts(gt)
    rows = store.predictions_table(ids, tracks, xy, probabilities)
    parts = tmp_path / "parts"
    parts.mkdir()
    pq.write_table(rows, parts / "part-0-0.parquet")
    bad = parts / "part-0-1.parquet"
    if spoil == "not parquet":
        bad.write_text("scenario_id,mode\n")
    elif spoil == "no probability":
        pq.write_table(rows.drop_columns(["probability"]), bad)
    else:
        pq.write_table(rows.set_column(rows.schema.get_field_index("mode"), "mode",
                                       pa.array(np.full(rows.num_rows, 300), pa.int64())), bad)
    with Database(db).writer() as con:
        with pytest.raises(FmaeError) as caught:
            store.store_staged(con, store.RunInfo("staged", "checkpoint", checkpoint_path="/m.pt"),
                               sorted(parts.glob("*.parquet")))
    message = str(caught.value)
    assert len(message.splitlines()) == 1 and str(bad) in message and "run the predict again" in message, message
    with Database(db).reader() as con:
        assert con.sql("select count(*) from runs where run = 'staged'").fetchall() == [(0,)]
        assert con.sql("select count(*) from predictions where run = 'staged'").fetchall() == [(0,)]
    assert_consistent(db)


def test_staged_parts_of_different_types_are_stored_at_the_widest(truth, tmp_path: Path) -> None:
    """Parts made elsewhere need not share types: a first part of float32 probabilities does not narrow a second
    part's float64 ones (0.3 stays the double 0.3)."""
    db, ids, tracks, gt = truth
    xy, probabilities = _forecasts(gt)
    probabilities[1:] = [0.3, 0.7]
    rows = store.predictions_table(ids, tracks, xy, probabilities)
    parts = tmp_path / "parts"
    parts.mkdir()
    first = rows.filter(pa.array(np.asarray(rows.column("scenario_id").to_pylist()) == ids[0]))
    rest = rows.filter(pa.array(np.asarray(rows.column("scenario_id").to_pylist()) != ids[0]))
    narrow = first.schema.set(first.schema.get_field_index("probability"), pa.field("probability", pa.float32()))
    pq.write_table(first.cast(narrow), parts / "part-0-0.parquet")
    pq.write_table(rest, parts / "part-0-1.parquet")
    with Database(db).writer() as con:
        written = store.store_staged(con, store.RunInfo("wide", "checkpoint", checkpoint_path="/m.pt"),
                                     sorted(parts.glob("*.parquet")))
    assert written.scenarios == len(ids) and not written.rejected
    with Database(db).reader() as con:
        stored = con.sql("select scenario_id, mode, probability from predictions where run = 'wide'").fetchall()
    assert {(s, m): p for s, m, p in stored if s == ids[1]} == {(ids[1], 0): 0.3, (ids[1], 1): 0.7}
    assert_consistent(db)


def test_an_ensemble_of_plausible_runs_is_stored(truth) -> None:
    """The store's sum rule holds for what the ensemble writes (its probabilities are renormalised)."""
    db, ids, tracks, gt = truth
    rng = np.random.default_rng(0)
    with Database(db).writer() as con:
        for r in range(2):
            xy = np.repeat(gt[:, None], 6, axis=1) + rng.normal(size=(len(ids), 6, 60, 2))
            store.write_run(con, store.RunInfo(f"m{r}", "submission"),
                            store.predictions_table(ids, tracks, xy, rng.dirichlet(np.ones(6), size=len(ids))))
    result = runner.invoke(app, ["ensemble", "--db", str(db), "--run", "m0", "--run", "m1", "--out-run", "both"])
    assert result.exit_code == 0, result.output
    assert_consistent(db)


def test_an_imported_submission_with_huge_positions_is_refused_per_scenario(truth, tmp_path: Path) -> None:
    """`fmae import submission` checks shapes and finiteness; 1e300 m (finite) is the store's to refuse."""
    import pyarrow as pa

    db, ids, tracks, gt = truth
    xy = gt[:2].copy()
    xy[1] += 1e300
    file = tmp_path / "sub.parquet"
    pq.write_table(pa.table({
        "scenario_id": ids[:2], "track_id": tracks[:2], "probability": [1.0, 1.0],
        "predicted_trajectory_x": [list(t[:, 0]) for t in xy], "predicted_trajectory_y": [list(t[:, 1]) for t in xy],
    }), file)
    result = runner.invoke(app, ["import", "submission", str(file), "--db", str(db), "--run", "sub"])
    assert result.exit_code == 1, result.output  # left out by the store, listed like the import's own rejections
    assert f"{ids[1]}: forecast positions beyond the plausible bound" in result.output
    with Database(db).reader() as con:
        assert con.execute("select distinct scenario_id from predictions").fetchall() == [(ids[0],)]
        assert con.execute("select scenario_id, stage from ingest_errors").fetchall() == [(ids[1], "import_submission")]
        overall = compute_metrics(con, ["sub"]).to_pylist()[0]
        assert overall["count"] == 1 and np.isfinite(overall["minFDE6"])
    assert_consistent(db)
