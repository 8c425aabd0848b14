"""WOMD MotionChallengeSubmission protos in and out (`fmae export|import submission --task womd`), on the
project's own WOMD files (fmae_eval/synth/womd.py) and hand-made submissions."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from fmae_eval.cli import app
from fmae_eval.database.db import connect
from fmae_eval.exports.womd_submission import SAMPLED, submission_class
from fmae_eval.sources.womd.schema import scenario_class
from fmae_eval.synth.womd import synthetic_womd, write_womd_file
from fmae_eval.tasks import WOMD
from tests.helpers import query_rows

runner = CliRunner()


@pytest.fixture(scope="module")
def ingested(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Five synthetic WOMD scenarios ingested, with a constant-velocity run `cv`."""
    folder = tmp_path_factory.mktemp("womdsub")
    path = write_womd_file(folder / "validation.tfrecord-00000-of-00001", synthetic_womd(5, seed=3))
    db = folder / "womd.duckdb"
    for args in (["ingest", "womd", str(path)], ["predict", "--model", "cv", "--task", WOMD, "--run", "cv"]):
        result = runner.invoke(app, [*args, "--db", str(db)])
        assert result.exit_code == 0, result.output
    return db


@pytest.fixture
def db(ingested: Path, tmp_path: Path) -> Path:
    """A copy of the ingested database of its own."""
    return Path(shutil.copy(ingested, tmp_path / "womd.duckdb"))


def _export(db: Path, run: str, out: Path) -> None:
    result = runner.invoke(app, ["export", "submission", "--task", WOMD, "--db", str(db), "--run", run, "--out", str(out)])
    assert result.exit_code == 0, result.output


def _import(db: Path, file: Path, run: str):
    return runner.invoke(app, ["import", "submission", str(file), "--task", WOMD, "--db", str(db), "--run", run])


def _parsed(path: Path):
    submission = submission_class()()
    submission.ParseFromString(path.read_bytes())
    return submission


def _tracks(db: Path) -> dict[str, list[tuple[str, float, float]]]:
    tracks: dict[str, list[tuple[str, float, float]]] = {}
    for sid, tid, cx, cy in query_rows(db, "select scenario_id, track_id, current_x, current_y from womd_ground_truth "
                                           "order by all"):
        tracks.setdefault(sid, []).append((tid, cx, cy))
    return tracks


def test_export_then_import_gives_the_same_2hz_points(db: Path, tmp_path: Path) -> None:
    out = tmp_path / "cv.binproto"
    _export(db, "cv", out)
    submission = _parsed(out)
    assert submission.submission_type == 1  # MOTION_PREDICTION
    stored = {(s, t): (np.array(x), np.array(y)) for s, t, x, y in query_rows(
        db, "select scenario_id, track_id, x, y from womd_predictions where run = 'cv'")}
    assert len(submission.scenario_predictions) == len({s for s, _ in stored})
    written = 0
    for scenario in submission.scenario_predictions:
        for p in scenario.single_predictions.predictions:
            x, y = stored[scenario.scenario_id, str(p.object_id)]
            (t,) = p.trajectories
            assert len(t.trajectory.center_x) == 16 and t.confidence == 1.0
            np.testing.assert_array_equal(np.array(t.trajectory.center_x), x[SAMPLED].astype(np.float32))
            np.testing.assert_array_equal(np.array(t.trajectory.center_y), y[SAMPLED].astype(np.float32))
            written += 1
    assert written == len(stored)

    result = _import(db, out, "back")
    assert result.exit_code == 0, result.output
    again = tmp_path / "back.binproto"
    _export(db, "back", again)
    assert again.read_bytes() == out.read_bytes()  # the same 2 Hz points, confidences and order
    # between the samples: linear from the current position (step 10) to step 15, then sample to sample
    tracks = {(s, t): (cx, cy) for s, rows in _tracks(db).items() for t, cx, cy in rows}
    for (s, t, x) in query_rows(db, "select scenario_id, track_id, x from womd_predictions where run = 'back'"):
        x = np.array(x)
        samples = x[SAMPLED]
        np.testing.assert_allclose(x[:5], tracks[s, t][0] + (samples[0] - tracks[s, t][0]) * np.arange(1, 6) / 5)
        np.testing.assert_allclose(x[5:10], samples[0] + (samples[1] - samples[0]) * np.arange(1, 6) / 5)
    # scored on the sampled horizons (steps 40, 60, 90), the float32 rounding aside, as the cv run
    # (the cv forecasts are straight lines at constant speed, so the interpolation gives their ADE back too)
    cv, back = (query_rows(db, f"select minADE_8s, minFDE_3s, minFDE_8s, MR_8s from womd_track_metrics "
                               f"where run = '{r}' order by scenario_id, track_id") for r in ("cv", "back"))
    assert len(cv) == len(back) > 0
    np.testing.assert_allclose(np.array(back, dtype=float), np.array(cv, dtype=float), atol=1e-3)


def _submission(db: Path, modes: int = 3):
    """A valid submission for every track to predict of the database: straight lines, confidences 2, 1, 1..."""
    submission = submission_class()(submission_type=1)
    for sid, rows in _tracks(db).items():
        predictions = submission.scenario_predictions.add(scenario_id=sid).single_predictions
        for tid, cx, cy in rows:
            p = predictions.predictions.add(object_id=int(tid))
            for k in range(modes):
                t = p.trajectories.add(confidence=2.0 if k == 0 else 1.0)
                t.trajectory.center_x.extend(cx + np.arange(1, 17) * (k + 1))
                t.trajectory.center_y.extend(cy + np.zeros(16))
    return submission


def test_confidences_are_normalised_per_track(db: Path, tmp_path: Path) -> None:
    path = tmp_path / "mine.binproto"
    path.write_bytes(_submission(db).SerializeToString())
    result = _import(db, path, "mine")
    assert result.exit_code == 0, result.output
    probabilities = query_rows(db, "select distinct mode, probability from womd_predictions where run = 'mine' "
                                   "order by mode")
    assert [m for m, _ in probabilities] == [0, 1, 2]
    np.testing.assert_allclose([p for _, p in probabilities], [0.5, 0.25, 0.25])


def test_bad_scenarios_are_left_out_one_by_one(db: Path, tmp_path: Path) -> None:
    submission = _submission(db)
    ok, unknown_object, nan, short, twice = submission.scenario_predictions[:5]
    unknown_object.single_predictions.predictions[0].object_id = 999999
    nan.single_predictions.predictions[0].trajectories[1].trajectory.center_y[3] = float("nan")
    del short.single_predictions.predictions[0].trajectories[0].trajectory.center_x[-1]
    submission.scenario_predictions.add(scenario_id="nowhere").single_predictions.predictions.add(object_id=1)
    for t in twice.single_predictions.predictions[0].trajectories:
        t.confidence = 0.0  # a bad first entry, then the scenario again: one problem for it
    submission.scenario_predictions.add().CopyFrom(twice)
    path = tmp_path / "bad.binproto"
    path.write_bytes(submission.SerializeToString())
    result = _import(db, path, "bad")
    assert result.exit_code == 1 and "5 scenarios rejected" in result.output and "Traceback" not in result.output
    recorded = dict(query_rows(db, "select scenario_id, error from ingest_errors where stage = 'import_submission'"))
    assert set(recorded) == {unknown_object.scenario_id, nan.scenario_id, short.scenario_id, twice.scenario_id,
                             "nowhere"}
    assert "object_id 999999 is not a track to predict" in recorded[unknown_object.scenario_id]
    assert "non-finite" in recorded[nan.scenario_id]
    assert "predicted twice" in recorded[twice.scenario_id]
    assert query_rows(db, "select count(*) from ingest_errors where scenario_id = ?", [twice.scenario_id]) == [(1,)]
    assert "15 center_x and 16 center_y; expected 16" in recorded[short.scenario_id]
    assert "unknown scenario id" in recorded["nowhere"]
    assert query_rows(db, "select distinct scenario_id from womd_predictions where run = 'bad'") == [(ok.scenario_id,)]


def test_a_file_that_does_not_parse_is_one_line_and_keeps_the_run(db: Path, tmp_path: Path) -> None:
    good = tmp_path / "good.binproto"
    good.write_bytes(_submission(db).SerializeToString())
    assert _import(db, good, "mine").exit_code == 0
    before = query_rows(db, "select * from womd_predictions where run = 'mine' order by all")
    broken = tmp_path / "broken.binproto"
    broken.write_bytes(b"\x0a\xff\xff\xff\xff\x0f" + b"\x00" * 8)  # a length beyond the file
    result = _import(db, broken, "mine")
    assert result.exit_code == 1 and "Traceback" not in result.output
    assert "not a WOMD MotionChallengeSubmission proto" in result.output, result.output
    assert query_rows(db, "select scenario_id, source_uri, error from ingest_errors where stage = 'import_submission'")[0][:2] \
        == (None, str(broken.resolve()))
    assert query_rows(db, "select * from womd_predictions where run = 'mine' order by all") == before


def test_an_sdc_track_cannot_be_exported_and_says_why(db: Path, tmp_path: Path) -> None:
    # a run with a forecast of the SDC's track (stored as AV) of a scenario ingested before migration 051
    # kept the SDC's WOMD id (scenarios.ego_source_id NULL)
    (sid,) = query_rows(db, "select scenario_id from womd_ground_truth order by all limit 1")[0]
    with connect(db) as con:
        con.execute("update scenarios set ego_source_id = null where scenario_id = ?", [sid])
        con.execute("insert into womd_predictions select run, scenario_id, 'AV', mode, probability, x, y, null, null "
                    "from womd_predictions where run = 'cv' and scenario_id = ? limit 1", [sid])
    result = runner.invoke(app, ["export", "submission", "--task", WOMD, "--db", str(db), "--run", "cv", "--out",
                                 str(tmp_path / "x.binproto")])
    assert result.exit_code == 2 and "track AV of scenario" in result.output and "Traceback" not in result.output
    assert "fmae ingest womd --replace" in result.output
    assert len(result.output.strip().splitlines()) == 1, result.output
    assert not (tmp_path / "x.binproto").exists()


def _with_sdc_to_predict(data: bytes) -> tuple[bytes, int]:
    """A serialized Scenario with its SDC added to tracks_to_predict (after the focal track), and the SDC's id."""
    proto = scenario_class()()
    proto.ParseFromString(data)
    predicted = [t.track_index for t in proto.tracks_to_predict]
    if proto.sdc_track_index not in predicted:
        proto.tracks_to_predict.add(track_index=proto.sdc_track_index)
    return proto.SerializeToString(), proto.tracks[proto.sdc_track_index].id


def test_an_sdc_track_to_predict_round_trips_with_its_womd_id(tmp_path: Path) -> None:
    scenarios = [_with_sdc_to_predict(data) for data in synthetic_womd(2, seed=6)]
    path = write_womd_file(tmp_path / "validation.tfrecord-00000-of-00001", [data for data, _ in scenarios])
    db = tmp_path / "sdc.duckdb"
    for args in (["ingest", "womd", str(path)], ["predict", "--model", "cv", "--task", WOMD, "--run", "cv"]):
        result = runner.invoke(app, [*args, "--db", str(db)])
        assert result.exit_code == 0, result.output
    sdc_ids = {sid: str(sdc) for sid, sdc in query_rows(db, "select scenario_id, ego_source_id from scenarios")}
    assert sorted(sdc_ids.values()) == sorted(str(sdc) for _, sdc in scenarios)
    assert query_rows(db, "select count(distinct scenario_id) from womd_predictions "
                          "where run = 'cv' and track_id = 'AV'") == [(2,)]

    out = tmp_path / "cv.binproto"
    _export(db, "cv", out)
    exported = {(p.scenario_id, o.object_id) for p in _parsed(out).scenario_predictions
                for o in p.single_predictions.predictions}
    assert {(sid, int(sdc)) for sid, sdc in sdc_ids.items()} <= exported  # the SDC under its WOMD id

    result = _import(db, out, "back")
    assert result.exit_code == 0, result.output
    back = query_rows(db, "select scenario_id, probability, x[80], y[80] from womd_predictions "
                          "where run = 'back' and track_id = 'AV' order by all")
    sent = query_rows(db, "select scenario_id, probability, x[80], y[80] from womd_predictions "
                          "where run = 'cv' and track_id = 'AV' order by all")
    assert len(back) == 2 and [r[0] for r in back] == [r[0] for r in sent]
    for (_, p, x, y), (_, p0, x0, y0) in zip(back, sent):
        assert p == pytest.approx(p0) and x == pytest.approx(x0, abs=1e-3) and y == pytest.approx(y0, abs=1e-3)
    again = tmp_path / "again.binproto"
    _export(db, "back", again)
    assert again.read_bytes() == out.read_bytes()
