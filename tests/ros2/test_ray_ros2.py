"""`fmae ingest ros2 --engine ray` (docs/cluster.md): each bag read by a Ray task through the log pipeline
`ingest mcap --engine ray` uses, written by the one writer here: the tables equal a local ingest's.

Slow (a Ray of 2 CPUs starts); skipped when the ray extra is not installed (CI installs it).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from fmae_eval import api
from tests.consistency import assert_consistent
from tests.helpers import REPO_ROOT
from tests.ingest.test_ray_engine import _contents, needs_ray
from tests.ros2.helpers import write_scenario_bag, write_scenario_map

pytestmark = pytest.mark.slow


@needs_ray
def test_ray_ros2_ingest_equals_a_local_one(real_scenario_dir: Path, tmp_path: Path) -> None:
    import ray

    facts = write_scenario_bag(real_scenario_dir, tmp_path / "drive.mcap")
    write_scenario_bag(real_scenario_dir, tmp_path / "humble.db3", definitions=False)  # the same windows again
    broken = tmp_path / "cut.mcap"
    broken.write_bytes((tmp_path / "drive.mcap").read_bytes()[:4000])
    osm = write_scenario_map(real_scenario_dir, tmp_path / "lanelet2_map.osm")
    bags = [tmp_path / "drive.mcap", tmp_path / "humble.db3", broken]
    options = {"map_path": osm, "focal": facts["focal_uuid"], "city": facts["city"]}
    local = api.ingest_ros2(bags, tmp_path / "local.duckdb", **options)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"PYTHONPATH": str(REPO_ROOT)}})
    try:
        remote = api.ingest_ros2(bags, tmp_path / "ray.duckdb", engine="ray", **options)
    finally:
        ray.shutdown()
    assert (remote.ingested, remote.failed) == (local.ingested, local.failed) and local.ingested == 4  # 2 windows of each whole bag
    assert local.failed >= 1  # the cut bag
    assert _contents(tmp_path / "ray.duckdb") == _contents(tmp_path / "local.duckdb")
    assert_consistent(tmp_path / "ray.duckdb")
