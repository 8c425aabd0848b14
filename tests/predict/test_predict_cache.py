"""`fmae predict --checkpoint` reads the features of the scenarios whose cache rows are current from the
task's cache (`fmae features build`) and extracts the others: the forecasts are the same to the bit, a
current row is really read (it wins over raw rows changed behind the cache's back) and a stale one is not."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from fmae_eval import api
from fmae_eval.database.db import Database
from fmae_eval.features.cache import FeatureBuildConfig, build_features
from fmae_eval.features.constants import MULTIAGENT_FEATURE_VERSION, feature_task
from fmae_eval.features.multiagent import NO_SCORED_TRACK
from fmae_eval.models import save_checkpoint
from fmae_eval.models.nets.multiagent import MultiAgentModel
from fmae_eval.tasks import MULTI_AGENT, SINGLE_AGENT, TASKS
from tests.helpers import ingest_into, query_rows
from tests.multiagent.model_helpers import TINY_MULTIAGENT
from tests.predict.helpers import tiny_forecast_checkpoint


def _checkpoint(task: str, folder: Path) -> Path:
    """A tiny model of `task` with seeded random weights."""
    if task == SINGLE_AGENT:
        return tiny_forecast_checkpoint(folder / "tiny.ckpt", seed=5)
    torch.manual_seed(5)
    return save_checkpoint(folder / "tiny_ma.ckpt", MultiAgentModel(TINY_MULTIAGENT), "multiagent", TINY_MULTIAGENT,
                           str(MULTIAGENT_FEATURE_VERSION))


def _forecasts(db: Path, task: str, run: str) -> dict[tuple[str, str, int], tuple[float, list[float], list[float]]]:
    """(scenario, track, mode) -> (probability, x, y) of `run`."""
    rows = query_rows(db, f"select scenario_id, track_id, mode, probability, x, y from {TASKS[task].predictions_table} "
                          "where run = ?", [run])
    return {(r[0], r[1], r[2]): (r[3], r[4], r[5]) for r in rows}


def _of(forecasts: dict, scenario_id: str) -> dict:
    return {k: v for k, v in forecasts.items() if k[0] == scenario_id}


def _build(db: Path, task: str, scenario_ids: list[str] | None = None) -> None:
    with Database(db).writer() as con:
        build_features(con, scenario_ids, config=FeatureBuildConfig(task=task))


def _ids(db: Path) -> list[str]:
    return [r[0] for r in query_rows(db, "select scenario_id from scenarios order by scenario_id")]


@pytest.mark.parametrize("task", [SINGLE_AGENT, MULTI_AGENT])
def test_forecasts_from_the_cache_equal_the_extracted_ones(task: str, synth_dataset: Path, tmp_path: Path) -> None:
    """Half the scenarios cached (so one chunk mixes cached and extracted scenarios), every cached one current:
    the run is the run without a cache, row for row and to the bit; the multi-agent task leaves out the
    scenario without a scored track either way (its recorded feature_errors row changes nothing)."""
    db = ingest_into(tmp_path / "c.duckdb", synth_dataset)
    checkpoint = _checkpoint(task, tmp_path)
    ids = _ids(db)
    unscored = ids[2]
    if task == MULTI_AGENT:
        with Database(db).writer() as con:
            con.execute("update object_states set object_category = 1 where scenario_id = ? and object_category >= 2",
                        [unscored])
    plain = api.predict(db, "plain", checkpoint=checkpoint, batch_size=3)
    _build(db, task, ids[::2])
    cached_rows = query_rows(db, f"select count(*) from {feature_task(task).table}")[0][0]
    assert cached_rows == len(ids[::2]) - (task == MULTI_AGENT)  # the unscored one is a feature_errors row
    cached = api.predict(db, "cached", checkpoint=checkpoint, batch_size=3)

    assert (cached.scenarios, [f.scenario_id for f in cached.rejected]) == (
        plain.scenarios, [f.scenario_id for f in plain.rejected])
    if task == MULTI_AGENT:
        assert [f.scenario_id for f in cached.rejected] == [unscored] and NO_SCORED_TRACK in cached.rejected[0].error
    one, two = _forecasts(db, task, "plain"), _forecasts(db, task, "cached")
    assert one and one.keys() == two.keys()
    for key, (probability, x, y) in one.items():
        assert two[key] == (probability, x, y), key  # bitwise: the same arrays in the same batches


@pytest.mark.parametrize("task", [SINGLE_AGENT, MULTI_AGENT])
def test_a_current_cache_row_is_read_and_a_stale_one_is_not(task: str, synth_dataset: Path, tmp_path: Path) -> None:
    """A scenario's raw rows moved 3 m without a re-ingest (its ingested_at unchanged, so its cache row stays
    current by the cache's definition): predict forecasts from the cache, as before the move. The same row
    of another extractor version, of an earlier ingest, or whose blob does not fit its counts is not used:
    the scenario is extracted from the moved rows."""
    db = ingest_into(tmp_path / "s.duckdb", synth_dataset)
    checkpoint = _checkpoint(task, tmp_path)
    table = feature_task(task).table
    moved = _ids(db)[1]
    _build(db, task)

    def predict(run: str) -> dict:
        api.predict(db, run, checkpoint=checkpoint, batch_size=3)
        return _forecasts(db, task, run)

    before = predict("before")
    with Database(db).writer() as con:
        con.execute("update object_states set position_x = position_x + 3.0 where scenario_id = ?", [moved])
    current = predict("current")
    assert current == before  # the cache was read: the moved rows were not

    with Database(db).writer() as con:
        con.execute(f"update {table} set feature_version = feature_version + 1 where scenario_id = ?", [moved])
    other_version = predict("other_version")
    with Database(db).writer() as con:
        con.execute(f"update {table} set feature_version = feature_version - 1 where scenario_id = ?", [moved])
        con.execute("update scenarios set ingested_at = ingested_at + interval 1 second where scenario_id = ?",
                    [moved])
    reingested = predict("reingested")
    with Database(db).writer() as con:
        con.execute("update scenarios set ingested_at = ingested_at - interval 1 second where scenario_id = ?",
                    [moved])
        con.execute(f"update {table} set num_lanes = num_lanes + 1 where scenario_id = ?", [moved])
    bad_blob = predict("bad_blob")

    for run in (other_version, reingested, bad_blob):
        assert run.keys() == before.keys()
        for key, (probability, x, y) in before.items():
            if key[0] != moved:  # the others: from the cache still (their last float32 bits may follow the
                # padding of a batch the moved scenario is in)
                np.testing.assert_allclose([run[key][0], *run[key][1], *run[key][2]], [probability, *x, *y],
                                           rtol=0, atol=1e-5)
        # extracted from the moved rows: the forecasts moved with them (by about 3 m in x)
        shift = [np.array(run[k][1]) - np.array(before[k][1]) for k in _of(before, moved)]
        assert shift and all(np.abs(s).max() > 0.5 for s in shift)
    assert other_version == reingested == bad_blob  # the same rows extracted each time: to the bit
