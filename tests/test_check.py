"""`fmae check`: a consistent database passes; each kind of broken invariant is named."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import duckdb
import pytest
from typer.testing import CliRunner

from fmae_eval.cli import app
from tests.consistency import assert_consistent

runner = CliRunner()


@pytest.fixture(scope="module")
def good_db(synth_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("check") / "good.duckdb"
    for args in (["ingest", "av2", str(synth_dataset), "--workers", "1"], ["predict", "--run", "cv", "--model", "cv"],
                 ["predict", "--run", "macv", "--model", "cv", "--task", "multi-agent"], ["features", "build"]):
        result = runner.invoke(app, [*args, "--db", str(path)])
        assert result.exit_code == 0, result.output
    return path


def test_a_consistent_database_passes(good_db: Path) -> None:
    result = runner.invoke(app, ["check", "--db", str(good_db)])
    assert result.exit_code == 0, result.output
    assert result.stdout == "" and "checks passed" in result.stderr
    assert_consistent(good_db)


def _dead_pid() -> int:
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


@pytest.mark.parametrize("check, corruption", [
    ("scenario_object_states", "delete from object_states where scenario_id || '/' || track_id = "
                               "(select min(scenario_id || '/' || track_id) from object_states)"),
    ("scenario_lane_segments", "delete from lane_segments where rowid = (select min(rowid) from lane_segments)"),
    ("duplicate_lane_segments", "insert into lane_segments select * from lane_segments limit 1"),
    ("scenario_ground_truth", "delete from ground_truth where rowid = (select min(rowid) from ground_truth where focal)"),
    ("orphan_predictions", "insert into predictions select 'ghost' as run, * exclude (run) from predictions limit 1"),
    ("run_counts", "update runs set num_scenarios = num_scenarios + 1"),
    ("prediction_errors_current", "update ground_truth set x = list_transform(x, lambda v: v + 3.0)::double[60] "
                                  "where rowid = (select min(rowid) from ground_truth where focal)"),
    ("scored_ground_truth", "delete from ground_truth where rowid = (select min(rowid) from ground_truth where scored)"),
    ("duplicate_scored_ground_truth", "insert into ground_truth select * from ground_truth where scored limit 1"),
    ("orphan_scored_ground_truth", "insert into ground_truth select 'ghost' as scenario_id, "
                                   "* exclude (scenario_id) from ground_truth where scored limit 1"),
    ("duplicate_joint_predictions", "insert into joint_predictions select * from joint_predictions limit 1"),
    ("orphan_joint_predictions", "insert into joint_predictions select 'ghost' as run, * exclude (run) "
                                 "from joint_predictions limit 1"),
    ("run_counts", "update runs set num_modes = 2 where run = 'macv'"),
    ("run_counts", "insert into predictions (run, scenario_id, track_id, mode, probability, x, y) "
                   "select run, scenario_id, track_id, mode, probability, x, y from joint_predictions limit 1"),
    ("joint_modes", "update joint_predictions set probability = 0.5 where rowid = (select min(rowid) "
                    "from joint_predictions)"),
    ("joint_modes", "update joint_predictions set probability = 0.9 where scenario_id = (select min(scenario_id) "
                    "from joint_predictions)"),
    ("joint_modes", "insert into joint_predictions (run, scenario_id, track_id, mode, probability, x, y, ade_m, fde_m) "
                    "select run, scenario_id, track_id, 1, 0.0, x, y, ade_m, fde_m "
                    "from joint_predictions limit 1"),
    ("mode_scores_current", "update predictions set overlaps_agents = not overlaps_agents where rowid = "
                            "(select min(rowid) from predictions where overlaps_agents is not null)"),
    ("mode_scores_current", "update predictions set map_matched = null where rowid = "
                            "(select min(rowid) from predictions where fde_m is not null)"),
    ("mode_scores_current", "update joint_predictions set collides = not collides where rowid = "
                            "(select min(rowid) from joint_predictions where collides is not null)"),
    ("mode_scores_current", "insert into object_states select p.scenario_id, 'near', 49 + s.i, false, 'vehicle', 1, "
                            "p.x[s.i], p.y[s.i], 0.0, 0.0, 0.0, 0 from (select * from predictions where not "
                            "overlaps_agents limit 1) p cross join range(1, 61) s(i)"),  # another agent on a mode
    ("joint_prediction_errors_current", "update ground_truth set x = list_transform(x, lambda v: v + 3.0)"
                                        "::double[60] where rowid = (select min(rowid) from ground_truth where scored)"),
    ("coordinates_in_bound", "update object_states set position_x = 1e300 where rowid = (select min(rowid) "
                             "from object_states)"),
    ("coordinates_in_bound", "update lane_segments set left_boundary_y = list_transform(left_boundary_y, "
                             "lambda v: v + 2e7) where rowid = (select min(rowid) from lane_segments)"),
    ("coordinates_in_bound", "update predictions set x = list_transform(x, lambda v: v * 1e300)::double[60] "
                             "where rowid = (select min(rowid) from predictions)"),
    ("coordinates_in_bound", "update joint_predictions set y = list_transform(y, lambda v: 'nan'::double)"
                             "::double[60] where rowid = (select min(rowid) from joint_predictions)"),
    ("forecast_probabilities", "update predictions set probability = 2.0 where rowid = (select min(rowid) "
                               "from predictions)"),
    ("forecast_probabilities", "update predictions set probability = 'nan'::double where rowid = (select min(rowid) "
                               "from predictions)"),
    ("forecast_probabilities", "update joint_predictions set probability = -1.0 where scenario_id = (select "
                               "min(scenario_id) from joint_predictions)"),
    ("finite_errors", "update predictions set fde_m = 'inf'::double where rowid = (select min(rowid) "
                      "from predictions)"),
    ("finite_errors", "update joint_predictions set ade_m = 'nan'::double where rowid = (select min(rowid) "
                      "from joint_predictions)"),
    ("feature_rows", "update scenario_features set source_ingested_at = source_ingested_at + interval 1 day "
                     "where rowid = (select min(rowid) from scenario_features)"),
    ("orphan_scenario_features", "insert into scenario_features select 'ghost' as scenario_id, * exclude (scenario_id) "
                                 "from scenario_features limit 1"),
    ("running_trainings", "insert into train_runs (name, phase, status, config, run_dir, num_train_scenarios, "
                          "num_val_scenarios, world_size, device, started_at, holder_pid, holder_host) values "
                          "('lost', 'scratch', 'running', '{}', 'runs/.lost.partial', 1, 1, 1, 'cpu', now(), "
                          "{dead_pid}, '{host}')"),
    ("finished_trainings", "insert into train_runs (name, phase, status, config, run_dir, num_train_scenarios, "
                           "num_val_scenarios, world_size, device, started_at, epochs_completed) values "
                           "('done', 'scratch', 'finished', '{}', 'runs/done', 1, 1, 1, 'cpu', now(), 3)"),
])
def test_each_broken_invariant_is_named(check: str, corruption: str, good_db: Path, tmp_path: Path) -> None:
    import socket

    db = tmp_path / "broken.duckdb"
    shutil.copy(good_db, db)
    con = duckdb.connect(str(db))
    con.execute(corruption.replace("{dead_pid}", str(_dead_pid())).replace("{host}", socket.gethostname()))
    con.close()
    result = runner.invoke(app, ["check", "--db", str(db)])
    assert result.exit_code == 1, result.output
    lines = result.stdout.splitlines()
    assert lines and any(line.startswith(f"{check}: ") for line in lines), result.stdout
    assert "violation(s)" in result.stderr


def test_huge_values_are_named_as_such_not_as_a_changed_ground_truth(good_db: Path, tmp_path: Path) -> None:
    """A ground truth and forecast of 1e300 m (stored before the bound existed) give infinite errors: the check
    names the coordinates and the errors, and no longer a ground truth that changed (inf - inf is NaN)."""
    from fmae_eval.scoring import rescore_predictions

    db = tmp_path / "huge.duckdb"
    shutil.copy(good_db, db)
    con = duckdb.connect(str(db))
    con.execute("create temporary table huge as select min(scenario_id) as scenario_id from predictions")
    con.execute("update ground_truth set x = list_transform(x, lambda v: 1e300 + v)::double[60] "
                "where focal and scenario_id in (select scenario_id from huge)")
    con.execute("update predictions set x = list_transform(x, lambda v: -1e300 + v)::double[60] "
                "where scenario_id in (select scenario_id from huge)")
    rescore_predictions(con, "huge")  # the errors stored as a writer would compute them: infinite
    assert con.execute("select bool_and(isinf(fde_m)) from predictions where scenario_id in "
                       "(select scenario_id from huge)").fetchall() == [(True,)]
    con.close()
    result = runner.invoke(app, ["check", "--db", str(db)])
    assert result.exit_code == 1, result.output
    names = {line.split(":")[0] for line in result.stdout.splitlines()}
    assert {"coordinates_in_bound", "finite_errors"} <= names, result.stdout
    assert "prediction_errors_current" not in names, result.stdout


def test_missing_database_is_a_one_line_error(tmp_path: Path) -> None:
    result = runner.invoke(app, ["check", "--db", str(tmp_path / "absent.duckdb")])
    assert result.exit_code == 2 and "no such database" in result.output
    assert not (tmp_path / "absent.duckdb").exists()


def test_screened_duplicate_checks_list_exactly_what_grouping_by_the_whole_key_lists(good_db: Path,
                                                                                    tmp_path: Path) -> None:
    """duplicate_object_states and duplicate_lane_segments screen the table first (a step mask per track,
    a key hash): the same lines come out as grouping by the whole key, for a duplicated timestep within
    the mask and beyond it (300), and rows alone at its edge or beyond it (126, 127, -5, -7) are not named."""
    from fmae_eval.check import CHECKS, _duplicates, _format

    db = tmp_path / "dups.duckdb"
    shutil.copy(good_db, db)
    con = duckdb.connect(str(db))
    first = "from object_states where rowid = (select min(rowid) from object_states)"
    for step in ("timestep", "126", "127", "300", "-5", "300"):
        con.execute(f"insert into object_states select * replace ({step}::smallint as timestep) {first}")
    con.execute("insert into object_states select * replace (-7::smallint as timestep) from object_states "
                "where rowid = (select max(rowid) from object_states)")  # alone outside the mask: no duplicate
    con.execute("insert into lane_segments select * from lane_segments where rowid = (select max(rowid) "
                "from lane_segments)")
    screened = {c.name: c for c in CHECKS}
    for table, key, planted in (("object_states", ("scenario_id", "track_id", "timestep"), 2),
                                ("lane_segments", ("scenario_id", "lane_id"), 1)):
        found = [r[0] for r in con.execute(_format(screened[f"duplicate_{table}"])).fetchall()]
        plain = [r[0] for r in con.execute(_format(_duplicates(table, key))).fetchall()]
        assert found == plain and len(found) == planted, (found, plain)
    con.close()
    result = runner.invoke(app, ["check", "--db", str(db)])
    assert result.exit_code == 1 and "duplicate_object_states: object_states: 2 rows with" in result.stdout


def test_a_fourth_task_gets_its_row_and_feature_checks_from_its_task_fields(good_db: Path, tmp_path: Path) -> None:
    """The per-task checks are made from a Task's fields, not written per task: a fourth task (the multi-agent
    one under other table names, real tables copied from the stored ones) has its duplicate, orphan and
    feature-currency checks, and they find its broken rows."""
    import dataclasses

    from fmae_eval.check import _feature_check, _format, _task_rows
    from fmae_eval.features.constants import FeatureTask
    from fmae_eval.tasks import MULTI_AGENT, TASKS

    fourth = dataclasses.replace(TASKS[MULTI_AGENT], name="fourth", predictions_table="fourth_predictions",
                                 ground_truth="fourth_ground_truth", feature_table="fourth_features")
    db = tmp_path / "fourth.duckdb"
    shutil.copy(good_db, db)
    con = duckdb.connect(str(db))
    con.execute("create table fourth_predictions as select * from joint_predictions")
    con.execute("create table fourth_ground_truth as select * from scored_ground_truth")
    con.execute("create table fourth_features as select * from scenario_features")  # the build made these
    checks = [*_task_rows(fourth), _feature_check(FeatureTask(fourth))]
    assert [c.name for c in checks] == [
        "duplicate_fourth_ground_truth", "duplicate_fourth_features", "duplicate_fourth_predictions",
        "orphan_fourth_ground_truth", "orphan_fourth_features", "orphan_fourth_predictions", "fourth_feature_rows"]
    assert all(not con.execute(_format(c)).fetchall() for c in checks)  # copies of consistent tables pass
    con.execute("insert into fourth_predictions select * from fourth_predictions limit 1")
    con.execute("insert into fourth_ground_truth select * replace ('ghost' as scenario_id) from fourth_ground_truth "
                "limit 1")
    con.execute("update fourth_features set feature_version = feature_version + 1 where scenario_id = "
                "(select min(scenario_id) from fourth_features)")
    found = {c.name: [r[0] for r in con.execute(_format(c)).fetchall()] for c in checks}
    con.close()
    assert [n for n, rows in found.items() if rows] == ["duplicate_fourth_predictions", "orphan_fourth_ground_truth",
                                                       "fourth_feature_rows"], found
    assert "multi-agent features of extractor version" in found["fourth_feature_rows"][0]


def test_a_task_scoring_another_task_s_ground_truth_adds_only_its_own_table_s_checks() -> None:
    """A task whose ground truth is another's view (a marginal task of the scored tracks) gets the checks of
    its predictions table; the view keeps its one duplicate and orphan check (no check name twice)."""
    import dataclasses

    from fmae_eval.check import CHECKS, _task_rows
    from fmae_eval.tasks import MULTI_AGENT, TASKS

    fifth = dataclasses.replace(TASKS[MULTI_AGENT], name="fifth", predictions_table="fifth_predictions",
                                has_model=False, feature_table="")
    assert [c.name for c in _task_rows(fifth)] == ["duplicate_fifth_predictions", "orphan_fifth_predictions"]
    names = [c.name for c in CHECKS]
    assert len(names) == len(set(names))
