"""The multi-agent task's features: the paper code's multi-agent extractor rules, and a cache of their own."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from fmae_eval.constants import AV2_CURRENT_TIMESTEP_INDEX
from fmae_eval.database.db import Database
from fmae_eval.features import constants
from fmae_eval.features.cache import FeatureBuildConfig, build_features, feature_status
from fmae_eval.features.dataset import read_cached
from fmae_eval.features.extract import extract_batch
from fmae_eval.features.multiagent import NO_SCORED_TRACK
from fmae_eval.features.sample import FeatureError
from fmae_eval.tasks import MULTI_AGENT, SINGLE_AGENT, TASKS
from tests.helpers import ingest_into

MULTI = FeatureBuildConfig(task=MULTI_AGENT)


@pytest.fixture
def db(synth_dataset: Path, tmp_path: Path) -> Path:
    return ingest_into(tmp_path / "ma.duckdb", synth_dataset)


def _now_rows(con, scenario_id: str) -> list[tuple]:
    """(track_id, category, x, y, heading) of every row at the current step, in source row order."""
    return con.execute(
        """with steps as (select distinct timestep from object_states where scenario_id = $s),
                now as (select timestep from steps order by timestep limit 1 offset $i)
           select track_id, object_category, position_x, position_y, heading from object_states
           where scenario_id = $s and timestep = (select timestep from now) order by row_index""",
        {"s": scenario_id, "i": AV2_CURRENT_TIMESTEP_INDEX}).fetchall()


def test_task_names_are_the_run_tasks() -> None:
    # every task with a model has features (the WOMD task joined the two AV2 tasks with its model)
    assert set(constants.FEATURE_TASKS) == {t.name for t in TASKS.values() if t.has_model}
    assert {SINGLE_AGENT, MULTI_AGENT} <= set(constants.FEATURE_TASKS)


def test_scene_is_centred_on_the_av_and_keeps_every_scored_track_in_row_order(db: Path) -> None:
    with Database(db).reader() as con:
        ids = [r[0] for r in con.execute("select scenario_id from scenarios order by 1").fetchall()]
        multi, failures = extract_batch(con, ids, task=MULTI_AGENT)
        single, _ = extract_batch(con, ids)
        assert not failures and len(multi) == len(ids)
        for m, s in zip(multi, single):
            rows = _now_rows(con, m.scenario_id)
            av = [r for r in rows if r[0] == constants.AV_TRACK_ID]
            assert len(av) == 1
            assert m.origin_xy == (av[0][2], av[0][3]) and m.theta == av[0][4]
            assert s.track_ids[0] == s.focal_track_id and s.origin_xy != m.origin_xy
            scored = [r[0] for r in rows if r[1] >= 2]
            assert len(scored) >= 2  # the synthetic scenarios have several scored tracks
            near = [r[0] for r in rows if math.hypot(r[2] - m.origin_xy[0], r[3] - m.origin_xy[1]) <= 150.0]
            candidates = [r[0] for r in rows if r[0] in set(near) | set(scored)]
            assert set(scored) <= set(m.track_ids)
            assert m.track_ids == [t for t in candidates if t in set(m.track_ids)]  # step-49 row order
            assert m.track_ids[0] == candidates[0]  # the first candidate is always kept
            categories = m.arrays["x_attr"][:, 1]
            assert [t for t, c in zip(m.track_ids, categories) if c >= 2] == [t for t in candidates if t in scored]


def test_a_scenario_without_a_scored_track_fails_for_the_multi_agent_task_only(db: Path) -> None:
    with Database(db).writer() as con:
        first = con.execute("select min(scenario_id) from scenarios").fetchall()[0][0]
        con.execute("update object_states set object_category = 1 where scenario_id = ? and object_category >= 2",
                    [first])
        summary = build_features(con, config=MULTI)
        assert [f.scenario_id for f in summary.failures] == [first] and summary.failures[0].error == NO_SCORED_TRACK
        single = build_features(con)
        assert single.failed == 0
        errors = con.execute("select scenario_id, task, feature_version from feature_errors").fetchall()
        assert errors == [(first, MULTI_AGENT, constants.MULTIAGENT_FEATURE_VERSION)]  # a single-agent build keeps it
        assert feature_status(con, task=MULTI_AGENT).failed == 1 and feature_status(con).failed == 0


def test_the_two_tasks_caches_never_mix(db: Path) -> None:
    with Database(db).writer() as con:
        built = build_features(con, config=MULTI)
        assert built.built == 8 and built.failed == 0
        assert con.execute("select count(*) from scenario_features").fetchall() == [(0,)]
        assert feature_status(con).missing == 8 and feature_status(con, task=MULTI_AGENT).current == 8
        assert build_features(con).built == 8 and build_features(con, config=MULTI).built == 0  # both current
        ids = [r[0] for r in con.execute("select scenario_id from scenarios order by 1").fetchall()]
        fresh, _ = extract_batch(con, ids, task=MULTI_AGENT)
    multi = read_cached(Database(db), ids, task=MULTI_AGENT)
    single = read_cached(Database(db), ids)
    for i, f in enumerate(fresh):
        assert multi.track_ids[i] == f.track_ids and single.track_ids[i] != f.track_ids
        sample = multi.sample(i)
        for key, value in f.arrays.items():
            np.testing.assert_array_equal(sample[key].numpy(), value, err_msg=key)


def test_a_stale_multi_agent_version_is_rebuilt_and_missing_ones_are_named(db: Path,
                                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    with Database(db).writer() as con:
        build_features(con, config=MULTI)
        monkeypatch.setattr(constants, "MULTIAGENT_FEATURE_VERSION", constants.MULTIAGENT_FEATURE_VERSION + 1)
        assert feature_status(con, task=MULTI_AGENT).stale == 8 and feature_status(con).missing == 8
        assert build_features(con, config=MULTI).built == 8
        first = con.execute("select min(scenario_id) from scenarios").fetchall()[0][0]
        con.execute("delete from scenario_features_multiagent where scenario_id = ?", [first])
    with pytest.raises(FeatureError, match="no cached features of the multi-agent task.*--task multi-agent"):
        read_cached(Database(db), [first], task=MULTI_AGENT)


def test_real_scenario_follows_the_multi_agent_rules(real_scenario_dir: Path, tmp_path: Path) -> None:
    db = ingest_into(tmp_path / "real.duckdb", real_scenario_dir)
    table = pq.read_table(next(real_scenario_dir.glob("scenario_*.parquet"))).to_pandas()
    steps = np.sort(table["timestep"].unique())
    now = table[table["timestep"] == steps[AV2_CURRENT_TIMESTEP_INDEX]]
    av = now[now["track_id"] == constants.AV_TRACK_ID].iloc[0]
    scored = now[now["object_category"] >= 2]["track_id"].tolist()
    with Database(db).reader() as con:
        (features,), failures = extract_batch(con, [real_scenario_dir.name], task=MULTI_AGENT)
    assert not failures
    assert features.origin_xy == (av["position_x"], av["position_y"]) and features.theta == av["heading"]
    assert set(scored) <= set(features.track_ids) and len(scored) >= 1
    order = now["track_id"].tolist()
    assert features.track_ids == sorted(features.track_ids, key=order.index)
    assert features.track_ids[0] == order[0]


def test_fmae_check_covers_the_multi_agent_feature_cache(db: Path) -> None:
    from fmae_eval.check import check_database
    from tests.consistency import assert_consistent

    with Database(db).writer() as con:
        build_features(con, config=MULTI)
    assert_consistent(db)
    with Database(db).writer() as con:
        first = con.execute("select min(scenario_id) from scenarios").fetchall()[0][0]
        con.execute("update scenario_features_multiagent set feature_version = feature_version + 1 "
                    "where scenario_id = ?", [first])
        con.execute("insert into scenario_features_multiagent select * replace ('gone' as scenario_id) "
                    "from scenario_features_multiagent where scenario_id = ?", [first])
    with Database(db).reader() as con:
        violations, _ = check_database(con)
    lines = [v.line() for v in violations]
    assert len(lines) == 2, lines
    assert any("multiagent_feature_rows" in line and first in line and "newer than this fmae" in line for line in lines)
    assert any("scenario_features_multiagent" in line and "gone" in line for line in lines)
