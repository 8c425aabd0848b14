"""The per-mode scores the metric families read (migration 047, fmae_eval/database/mode_scores.py): the most
likely mode's overlap with the other agents (predictions.overlaps_agents), each mode's mAP matches
(map_matched) and the best joint world's collisions (joint_predictions.collides), written by the run store, rescored when a re-ingest
replaces a scenario, filled in for an older file's rows by the migration, and checked by `fmae check`."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from fmae_eval.check import check_database
from fmae_eval.database.db import connect
from fmae_eval.database.transaction import registered
from fmae_eval.metrics import compute_metrics
from fmae_eval.predict.store import RunInfo, predictions_table, write_run
from fmae_eval.scoring import rescore_predictions
from fmae_eval.tasks import MULTI_AGENT, TASKS
from fmae_eval.vocabulary import MetricChoice
from tests.metrics.helpers import add_scenario
from tests.metrics.test_overlap import LINE, add_agent

TOL = 1e-12
CHECK = "mode_scores_current"
OVERLAP = MetricChoice(families=("overlap", "map"))
COLLISIONS = MetricChoice(families=("collisions",))


def single_agent(con, num: int = 6) -> list[str]:
    """`num` scenarios along LINE with the focal track's states at 3 s and 6 s (the map family's) and a
    pedestrian beside mode 1's path at step 20 (mode 1 overlaps it, mode 0, the most likely, does not), and
    a 2-mode run "r" through the run store."""
    ids = [f"s{i}" for i in range(num)]
    modes = np.stack([LINE, LINE + np.array([0.0, 10.0])])
    for s in ids:
        add_scenario(con, s, LINE)
        add_agent(con, s, "focal", "vehicle", [30, 60], np.array([LINE[29], LINE[59]]))
        add_agent(con, s, "walker", "pedestrian", [20], np.array([[20.0, 10.5]]))
    write_run(con, RunInfo("r", "submission"), predictions_table(ids, ["focal"] * num, np.stack([modes] * num),
                                                                 np.array([[0.7, 0.3]] * num)))
    return ids


def stored(con, columns: str = "overlaps_agents, map_matched", table: str = "predictions") -> dict:
    """The per-mode scores of every stored row, by (scenario, track, mode)."""
    return {(s, t, m): v for s, t, m, *v in con.execute(
        f"select scenario_id, track_id, mode, {columns} from {table} order by all").fetchall()}


def test_the_run_store_writes_each_modes_scores(metrics_db) -> None:
    assert TASKS["single-agent"].mode_scores and TASKS[MULTI_AGENT].mode_scores
    ids = single_agent(metrics_db)
    got = stored(metrics_db)
    for s in ids:
        assert got[(s, "focal", 0)] == [False, [True, True]]  # on the ground truth: matched at 3 s and 6 s
        # 10 m aside, the walker's 0.5 m away at step 20: not matched; its overlap is not stored (not the most likely)
        assert got[(s, "focal", 1)] == [None, [False, False]]
    assert [v for v in check_database(metrics_db)[0] if v.check == CHECK] == []


def test_only_the_most_likely_modes_overlap_is_stored(metrics_db) -> None:
    """overlaps_agents is computed for the most likely mode alone (ties to the first in stored order), the one
    the overlap family reads; the other modes' rows hold null."""
    ids = single_agent(metrics_db, 3)
    modes = np.stack([LINE, LINE + np.array([0.0, 10.0])])
    probabilities = np.array([[0.3, 0.7], [0.5, 0.5], [0.2, 0.8]])  # mode 1, then a tie (mode 0), then mode 1
    write_run(metrics_db, RunInfo("likely", "submission"),
              predictions_table(ids, ["focal"] * 3, np.stack([modes] * 3), probabilities))
    got = {(s, m): v for s, m, v in metrics_db.execute(
        "select scenario_id, mode, overlaps_agents from predictions where run = 'likely'").fetchall()}
    assert got == {(ids[0], 0): None, (ids[0], 1): True, (ids[1], 0): False, (ids[1], 1): None,
                   (ids[2], 0): None, (ids[2], 1): True}
    assert compute_metrics(metrics_db, ["likely"], choice=OVERLAP).to_pylist()[0]["OverlapRate1"] == \
        pytest.approx(2 / 3, abs=TOL)
    assert [v for v in check_database(metrics_db)[0] if v.check == CHECK] == []
    # a value on another mode's row is not the current one (fmae check names it)
    metrics_db.execute("update predictions set overlaps_agents = false where run = 'likely' and mode = 0 "
                       "and scenario_id = ?", [ids[0]])
    found = [v.detail for v in check_database(metrics_db)[0] if v.check == CHECK]
    assert len(found) == 1 and f"run likely, scenario {ids[0]}: 1 modes' overlaps_agents" in found[0]


def test_a_replaced_scenario_rescores_them(metrics_db) -> None:
    ids = single_agent(metrics_db)
    before = compute_metrics(metrics_db, ["r"], choice=OVERLAP).to_pylist()[0]
    assert before["OverlapRate1"] == 0.0
    # the scenario's other agents change (as a re-ingest of a newer file would): one now on mode 0's path
    add_agent(metrics_db, ids[0], "walker2", "pedestrian", [40], np.array([[40.0, 0.5]]))
    found = [v for v in check_database(metrics_db)[0] if v.check == CHECK]
    assert len(found) == 1 and f"run r, scenario {ids[0]}: 1 modes' overlaps_agents" in found[0].detail
    with registered(metrics_db, replaced=pa.table({"scenario_id": [ids[0]]})):
        rescore_predictions(metrics_db, "replaced")
    assert stored(metrics_db)[(ids[0], "focal", 0)] == [True, [True, True]]
    assert [v for v in check_database(metrics_db)[0] if v.check == CHECK] == []
    after = compute_metrics(metrics_db, ["r"], choice=OVERLAP).to_pylist()[0]
    assert after["OverlapRate1"] == pytest.approx(1 / len(ids), abs=TOL)


def multi_agent(con) -> None:
    """Two scenarios of two scored tracks, 2 worlds: in world 0 the tracks pass 0.5 m apart at step 10
    (both collide), in world 1 they stay 5 m apart; a run "j" through the run store."""
    gt = np.stack([LINE, LINE + np.array([0.0, 5.0])])
    for s in ("m0", "m1"):
        add_scenario(con, s, gt[0], focal="t0")
        con.execute("update ground_truth set scored = true where scenario_id = ?", [s])
        con.execute("insert into ground_truth (scenario_id, track_id, focal, scored, object_type, object_category, "
                    "current_x, current_y, current_heading, current_velocity_x, current_velocity_y, final_heading, "
                    "x, y) values (?, 't1', false, true, 'vehicle', 2, 0, 0, 0, 1, 0, 0, ?, ?)",
                    [s, gt[1, :, 0].tolist(), gt[1, :, 1].tolist()])
    near = gt.copy()
    near[1, 9] = near[0, 9] + np.array([0.0, 0.5])
    worlds = np.stack([near, gt], axis=1)  # (tracks, worlds, 60, 2)
    xy = np.concatenate([worlds, worlds])
    write_run(con, RunInfo("j", "submission", task=MULTI_AGENT),
              predictions_table(["m0", "m0", "m1", "m1"], ["t0", "t1"] * 2, xy, np.array([[0.5, 0.5]] * 4)))


def test_collisions_are_stored_per_world_and_follow_the_scored_tracks(metrics_db) -> None:
    multi_agent(metrics_db)
    got = stored(metrics_db, "collides", "joint_predictions")
    # both worlds end on the ground truth (FDE 0): world 0 is the best (ties to the lowest), the only one stored
    assert got == {(s, t, w): [True if w == 0 else None] for s in ("m0", "m1") for t in ("t0", "t1") for w in (0, 1)}
    # t1 of m0 is no longer scored (its ground truth changed): no pair is left to collide, t1 is not scored
    metrics_db.execute("update ground_truth set scored = false where scenario_id = 'm0' and track_id = 't1'")
    assert [v.check for v in check_database(metrics_db)[0] if v.check == CHECK] == [CHECK]
    with registered(metrics_db, replaced=pa.table({"scenario_id": ["m0"]})):
        rescore_predictions(metrics_db, "replaced")
    got = stored(metrics_db, "collides", "joint_predictions")
    assert got[("m0", "t0", 0)] == [False] and got[("m0", "t1", 0)] == [None]
    assert got[("m1", "t0", 0)] == [True]
    assert [v for v in check_database(metrics_db)[0] if v.check == CHECK] == []


def test_collisions_are_stored_for_the_best_world_alone(metrics_db) -> None:
    """joint_predictions.collides is computed at the best world (the lowest average FDE, as
    joint_scenario_metrics.best_mode), the one the collisions family reads; the other worlds' rows hold null."""
    gt = np.stack([LINE, LINE + np.array([0.0, 5.0])])
    add_scenario(metrics_db, "b0", gt[0], focal="t0")
    metrics_db.execute("update ground_truth set scored = true where scenario_id = 'b0'")
    metrics_db.execute("insert into ground_truth (scenario_id, track_id, focal, scored, object_type, object_category, "
                       "current_x, current_y, current_heading, current_velocity_x, current_velocity_y, final_heading, "
                       "x, y) values ('b0', 't1', false, true, 'vehicle', 2, 0, 0, 0, 1, 0, 0, ?, ?)",
                       [gt[1, :, 0].tolist(), gt[1, :, 1].tolist()])
    crossing = gt.copy()
    crossing[1, 9] = crossing[0, 9] + np.array([0.0, 0.5])  # world 1: the tracks pass 0.5 m apart at step 10
    apart = gt + np.array([0.0, 3.0])  # world 0: 3 m off the ground truth (worse FDE), the tracks 5 m apart
    xy = np.stack([apart, crossing], axis=1)  # (tracks, worlds, 60, 2)
    write_run(metrics_db, RunInfo("jb", "submission", task=MULTI_AGENT),
              predictions_table(["b0", "b0"], ["t0", "t1"], xy, np.array([[0.9, 0.1]] * 2)))
    got = stored(metrics_db, "collides", "joint_predictions")
    assert got == {("b0", "t0", 0): [None], ("b0", "t1", 0): [None], ("b0", "t0", 1): [True], ("b0", "t1", 1): [True]}
    assert metrics_db.execute("select best_mode from joint_scenario_metrics where run = 'jb'").fetchall() == [(1,)]
    assert compute_metrics(metrics_db, ["jb"], task=MULTI_AGENT, choice=COLLISIONS).to_pylist()[0]["ActorCR6"] == \
        pytest.approx(1.0, abs=TOL)
    assert [v for v in check_database(metrics_db)[0] if v.check == CHECK] == []
    # a value at another world is not the current one (fmae check names it)
    metrics_db.execute("update joint_predictions set collides = false where run = 'jb' and mode = 0")
    found = [v.detail for v in check_database(metrics_db)[0] if v.check == CHECK]
    assert len(found) == 1 and "run jb, scenario b0: 2 joint worlds' collides" in found[0]


def test_an_older_file_gets_them_from_the_migration(tmp_path: Path) -> None:
    db = tmp_path / "old.duckdb"
    con = connect(db)
    try:
        single_agent(con)
        multi_agent(con)
        expected = [compute_metrics(con, ["r"], choice=OVERLAP).to_pylist(),
                    compute_metrics(con, ["j"], task=MULTI_AGENT, choice=COLLISIONS).to_pylist()]
        want = [stored(con), stored(con, "collides", "joint_predictions")]
        # the file as an fmae before migration 047 left it: none of the columns, 047 not recorded
        for table, column in (("predictions", "overlaps_agents"), ("predictions", "map_matched"),
                              ("joint_predictions", "collides")):
            con.execute(f"alter table {table} drop column {column}")
        con.execute("delete from schema_version where version = 47")
    finally:
        con.close()
    reader = connect(db, read_only=True)  # a reader brings it up to date (the backfill of 047), then reads
    try:
        assert [stored(reader), stored(reader, "collides", "joint_predictions")] == want
        assert [compute_metrics(reader, ["r"], choice=OVERLAP).to_pylist(),
                compute_metrics(reader, ["j"], task=MULTI_AGENT, choice=COLLISIONS).to_pylist()] == expected
        assert [v for v in check_database(reader)[0] if v.check == CHECK] == []
    finally:
        reader.close()
