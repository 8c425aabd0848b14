"""`fmae predict --engine ray` (docs/cluster.md): the forecasts made by Ray actors, each holding the model
once, the run written here through the one store, equal the local predict's: the constant-velocity
baseline to the bit, a tiny model to 1e-5 m, single-agent and multi-agent; `fmae check` clean.

The Ray tests are slow (a Ray of 2 CPUs starts) and skipped when the ray extra is not installed (CI installs it).
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from fmae_eval import api
from fmae_eval.database.db import Database
from fmae_eval.features.constants import MULTIAGENT_FEATURE_VERSION
from fmae_eval.models import save_checkpoint
from fmae_eval.models.nets.multiagent import MultiAgentModel
from tests.consistency import assert_consistent
from tests.helpers import REPO_ROOT, ingest_into, query_rows
from tests.multiagent.model_helpers import TINY_MULTIAGENT
from tests.predict.helpers import tiny_forecast_checkpoint

HAS_RAY = importlib.util.find_spec("ray") is not None
needs_ray = pytest.mark.skipif(not HAS_RAY, reason="the ray extra is not installed: pip install 'fmae[ray]' "
                               "(or ray==2.40.0 -c constraints.txt) to run the --engine ray tests")

TABLES = {"single-agent": "predictions", "multi-agent": "joint_predictions"}


@pytest.fixture(scope="module")
def ray_session():
    """A Ray of 2 CPUs for this module, its workers importing this checkout."""
    import ray

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"PYTHONPATH": str(REPO_ROOT)}})
    yield ray
    ray.shutdown()


def _rows(db: Path, table: str, run: str) -> dict[tuple[str, str, int], tuple]:
    rows = query_rows(db, f"select scenario_id, track_id, mode, probability, x, y, ade_m, fde_m from {table} "
                          f"where run = '{run}'")
    return {(r[0], r[1], r[2]): r[3:] for r in rows}


def _assert_equal(db: Path, table: str, local: str, ray_run: str, atol: float) -> None:
    one, two = _rows(db, table, local), _rows(db, table, ray_run)
    assert one and one.keys() == two.keys()
    for key, (probability, x, y, ade, fde) in one.items():
        other = two[key]
        np.testing.assert_allclose([probability, ade, fde], [other[0], other[3], other[4]], rtol=0, atol=atol)
        np.testing.assert_allclose(np.array([x, y]), np.array([other[1], other[2]]), rtol=0, atol=atol)


@pytest.mark.slow
@needs_ray
def test_ray_predict_equals_the_local_predict(ray_session, synthetic_datasets, tmp_path: Path) -> None:
    db = ingest_into(tmp_path / "ray.duckdb", synthetic_datasets(flat=(23, 51)))
    single = tiny_forecast_checkpoint(tmp_path / "tiny.ckpt", seed=3)
    multi = save_checkpoint(tmp_path / "ma.ckpt", MultiAgentModel(TINY_MULTIAGENT), "multiagent", TINY_MULTIAGENT,
                            str(MULTIAGENT_FEATURE_VERSION))
    cases = [("cv", {"cv": True, "task": "single-agent"}), ("jcv", {"cv": True, "task": "multi-agent"}),
             ("model", {"checkpoint": single}), ("jmodel", {"checkpoint": multi})]
    for name, how in cases:
        local = api.predict(db, f"{name}_local", batch_size=4, **how)
        # batch 4: 32-scenario chunks, a chunk to each of the 2 actors
        remote = api.predict(db, f"{name}_ray", batch_size=4, engine="ray", num_actors=2, **how)
        assert (remote.scenarios, len(remote.rejected)) == (local.scenarios, len(local.rejected))
        table = TABLES[query_rows(db, f"select task from runs where run = '{name}_local'")[0][0]]
        # cv is the same SQL over the same rows: equal to the bit; the model's float32 outputs may change in
        # their last bits with the batch a scenario is padded in, hence 1e-5 m
        _assert_equal(db, table, f"{name}_local", f"{name}_ray", 0.0 if "cv" in name else 1e-5)
    runs = query_rows(db, "select run, task, num_scenarios, num_modes from runs order by run")
    by_name = {r[0]: r[1:] for r in runs}
    for name, _ in cases:
        assert by_name[f"{name}_ray"] == by_name[f"{name}_local"]
    assert sorted(db.parent.glob(f".{db.name}.predict-*")) == []
    assert_consistent(db)


@pytest.mark.slow
@needs_ray
def test_ray_predict_reads_the_feature_cache_on_the_driver(ray_session, synthetic_datasets, tmp_path: Path) -> None:
    """With the features built, the driver reads them from the cache (the actors only forecast): a scenario
    whose raw rows moved without a re-ingest (its cache row still current) is forecast as before the move."""
    db = ingest_into(tmp_path / "cached.duckdb", synthetic_datasets(flat=(23, 51)))
    checkpoints = {"predictions": tiny_forecast_checkpoint(tmp_path / "tiny.ckpt", seed=3),
                   "joint_predictions": save_checkpoint(tmp_path / "ma.ckpt", MultiAgentModel(TINY_MULTIAGENT),
                                                        "multiagent", TINY_MULTIAGENT, str(MULTIAGENT_FEATURE_VERSION))}
    api.build_features(db)
    api.build_features(db, task="multi-agent")
    moved = query_rows(db, "select min(scenario_id) from scenarios")[0][0]
    for table, checkpoint in checkpoints.items():
        api.predict(db, f"{table}_before", checkpoint=checkpoint, batch_size=4)
    with Database(db).writer() as con:
        con.execute("update object_states set position_x = position_x + 3.0 where scenario_id = ?", [moved])
    for table, checkpoint in checkpoints.items():
        api.predict(db, f"{table}_ray", checkpoint=checkpoint, batch_size=4, engine="ray", num_actors=2)
        _assert_equal(db, table, f"{table}_before", f"{table}_ray", 1e-5)


@pytest.mark.parametrize(("args", "message"), [
    (["--num-actors", "2"], "--num-actors and --num-gpus-per-actor go with --engine ray"),
    (["--ray-cpus", "2"], "--ray-address and --ray-cpus go with --engine ray"),
    (["--engine", "spark"], "--engine 'spark' is not one of: local, ray"),
])
def test_ray_options_without_the_ray_engine_are_refused_in_one_line(args: list[str], message: str,
                                                                    tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from fmae_eval.cli import app

    db = tmp_path / "none.duckdb"
    result = CliRunner().invoke(app, ["predict", "--db", str(db), "--run", "r", "--model", "cv", *args])
    assert result.exit_code == 2, result.output
    assert message in result.output and "Traceback" not in result.output
    assert not db.exists()
