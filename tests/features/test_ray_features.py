"""`fmae features build --engine ray` (docs/cluster.md): each batch read on the driver, its features
computed by a Ray task and written on the driver; the cache rows (blobs included) and the failures equal
a local build's, for both tasks, an unknown object type's failure named as locally.

Slow (a Ray of 2 CPUs starts); skipped when the ray extra is not installed (CI installs it).
"""

from __future__ import annotations

import importlib.util
import shutil
from pathlib import Path

import pytest

from fmae_eval import api
from fmae_eval.database.db import Database
from tests.consistency import assert_consistent
from tests.helpers import REPO_ROOT, ingest_into, query_rows

pytestmark = pytest.mark.slow

HAS_RAY = importlib.util.find_spec("ray") is not None
needs_ray = pytest.mark.skipif(not HAS_RAY, reason="the ray extra is not installed: pip install 'fmae[ray]' "
                               "(or ray==2.40.0 -c constraints.txt) to run the --engine ray tests")

CACHED = {
    "single-agent": "select * exclude (built_at) from scenario_features order by scenario_id",
    "multi-agent": "select * exclude (built_at) from scenario_features_multiagent order by scenario_id",
}
ERRORS = "select scenario_id, feature_version, error, source_ingested_at, task from feature_errors order by all"


@needs_ray
def test_ray_features_equal_a_local_build(synthetic_datasets, tmp_path: Path) -> None:
    import ray

    local = ingest_into(tmp_path / "local.duckdb", synthetic_datasets(flat=(19, 61)))
    with Database(local).writer() as con:  # one scenario's focal type unknown: a failure named from the database
        con.execute("update object_states set object_type = 'hovercraft' where scenario_id = "
                    "(select min(scenario_id) from scenarios) and track_id = "
                    "(select focal_track_id from scenarios order by scenario_id limit 1)")
    remote = tmp_path / "ray.duckdb"
    shutil.copy(local, remote)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"PYTHONPATH": str(REPO_ROOT)}})
    try:
        for task in CACHED:
            one = api.build_features(local, task=task, batch_size=4)
            two = api.build_features(remote, task=task, batch_size=4, engine="ray")  # 5 batches, 5 tasks
            assert (two.built, two.failed) == (one.built, one.failed) and one.failed >= 1
            assert [f.error for f in two.failures] == [f.error for f in one.failures]
            assert any("hovercraft" in f.error for f in one.failures)
    finally:
        ray.shutdown()
    for task, sql in CACHED.items():
        rows = query_rows(local, sql)
        assert rows and query_rows(remote, sql) == rows, task
    assert query_rows(remote, ERRORS) == query_rows(local, ERRORS)
    assert_consistent(remote)
