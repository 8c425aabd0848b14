"""`fmae predict --checkpoint`: the paper's Lightning checkpoint forecasts ingested scenarios."""

from __future__ import annotations

import threading
from pathlib import Path

import duckdb
import numpy as np
import pytest
import torch
from av2.datasets.motion_forecasting.eval.metrics import compute_ade, compute_fde
from typer.testing import CliRunner

from fmae_eval.cli import app
from fmae_eval.database.db import connect
from fmae_eval.features import extract_batch
from fmae_eval.features.extract import ScenarioFeatures
from fmae_eval.models.batch import collate
from fmae_eval.models.checkpoint import load_model
from fmae_eval.models.fast.fast_forecast import fast_forecaster
from fmae_eval.predict import pipeline
from fmae_eval.predict.model_runner import _map_batches, _stream_batches, local_to_world
from tests.models.helpers import lightning_checkpoint, random_state_dict

runner = CliRunner()


@pytest.fixture
def ingested(synth_dataset: Path, tmp_path: Path) -> Path:
    db = tmp_path / "p.duckdb"
    assert runner.invoke(app, ["ingest", "av2", str(synth_dataset), "--db", str(db)]).exit_code == 0
    return db


@pytest.fixture
def paper_checkpoint(tmp_path: Path) -> Path:
    path = tmp_path / "paper.ckpt"
    state = {k: v * 0.05 if v.is_floating_point() and not k.endswith("running_var") else v
             for k, v in random_state_dict("forecast", seed=3).items()}
    torch.save(lightning_checkpoint(state), path)
    return path


def test_paper_checkpoint_forecasts_in_world_frame(ingested: Path, paper_checkpoint: Path) -> None:
    result = runner.invoke(app, ["predict", "--db", str(ingested), "--checkpoint", str(paper_checkpoint),
                                 "--run", "paper", "--batch-size", "3"])
    assert result.exit_code == 0, result.output
    con = connect(ingested, read_only=True)
    kind, sha, modes, count = con.execute("select kind, checkpoint_sha256, num_modes, num_scenarios from runs").fetchall()[0]
    assert (kind, modes, count) == ("checkpoint", 6, 8) and len(sha) == 64
    sums = con.execute("select sum(probability) from predictions group by scenario_id").fetchall()
    np.testing.assert_allclose([s[0] for s in sums], 1.0, atol=1e-9)

    # the stored trajectories are the model's local outputs (its fast path, as predict runs it)
    # mapped with local @ R^T + origin
    model, _ = load_model(paper_checkpoint)
    first_two = [r[0] for r in con.execute("select scenario_id from scenarios order by 1 limit 2").fetchall()]
    features, _ = extract_batch(con, first_two)
    with torch.inference_mode():
        out = fast_forecaster(model.eval()).forecast_focal(collate([f.to_sample() for f in features]))
    _assert_stored_in_world_frame(con, "paper", features, out["y_hat"])

    # and the SQL metrics of this model's output agree with av2's functions
    truth = dict(((r[0], (np.array(r[1]), np.array(r[2]))) for r in
                  con.execute("select scenario_id, x, y from focal_ground_truth").fetchall()))
    metrics = {r[0]: r[1:] for r in con.execute(
        "select scenario_id, minADE6, minFDE6 from scenario_metrics where run = 'paper'").fetchall()}
    assert set(metrics) == set(truth)
    for scenario_id, (gx, gy) in truth.items():
        rows = con.execute("select x, y from predictions where scenario_id = ? order by mode", [scenario_id]).fetchall()
        forecasts = np.stack([np.stack([np.array(x), np.array(y)], axis=-1) for x, y in rows])
        gt = np.stack([gx, gy], axis=-1)
        fde = compute_fde(forecasts, gt)
        best = int(np.argmin(fde))
        assert metrics[scenario_id][1] == pytest.approx(fde[best], abs=1e-6)
        assert metrics[scenario_id][0] == pytest.approx(compute_ade(forecasts, gt)[best], abs=1e-6)


def _assert_stored_in_world_frame(con: duckdb.DuckDBPyConnection, run: str, features: list[ScenarioFeatures],
                                  y_hat: torch.Tensor) -> None:
    """Run `run`'s stored trajectories are the local outputs `y_hat` (B, K, 60, 2) of `features`, in that
    order, mapped with local @ R^T + origin."""
    for i, feature in enumerate(features):
        local = y_hat[i].double().numpy()
        theta = feature.theta
        rotation = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
        expected = local @ rotation.T + np.array(feature.origin_xy)
        rows = con.execute("select x, y from predictions where run = ? and scenario_id = ? order by mode",
                           [run, feature.scenario_id]).fetchall()
        stored = np.stack([np.stack([np.array(x), np.array(y)], axis=-1) for x, y in rows])
        np.testing.assert_allclose(stored, expected, atol=1e-6)


def test_local_to_world_inverts_the_convention() -> None:
    rng = np.random.default_rng(0)
    origin = rng.uniform(-5000, 5000, size=(4, 2))
    theta = rng.uniform(-np.pi, np.pi, size=4)
    world = rng.uniform(-5000, 5000, size=(4, 6, 60, 2))
    rotation = np.stack([np.stack([np.cos(theta), -np.sin(theta)], -1), np.stack([np.sin(theta), np.cos(theta)], -1)], -2)
    local = np.einsum("bmtj,bjk->bmtk", world - origin[:, None, None], rotation)  # (p - origin) @ R
    np.testing.assert_allclose(local_to_world(local, origin, theta), world, atol=1e-9)


def test_pretraining_checkpoint_is_refused(ingested: Path, tmp_path: Path) -> None:
    path = tmp_path / "mae.ckpt"
    torch.save(lightning_checkpoint(random_state_dict("pretrain")), path)
    result = runner.invoke(app, ["predict", "--db", str(ingested), "--checkpoint", str(path), "--run", "x"])
    assert result.exit_code == 2 and "cannot forecast; fine-tune it first" in result.output
    con = connect(ingested, read_only=True)
    assert con.execute("select count(*) from runs").fetchall() == [(0,)]


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_a_device_this_machine_lacks_is_one_line(ingested: Path, paper_checkpoint: Path) -> None:
    result = runner.invoke(app, ["predict", "--db", str(ingested), "--checkpoint", str(paper_checkpoint),
                                 "--run", "gpu", "--device", "cuda"])
    assert result.exit_code == 2, result.output
    lines = [line for line in result.stderr.splitlines() if line.startswith("error: ")]
    assert len(lines) == 1 and "--device cuda: no CUDA GPU is usable on this machine; use --device cpu" in lines[0]
    assert "Traceback" not in result.output
    con = connect(ingested, read_only=True)
    assert con.execute("select count(*) from runs").fetchall() == [(0,)]


def _stored(db: Path, run: str) -> np.ndarray:
    con = connect(db, read_only=True)
    rows = con.execute("select x, y from predictions where run = ? order by scenario_id, mode", [run]).fetchall()
    return np.stack([np.stack([np.array(x), np.array(y)], axis=-1) for x, y in rows])


def test_bf16_predicts_through_the_fast_path(ingested: Path, paper_checkpoint: Path) -> None:
    """`--bf16` on the CPU: the same scenarios forecast, within bfloat16 rounding of the float32 run (8
    significant bits: a few thousandths of the forecasts' extent), and not equal to it (autocast ran)."""
    for run, extra in (("fp32", []), ("bf16", ["--bf16"])):
        result = runner.invoke(app, ["predict", "--db", str(ingested), "--checkpoint", str(paper_checkpoint),
                                     "--run", run, "--batch-size", "3", "--device", "cpu", *extra])
        assert result.exit_code == 0, result.output
    fp32, bf16 = _stored(ingested, "fp32"), _stored(ingested, "bf16")
    assert fp32.shape == bf16.shape
    extent = float(np.abs(fp32 - fp32.mean(axis=(1, 2), keepdims=True)).max())  # local scale, not the world offset
    difference = float(np.abs(bf16 - fp32).max())
    assert 0.0 < difference <= 2.0**-4 * extent, (difference, extent)


def test_batches_forecast_on_threads_equal_one_thread(ingested: Path, paper_checkpoint: Path,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """With 2 torch threads the batches are forecast two at a time, one torch thread each, across
    chunks (`_stream_batches`; chunks of 3 scenarios here, so batches of 2 and 1): the same rows, in the
    same order, as with one thread, and torch's thread count is given back afterwards."""
    before = torch.get_num_threads()
    try:
        for run, threads in (("one", 1), ("two", 2)):
            torch.set_num_threads(threads)
            monkeypatch.setattr(pipeline, "FEATURE_CHUNK", 3 if threads == 2 else 256)
            result = runner.invoke(app, ["predict", "--db", str(ingested), "--checkpoint", str(paper_checkpoint),
                                         "--run", run, "--batch-size", "2"])
            assert result.exit_code == 0, result.output
            assert torch.get_num_threads() == threads
    finally:
        torch.set_num_threads(before)
    con = connect(ingested, read_only=True)
    order = "select scenario_id, track_id, mode, probability from predictions where run = ? order by scenario_id, mode"
    one, two = con.execute(order, ["one"]).fetchall(), con.execute(order, ["two"]).fetchall()
    assert [r[:3] for r in one] == [r[:3] for r in two] and len(one) == 8 * 6
    np.testing.assert_allclose([r[3] for r in one], [r[3] for r in two], atol=1e-6)
    np.testing.assert_allclose(_stored(ingested, "one"), _stored(ingested, "two"), atol=1e-5)


@pytest.mark.parametrize(("threads", "parts", "inner"), [(2, 7, 1), (4, 2, 2), (3, 1, 3)])
def test_map_batches_keeps_order_and_threads(threads: int, parts: int, inner: int) -> None:
    """S = min(threads, parts) batches at a time with threads // S torch threads each (one part: as it is);
    results in order, torch's thread count given back."""
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(threads)
        seen: list[int] = []

        def work(n: int) -> tuple[int, int]:
            seen.append(torch.get_num_threads())
            return n, n * n

        out = list(_map_batches(work, list(range(parts)), torch.device("cpu")))
        assert out == [(n, n * n) for n in range(parts)]
        assert set(seen) == {inner} and torch.get_num_threads() == threads
    finally:
        torch.set_num_threads(before)


@pytest.mark.parametrize("threads", [1, 2])
def test_stream_batches_keeps_order_and_threads(threads: int) -> None:
    """Each chunk's tag and results in order, every part worked once, one torch thread per worker (2
    threads; with 1, as it is), torch's thread count given back; a lone small chunk runs as
    `_map_batches` runs it."""
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(threads)
        seen: list[int] = []

        def work(n: int) -> int:
            seen.append(torch.get_num_threads())
            return n * n

        chunks = [("a", [0, 1, 2]), ("b", [3]), ("c", [4, 5]), ("d", [])]
        out = list(_stream_batches(work, iter(chunks), torch.device("cpu")))
        assert out == [(tag, [n * n for n in parts]) for tag, parts in chunks]
        assert sorted(seen) == [1] * 6 and torch.get_num_threads() == threads
        seen.clear()
        assert list(_stream_batches(work, iter([("e", [7])]), torch.device("cpu"))) == [("e", [49])]
        assert seen == [threads] and torch.get_num_threads() == threads
    finally:
        torch.set_num_threads(before)


def test_stream_batches_start_the_next_chunk_before_this_one_ends() -> None:
    """A thread done with its part of a chunk takes the next chunk's first part while the chunk's last
    part still runs: here chunk a's last part waits for chunk b's first to start (it would time out if
    the threads waited at a's end), and its failure reaches the caller with the pool shut down."""
    before = torch.get_num_threads()
    started_b = threading.Event()

    def work(n: str) -> str:
        if n == "b0":
            started_b.set()
        if n == "a1" and not started_b.wait(timeout=20):
            raise TimeoutError("chunk b was not started before chunk a's last part ended")
        return n.upper()

    try:
        torch.set_num_threads(2)
        chunks = iter([("a", ["a0", "a1"]), ("b", ["b0", "b1"])])
        assert list(_stream_batches(work, chunks, torch.device("cpu"))) == [("a", ["A0", "A1"]), ("b", ["B0", "B1"])]

        def fails(n: str) -> str:
            raise ValueError(f"bad part {n}")

        with pytest.raises(ValueError, match="bad part"):
            list(_stream_batches(fails, iter([("a", ["a0", "a1"])]), torch.device("cpu")))
        assert torch.get_num_threads() == 2
        assert not [t for t in threading.enumerate() if t.name.startswith("fmae-forecast")]
    finally:
        torch.set_num_threads(before)


def test_feature_reads_open_without_the_sql_objects(ingested: Path, paper_checkpoint: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """A model's chunk reads use the stored tables only, so their short connections skip defining fmae's
    macros and views (most of an open's cost); the forecasts are those of a connection that has them."""
    from fmae_eval.predict import model_runner

    extracted = model_runner.cached_or_extracted
    views_seen: list[int] = []

    def spy(con, *args, **kwargs):  # type: ignore[no-untyped-def]
        views_seen.append(con.execute("select count(*) from duckdb_views() where view_name = 'scenario_metrics' and temporary")
                          .fetchall()[0][0])
        return extracted(con, *args, **kwargs)

    monkeypatch.setattr(model_runner, "cached_or_extracted", spy)
    result = runner.invoke(app, ["predict", "--db", str(ingested), "--checkpoint", str(paper_checkpoint),
                                 "--run", "bare", "--batch-size", "3"])
    assert result.exit_code == 0, result.output
    assert views_seen and set(views_seen) == {0}
    con = connect(ingested, read_only=True)
    ids = [r[0] for r in con.execute("select scenario_id from scenarios order by 1").fetchall()]
    features, _ = extract_batch(con, ids)  # on a connection with every view
    model, _ = load_model(paper_checkpoint)
    with torch.inference_mode():
        out = fast_forecaster(model.eval()).forecast_focal(collate([f.to_sample() for f in features]))
    _assert_stored_in_world_frame(con, "bare", features, out["y_hat"])
