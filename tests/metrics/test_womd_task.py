"""The WOMD task (docs/womd-task.md): its ground truth, its constant-velocity baseline and its metrics
(minADE / minFDE / MR at 3, 5, 8 s with WOMD's speed-scaled thresholds, mAP and soft mAP) against a
NumPy reference written from WOMD's published definitions (waymo-open-dataset
src/waymo_open_dataset/metrics/motion_metrics.cc and motion_metrics_utils.cc), independent of the SQL,
and the toy cases of the mAP definition worked out by hand."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from typer.testing import CliRunner

from fmae_eval.cli import app
from fmae_eval.database.db import Database
from fmae_eval.metrics import compute_metrics
from fmae_eval.predict.store import RunInfo, store_run
from fmae_eval.sources.womd.schema import scenario_class
from fmae_eval.synth.womd import synthetic_womd, write_womd_file
from fmae_eval.tasks import WOMD
from tests.consistency import assert_consistent
from tests.helpers import query_rows
from tests.metrics.map_reference import classify, match, object_samples, reference_ap, reference_map

# WOMD's challenge configuration, restated here from the published GetChallengeConfig (not imported)
HORIZON_STEPS = (30, 50, 80)
LATERAL_M = (1.0, 1.8, 3.0)
LONGITUDINAL_M = (2.0, 3.6, 6.0)
K = 6


# --- the SQL core on hand-made samples -----------------------------------------------------------

def sql_ap(tmp_path: Path, rows: list[tuple[str, str, int, float, bool]]) -> dict[str, tuple[float, float]]:
    """average_precision over rows (bucket, object, mode, probability, matched) of one group."""
    with Database(tmp_path / "ap.duckdb").writer() as con:
        table = pa.table({"bucket": [r[0] for r in rows], "object": [r[1] for r in rows],
                          "mode": [r[2] for r in rows], "probability": [r[3] for r in rows],
                          "matched": [r[4] for r in rows]})
        con.register("hand", table)
        got = con.sql("with samples as (select 'g' as grp, * from hand) "
                      "select bucket, ap, soft_ap from average_precision('samples')").fetchall()
    return {bucket: (ap, soft) for bucket, ap, soft in got}


def test_a_true_positive_at_top_confidence_gives_ap_1(tmp_path: Path) -> None:
    got = sql_ap(tmp_path, [("straight", "a", 0, 0.9, True), ("straight", "a", 1, 0.1, False)])
    assert got["straight"] == pytest.approx((1.0, 1.0), abs=1e-12)


def test_a_true_positive_behind_a_confident_false_positive(tmp_path: Path) -> None:
    # objects a and b: a's only mode (0.9) misses, b's (0.5) matches. Sorted: FP 0.9 (precision 0,
    # recall 0), TP 0.5 (precision 1/2, recall 1/2): the area is 1/2 * 1/2 = 0.25
    got = sql_ap(tmp_path, [("straight", "a", 0, 0.9, False), ("straight", "b", 0, 0.5, True)])
    assert got["straight"] == pytest.approx((0.25, 0.25), abs=1e-12)
    # one object, FP 0.9 then TP 0.1: precision 1/2 at recall 1, so 0.5
    got = sql_ap(tmp_path, [("left_turn", "a", 0, 0.9, False), ("left_turn", "a", 1, 0.1, True)])
    assert got["left_turn"] == pytest.approx((0.5, 0.5), abs=1e-12)


def test_a_duplicate_match_is_a_false_positive_for_map_and_ignored_for_soft_map(tmp_path: Path) -> None:
    # a matches with 0.6 and again with 0.4, b with 0.3. mAP: TP 0.6 (precision 1), FP 0.4 (1/2),
    # TP 0.3 (2/3): interpolated precisions at the TPs 1 and 2/3, AP (1 + 2/3) / 2 = 5/6.
    # soft mAP: the duplicate left out, TP 0.6 (1), TP 0.3 (1): AP 1.
    rows = [("straight", "a", 0, 0.6, True), ("straight", "a", 1, 0.4, True), ("straight", "b", 0, 0.3, True)]
    got = sql_ap(tmp_path, rows)
    assert got["straight"] == pytest.approx((5 / 6, 1.0), abs=1e-12)
    objects = {"a": ([0.6, 0.4], [True, True]), "b": ([0.3], [True])}
    for soft, expected in ((False, 5 / 6), (True, 1.0)):  # the reference agrees with the hand values
        samples = [s for p, m in objects.values() for s in object_samples(p, m, soft)]
        assert reference_ap(samples, 2) == pytest.approx(expected, abs=1e-12)


def test_unmeasured_modes_and_objects_are_left_out(tmp_path: Path) -> None:
    # b's ground truth is unseen at the horizon (matched NULL): b is not an object of the bucket
    got = sql_ap(tmp_path, [("straight", "a", 0, 0.9, True), ("straight", "b", 0, 0.95, None)])
    assert got["straight"] == pytest.approx((1.0, 1.0), abs=1e-12)


# --- the task end to end against the reference ---------------------------------------------------

def _with_unseen_steps(data: bytes, n: int) -> bytes:
    """A scenario whose tracks to predict were not seen at some future steps (WOMD's valid = false):
    the first at steps 60..80 (inside the 5 and 8 s averages), the second at step 40 (the 3 s horizon)
    and, in every other scenario, the third at step 90 (the 8 s horizon)."""
    proto = scenario_class().FromString(data)
    unseen = [range(60, 81), [40], [90] if n % 2 else []]
    for required, steps in zip(proto.tracks_to_predict, unseen):
        for step in steps:
            proto.tracks[required.track_index].states[step].valid = False
    return proto.SerializeToString()


@pytest.fixture(scope="module")
def womd_db(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Eight synthetic WOMD scenarios ingested with `fmae ingest womd`."""
    folder = tmp_path_factory.mktemp("womd")
    path = write_womd_file(folder / "validation.tfrecord-00000-of-00001",
                           [_with_unseen_steps(data, n) for n, data in enumerate(synthetic_womd(8, seed=11))])
    db = folder / "womd.duckdb"
    result = CliRunner().invoke(app, ["ingest", "womd", str(path), "--db", str(db)])
    assert result.exit_code == 0, result.output
    return db


def test_ground_truth_is_every_track_to_predict_with_80_steps(womd_db: Path) -> None:
    states = query_rows(womd_db, "select scenario_id, track_id, timestep, position_x, position_y, heading, "
                        "sqrt(velocity_x ^ 2 + velocity_y ^ 2) from object_states where object_category in (2, 3)")
    by_track: dict[tuple[str, str], dict[int, dict]] = {}
    for sid, tid, t, x, y, h, v in states:
        by_track.setdefault((sid, tid), {})[t] = {"x": x, "y": y, "h": h, "v": v}
    rows = query_rows(womd_db, "select scenario_id, track_id, trajectory_type, x, y from womd_ground_truth")
    assert len(rows) == sum(1 for steps in by_track.values() if 10 in steps) > 0
    unseen = [(i, tid) for sid, tid, _, x, _ in rows for i in range(80) if x[i] is None]
    assert {i for i, _ in unseen} >= {29, 79} and len(unseen) > 8  # the 3 and 8 s horizons among them
    for sid, tid, kind, x, y in rows:
        steps = by_track[(sid, tid)]
        assert len(x) == 80 and all((x[i] is None) == (11 + i not in steps) for i in range(80))
        assert all(x[i] == steps[11 + i]["x"] and y[i] == steps[11 + i]["y"] for i in range(80) if 11 + i in steps)
        last = max(t for t in steps if t > 10)
        assert kind == classify(steps[10], steps[last])
    assert query_rows(womd_db, "select count(*) from ground_truth") == [(0,)]  # no AV2-layout rows


def _random_run(db: Path, seed: int) -> list[dict]:
    """A 6-mode run around the ground truth (some modes close, some far), stored through the one run
    store; returns the reference's objects."""
    rng = np.random.default_rng(seed)
    truth = query_rows(db, "select scenario_id, track_id, object_type, trajectory_type, x, y, heading, "
                       "sqrt(current_velocity_x ^ 2 + current_velocity_y ^ 2) from womd_ground_truth order by 1, 2")
    rows: dict[str, list] = {c: [] for c in ("scenario_id", "track_id", "mode", "probability", "x", "y")}
    objects = []
    for sid, tid, object_type, kind, x, y, heading, speed in truth:
        gt = np.stack([np.array(x, dtype=float), np.array(y, dtype=float)], axis=1)  # None (unseen) -> NaN
        spread = rng.choice([0.2, 1.0, 3.0, 8.0], size=K)[:, None, None] * np.linspace(0.1, 1.0, 80)[None, :, None]
        seen = ~np.isnan(gt[:, 0])
        steps = np.arange(80)
        base = np.stack([np.interp(steps, steps[seen], gt[seen, c]) for c in range(2)], axis=1)  # over unseen steps
        predicted = base[None] + rng.normal(size=(K, 80, 2)) * spread
        probabilities = rng.dirichlet(np.ones(K))
        probabilities[rng.integers(K)] = probabilities.max()  # a tie of confidences now and then
        probabilities = probabilities / probabilities.sum()
        for m in range(K):
            rows["scenario_id"].append(sid)
            rows["track_id"].append(tid)
            rows["mode"].append(m)
            rows["probability"].append(float(probabilities[m]))
            rows["x"].append(predicted[m, :, 0].tolist())
            rows["y"].append(predicted[m, :, 1].tolist())
        objects.append({"scenario_id": sid, "type": object_type, "bucket": kind, "gt": gt,
                        "heading": np.array(heading, dtype=float),
                        "speed": speed, "predicted": predicted, "probabilities": [float(p) for p in probabilities]})
    table = pa.table({"scenario_id": pa.array(rows["scenario_id"], pa.string()),
                      "track_id": pa.array(rows["track_id"], pa.string()), "mode": pa.array(rows["mode"], pa.int8()),
                      "probability": pa.array(rows["probability"], pa.float64()),
                      "x": pa.array(rows["x"], pa.list_(pa.float64())), "y": pa.array(rows["y"], pa.list_(pa.float64()))})
    with Database(db).writer() as con:
        store_run(con, RunInfo(run=f"random{seed}", kind="submission", task=WOMD), table)
    return objects


def _reference_row(objects: list[dict]) -> dict[str, float]:
    """The reference's metrics of a set of objects."""
    out: dict[str, float] = {"tracks": len(objects)}
    for step, lateral, longitudinal, h in zip(HORIZON_STEPS, LATERAL_M, LONGITUDINAL_M, ("3s", "5s", "8s")):
        errors = [np.linalg.norm(o["predicted"][:, :step] - o["gt"][None, :step], axis=2) for o in objects]
        seen = [e[:, ~np.isnan(e[0])] for e in errors]  # the steps up to the horizon the ground truth has
        out[f"minADE_{h}"] = float(np.mean([e.mean(axis=1).min() for e in seen if e.shape[1]]))
        out[f"minFDE_{h}"] = float(np.mean([e[:, -1].min() for e in errors if not np.isnan(e[0, -1])]))
        matches = [[match(o, m, step, lateral, longitudinal) for m in range(K)] for o in objects]
        out[f"MR_{h}"] = float(np.mean([not any(m) for m in matches if m[0] is not None]))
        out[f"mAP_{h}"] = reference_map(objects, step, lateral, longitudinal, soft=False)
        out[f"soft_mAP_{h}"] = reference_map(objects, step, lateral, longitudinal, soft=True)
    return out


@pytest.mark.parametrize("seed", [1, 2])
def test_metrics_agree_with_the_reference_overall_and_by_object_type(womd_db: Path, seed: int) -> None:
    objects = _random_run(womd_db, seed)
    with Database(womd_db).reader() as con:
        overall = compute_metrics(con, [f"random{seed}"], "overall", task=WOMD).to_pylist()
        by_type = compute_metrics(con, [f"random{seed}"], "object_type", task=WOMD).to_pylist()
    expected = _reference_row(objects)
    assert len(overall) == 1 and overall[0]["count"] == len({o["scenario_id"] for o in objects})
    for name, value in expected.items():
        assert overall[0][name] == pytest.approx(value, abs=1e-9), name
    assert {r["object_type"] for r in by_type} == {o["type"] for o in objects}
    for row in by_type:
        mine = [o for o in objects if o["type"] == row["object_type"]]
        for name, value in _reference_row(mine).items():
            assert row[name] == pytest.approx(value, abs=1e-9), (row["object_type"], name)
    # a perfect match of every track: mAP would be 1 only with one TP per object at top confidence
    assert 0.0 <= overall[0]["soft_mAP_8s"] and overall[0]["mAP_8s"] <= overall[0]["soft_mAP_8s"] + 1e-12


def test_ingest_predict_metrics_by_object_type_end_to_end(womd_db: Path) -> None:
    runner = CliRunner()
    result = runner.invoke(app, ["predict", "--model", "cv", "--task", WOMD, "--db", str(womd_db), "--run", "cv"])
    assert result.exit_code == 0, result.output
    cv = query_rows(womd_db, "select count(*), count(distinct scenario_id), min(len(x)), max(mode) "
                    "from womd_predictions where run = 'cv'")
    tracks = query_rows(womd_db, "select count(*) from womd_ground_truth")[0][0]
    assert cv == [(tracks, 8, 80, 0)]
    result = runner.invoke(app, ["metrics", "--task", WOMD, "--db", str(womd_db), "--run", "cv", "--by",
                                 "object_type", "--format", "csv"])
    assert result.exit_code == 0, result.output
    lines = [line.replace("\"", "") for line in result.stdout.splitlines() if line.strip()]
    assert lines[0].startswith("run,object_type,count,tracks,minADE_3s")
    types = {line.split(",")[1] for line in lines[1:]}
    assert types == {r[0] for r in query_rows(womd_db, "select distinct object_type from womd_ground_truth")}


def test_a_re_ingest_rewrites_the_ground_truth_and_keeps_the_errors_current(tmp_path: Path) -> None:
    path = write_womd_file(tmp_path / "validation.tfrecord", synthetic_womd(2, seed=4))
    db = tmp_path / "again.duckdb"
    runner = CliRunner()
    assert runner.invoke(app, ["ingest", "womd", str(path), "--db", str(db)]).exit_code == 0
    assert runner.invoke(app, ["predict", "--model", "cv", "--task", WOMD, "--db", str(db), "--run", "cv"]).exit_code == 0
    before = query_rows(db, "select * from womd_ground_truth order by scenario_id, track_id")
    errors = query_rows(db, "select scenario_id, track_id, ade_m, fde_m from womd_predictions order by 1, 2")
    result = runner.invoke(app, ["ingest", "womd", str(path), "--db", str(db), "--replace"])
    assert result.exit_code == 0, result.output
    assert query_rows(db, "select * from womd_ground_truth order by scenario_id, track_id") == before
    assert query_rows(db, "select scenario_id, track_id, ade_m, fde_m from womd_predictions order by 1, 2") == errors
    assert all(e[3] is not None for e in errors)
    assert_consistent(db)  # fmae check's invariants, the WOMD tables' among them


def test_a_checkpoint_for_the_womd_task_is_one_clear_line(womd_db: Path, tmp_path: Path) -> None:
    checkpoint = tmp_path / "model.ckpt"
    checkpoint.write_bytes(b"not used")
    result = CliRunner().invoke(app, ["predict", "--checkpoint", str(checkpoint), "--task", WOMD, "--db",
                                      str(womd_db), "--run", "m"])
    # the task has its model now (tests/models/test_womd_model.py): a file that is no checkpoint is refused
    assert result.exit_code != 0
    assert "model.ckpt" in result.output and "Traceback" not in result.output
    assert len([line for line in result.output.splitlines() if line.strip()]) == 1


def test_a_womd_run_in_a_scene_figure_is_one_clear_line(womd_db: Path, tmp_path: Path) -> None:
    runner = CliRunner()
    result = runner.invoke(app, ["predict", "--model", "cv", "--task", WOMD, "--db", str(womd_db), "--run", "cv-scene"])
    assert result.exit_code == 0, result.output
    scenario = query_rows(womd_db, "select min(scenario_id) from scenarios")[0][0]
    for args in (["viz", "scenario", "--scenario", scenario, "--run", "cv-scene"],
                 ["viz", "worst", "--run", "cv-scene"]):
        result = runner.invoke(app, [*args, "--db", str(womd_db), "--out", str(tmp_path / "figure.png")])
        assert result.exit_code == 2, result.output
        assert "the womd task's forecasts (80 future steps) cannot be drawn" in result.output
        assert "Traceback" not in result.output and result.exception is None or isinstance(result.exception, SystemExit)
        assert not (tmp_path / "figure.png").exists()


def test_a_family_of_the_av2_tasks_is_refused_for_womd_in_one_line(womd_db: Path) -> None:
    runner = CliRunner()
    assert runner.invoke(app, ["predict", "--model", "cv", "--task", WOMD, "--db", str(womd_db),
                               "--run", "cv-family"]).exit_code == 0
    result = runner.invoke(app, ["metrics", "--task", WOMD, "--db", str(womd_db), "--run", "cv-family",
                                 "--metrics", "calibration"])
    assert result.exit_code == 2, result.output
    assert "the calibration family is of the single-agent and multi-agent tasks, not womd" in result.output
    assert "Traceback" not in result.output and not isinstance(result.exception, KeyError)
