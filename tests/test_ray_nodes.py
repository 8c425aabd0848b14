"""`--engine ray` on two Ray nodes of this machine (docs/cluster.md, "Two Ray nodes on one machine"): a head
and a worker node started with `ray start` (each its own process group and object store), the commands run
as subprocesses joining them with `--ray-address`. The head offers no CPU, so every task and actor runs on
the worker node, in processes that share nothing with the driver; Ray's own task events (each attempt's
node id, reported by the worker that ran it) show they did. `ingest av2` (a broken file among them),
`ingest mcap`, `features build` and `predict` (cv, a tiny model) equal the local commands.

Slow (two nodes start: 10 to 40 s on the shared machine); skipped when the ray extra is not installed.
The nodes are stopped in teardown by their own process groups, never with `ray stop` (which ends every
Ray of the machine, other sessions' too).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fmae_eval import api
from tests.consistency import assert_consistent
from tests.helpers import REPO_ROOT, query_rows, run_fmae
from tests.ingest.test_ray_engine import _contents, needs_ray
from tests.predict.helpers import tiny_forecast_checkpoint

pytestmark = [pytest.mark.slow, needs_ray]

START_TIMEOUT_S = 180.0  # a node's `ray start` on a loaded 2-core machine (measured 10 to 20 s at load 13)
STOP_TIMEOUT_S = 5.0  # a node's processes after SIGTERM, before SIGKILL
RUN_TIMEOUT_S = 300.0
EVENTS_TIMEOUT_S = 30.0  # Ray's workers report their task events every second
# the cache rows, blobs included (each database has its own ingest times)
FEATURES = "select * exclude (built_at, source_ingested_at) from scenario_features order by scenario_id"
# the Ray functions of each command, as Ray names their tasks
TASKS = {"ingest av2": "read_to_parts", "ingest mcap": "read_log", "features build": "featurise",
         "predict": "_Holder.run"}


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@dataclass(frozen=True)
class Nodes:
    """Two Ray nodes of this machine: `address` (the head's, `--ray-address`) and each node's process group."""

    address: str
    groups: tuple[int, ...]


def _ray_start(args: list[str], log: Path, env: dict[str, str], groups: list[int]) -> None:
    """`ray start ARGS` in a process group of its own (the node's processes stay in it once it returns)."""
    ray_cli = Path(sys.executable).with_name("ray")
    with log.open("w") as out:
        process = subprocess.Popen([str(ray_cli), "start", *args, "--disable-usage-stats",
                                    "--dashboard-agent-listen-port", str(_free_port())],
                                   stdout=out, stderr=subprocess.STDOUT, env=env, start_new_session=True)
        groups.append(process.pid)
        try:
            code = process.wait(timeout=START_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            code = None
    if code != 0:
        pytest.fail(f"ray start {' '.join(args)} failed ({code}): {log.read_text()[-3000:]}")


def _stop(group: int) -> None:
    """Ends one node: its process group, SIGTERM (a raylet ends its workers), then SIGKILL for what is left."""
    with _suppress_lookup():
        os.killpg(group, signal.SIGTERM)
    deadline = time.monotonic() + STOP_TIMEOUT_S
    while time.monotonic() < deadline:
        try:
            os.killpg(group, 0)
        except ProcessLookupError:
            return
        time.sleep(0.1)
    with _suppress_lookup():
        os.killpg(group, signal.SIGKILL)


class _suppress_lookup:
    def __enter__(self) -> None:
        return None

    def __exit__(self, kind, value, trace) -> bool:
        return kind is ProcessLookupError


@pytest.fixture(scope="module")
def nodes() -> Iterator[Nodes]:
    """A head node with no CPU for tasks and a worker node with one, on this machine; their workers import
    this checkout. Both are stopped afterwards, whatever happened."""
    # short: Ray's socket paths (under the temp dir) must fit a Unix socket name
    temp = Path(tempfile.mkdtemp(prefix="fmae-2n-", dir="/tmp"))
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO_ROOT), os.environ.get("PYTHONPATH", "")]),
               RAY_USAGE_STATS_ENABLED="0")
    port = _free_port()
    groups: list[int] = []
    try:
        # Ray 2.40 takes --temp-dir on the head only: a worker node of the same machine uses the head's
        # (its own socket and object store names inside it)
        _ray_start(["--head", "--port", str(port), "--num-cpus", "0", "--temp-dir", str(temp),
                    "--include-dashboard", "false", "--dashboard-port", str(_free_port())], temp / "head.log", env,
                   groups)
        _ray_start(["--address", f"127.0.0.1:{port}", "--num-cpus", "1"], temp / "worker.log", env, groups)
        yield Nodes(f"127.0.0.1:{port}", tuple(groups))
    finally:
        for group in reversed(groups):
            _stop(group)
        shutil.rmtree(temp, ignore_errors=True)


def _nodes_and_task_runs(ray, names: set[str]) -> tuple[dict[str, float], dict[str, set[str]]]:
    """The cluster's nodes (id: CPUs) and, for each task name of `names`, the nodes its attempts ran on, as
    Ray's task events hold them (each reported by the worker that ran it; Ray 2.40's GCS, read without the
    dashboard). Waits for every name to have been reported (the workers send their events every second)."""
    from ray.core.generated import gcs_pb2

    cpus = {node["NodeID"]: node["Resources"].get("CPU", 0.0) for node in ray.nodes() if node["Alive"]}
    deadline = time.monotonic() + EVENTS_TIMEOUT_S
    while True:
        ran: dict[str, set[str]] = {}
        for raw in ray._private.state.state.global_state_accessor.get_task_events():
            event = gcs_pb2.TaskEvents.FromString(raw)
            node = event.state_updates.node_id.hex()
            if event.task_info.name in names and node:
                ran.setdefault(event.task_info.name, set()).add(node)
        if set(ran) == names or time.monotonic() > deadline:
            return cpus, ran
        time.sleep(0.5)


@contextlib.contextmanager
def _joined(address: str) -> Iterator[Any]:
    """This process joined to the cluster at `address` as a driver (the engine then uses this connection)."""
    import ray

    ray.init(address=address, include_dashboard=False, log_to_driver=False, configure_logging=False)
    try:
        yield ray
    finally:
        ray.shutdown()


def _forecasts(db: Path, run: str) -> dict[tuple[str, int], tuple]:
    """(scenario, mode): (probability, x, y) of a run (x and y: the forecast's points)."""
    rows = query_rows(db, f"select scenario_id, mode, probability, x, y from predictions where run = '{run}'")
    assert len(rows) == len({(r[0], r[1]) for r in rows})  # no row twice
    return {(r[0], r[1]): tuple(r[2:]) for r in rows}


def _flat(forecast: tuple) -> np.ndarray:
    probability, x, y = forecast
    return np.array([probability, *x, *y])


@pytest.fixture(scope="module")
def av2_inputs(tmp_path_factory: pytest.TempPathFactory, synthetic_datasets) -> Path:
    """20 synthetic AV2 scenarios (two read tasks of 16) and one whose parquet is cut in half."""
    root = tmp_path_factory.mktemp("two_nodes_av2")
    for scenario in sorted(synthetic_datasets(flat=(21, 83)).iterdir()):
        shutil.copytree(scenario, root / scenario.name)
    parquet = next(sorted(root.iterdir())[-1].glob("scenario_*.parquet"))
    parquet.write_bytes(parquet.read_bytes()[: parquet.stat().st_size // 2])
    return root


def test_two_nodes_equal_the_local_commands(nodes: Nodes, av2_inputs: Path, tmp_path: Path) -> None:
    from fmae_eval.synth.drive import write_synthetic_log

    logs = [tmp_path / "a.mcap", tmp_path / "b.mcap"]
    write_synthetic_log(logs[0], 25.0, seed=6)
    write_synthetic_log(logs[1], 15.0, seed=7)
    checkpoint = tiny_forecast_checkpoint(tmp_path / "tiny.ckpt", seed=9)

    local, remote = tmp_path / "local.duckdb", tmp_path / "remote.duckdb"
    assert api.ingest([av2_inputs], local, workers=1).failed == 1
    assert api.build_features(local).built == 20
    api.predict(local, "cv", cv=True)
    api.predict(local, "tiny", checkpoint=checkpoint)
    local_logs, remote_logs = tmp_path / "local_logs.duckdb", tmp_path / "remote_logs.duckdb"
    assert api.ingest_mcap(logs, local_logs).ingested > 0

    # the command, a driver process of its own joining with --ray-address (the broken file: exit 1, as locally)
    done = run_fmae("ingest", "av2", str(av2_inputs), "--db", str(remote), "--engine", "ray",
                    "--ray-address", nodes.address, timeout_s=RUN_TIMEOUT_S)
    assert done.returncode == 1 and "20 ingested" in done.stdout, done.stderr[-3000:]
    # the rest with this process as the driver, joined once (one Ray job: the worker node's processes import
    # fmae once, where a command each would start them anew, 10 to 20 s each on the shared machine)
    with _joined(nodes.address) as ray:
        assert api.ingest_mcap(logs, remote_logs, engine="ray", ray_address=nodes.address).ingested > 0
        assert api.build_features(remote, engine="ray", ray_address=nodes.address).built == 20
        api.predict(remote, "cv", cv=True, engine="ray", ray_address=nodes.address)
        api.predict(remote, "tiny", checkpoint=checkpoint, engine="ray", ray_address=nodes.address)
        cpus, ran = _nodes_and_task_runs(ray, set(TASKS.values()))

    expected = _contents(local)
    assert len(expected["object_states"]) > 0 and len(expected["ingest_errors"]) == 1
    assert _contents(remote) == expected
    expected_logs = _contents(local_logs)
    assert len(expected_logs["object_states"]) > 0 and len(expected_logs["lane_segments"]) > 0
    assert _contents(remote_logs) == expected_logs
    features = query_rows(local, FEATURES)
    assert len(features) == 20 and query_rows(remote, FEATURES) == features
    assert _forecasts(remote, "cv") == _forecasts(local, "cv")  # the same SQL over the same rows: to the bit
    one, two = _forecasts(local, "tiny"), _forecasts(remote, "tiny")
    assert len(one) == 20 * 6 and one.keys() == two.keys()
    for key, forecast in one.items():  # float32 outputs, batched as locally: to 1e-5 m
        np.testing.assert_allclose(_flat(two[key]), _flat(forecast), rtol=0, atol=1e-5)
    runs = "select run, task, num_scenarios, num_modes from runs order by run"
    assert query_rows(remote, runs) == query_rows(local, runs)
    for db in (remote, remote_logs):
        assert_consistent(db)

    assert len(cpus) == 2, cpus  # the head (no CPU) and the worker node
    (worker,) = [node for node, count in cpus.items() if count > 0]
    assert ran == {name: {worker} for name in TASKS.values()}, (cpus, ran)
