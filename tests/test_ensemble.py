"""`fmae ensemble`: the merging itself, the run it writes, bad input, and an ensemble of trained models."""

from __future__ import annotations

import io
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from rich.console import Console
from typer.testing import CliRunner

from fmae_eval import api
from fmae_eval.cli import app
from fmae_eval.database.db import Database
from fmae_eval.ensemble.combine import kmeans, merge, nms
from fmae_eval.exports.submission import write_submission
from fmae_eval.predict.store import RunInfo, predictions_table, write_run
from tests.consistency import assert_consistent
from tests.helpers import ingest_into

runner = CliRunner()


# the merging, on arrays

def _one(endpoints: list[tuple[float, float]], weights: list[float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    e = np.asarray(endpoints, np.float64)[None]
    w = np.asarray(weights, np.float64)[None]
    return e, w / w.sum(), np.ones(w.shape, bool)


def test_kmeans_merges_nearby_endpoints_and_sums_their_probability() -> None:
    # two groups 50 m apart: (0,0) (0.5,0) (0,0.5) and (50,0) (50.4,0); the heaviest of each stands for it
    e, w, v = _one([(0, 0), (0.5, 0), (0, 0.5), (50, 0), (50.4, 0)], [0.1, 0.3, 0.1, 0.4, 0.1])
    merged = merge("kmeans", e, w, v, modes=2)
    assert merged.keep.tolist() == [[True, True]]
    assert merged.member.tolist() == [[3, 1]]  # ordered by falling probability: 0.5 each, ties keep seed order
    np.testing.assert_allclose(merged.probability, [[0.5, 0.5]])


def test_a_cluster_takes_its_best_weighted_member_and_its_summed_probability() -> None:
    # a lone mode (0.3) and a group of three at 30 m (0.6): the far mode at 80 m joins the nearer group
    e, w, v = _one([(0, 0), (30, 0), (30.5, 0), (30, 0.5), (80, 0)], [0.3, 0.25, 0.2, 0.15, 0.1])
    merged = kmeans(e, w, v, modes=2).ordered()
    assert merged.member.tolist() == [[1, 0]]
    np.testing.assert_allclose(merged.probability, [[0.7, 0.3]])
    one = kmeans(e, w, v, modes=1)  # one mode: everything, under the heaviest member
    assert one.member.tolist() == [[0]] and one.probability[0, 0] == pytest.approx(1.0)


def test_nms_suppresses_within_the_radius_and_keeps_the_suppressed_mass() -> None:
    e, w, v = _one([(0, 0), (1.5, 0), (10, 0), (11, 0), (40, 0)], [0.3, 0.25, 0.2, 0.15, 0.1])
    merged = merge("nms", e, w, v, modes=3, radius_m=2.0)
    assert merged.member.tolist() == [[0, 2, 4]]
    np.testing.assert_allclose(merged.probability, [[0.55, 0.35, 0.1]])


def test_nms_takes_suppressed_modes_when_nothing_else_is_left() -> None:
    e, w, v = _one([(0, 0), (0.5, 0), (1.0, 0)], [0.5, 0.3, 0.2])
    merged = nms(e, w, v, modes=3, radius_m=2.0)
    assert merged.keep.all() and sorted(merged.member[0].tolist()) == [0, 1, 2]
    np.testing.assert_allclose(np.sort(merged.probability[0]), [0.2, 0.3, 0.5])


@pytest.mark.parametrize("method", ["kmeans", "nms"])
def test_all_scenarios_at_once_equals_one_at_a_time(method: str) -> None:
    rng = np.random.default_rng(3)
    num, pooled = 40, 18
    endpoints = rng.normal(scale=4.0, size=(num, pooled, 2))
    weights = rng.dirichlet(np.ones(pooled), size=num)
    valid = rng.random((num, pooled)) > 0.2
    valid[0, 3:] = False  # a scenario with fewer valid modes than output modes
    weights = np.where(valid, weights, 0.0)
    weights /= weights.sum(axis=1, keepdims=True)
    together = merge(method, endpoints, weights, valid, modes=6)
    for s in range(num):
        alone = merge(method, endpoints[s:s + 1], weights[s:s + 1], valid[s:s + 1], modes=6)
        assert (alone.member == together.member[s:s + 1]).all() and (alone.keep == together.keep[s:s + 1]).all()
        np.testing.assert_array_equal(alone.probability, together.probability[s:s + 1])
    assert together.keep.sum(axis=1)[0] == 3 and together.keep.sum(axis=1).max() == 6
    np.testing.assert_allclose(together.probability.sum(axis=1), 1.0, atol=1e-12)
    assert valid[np.arange(num)[:, None], together.member][together.keep].all()  # padding never stands for a mode


def test_the_command_line_offers_the_merging_methods_and_defaults() -> None:
    from fmae_eval.commands import ensemble as command
    from fmae_eval.ensemble import combine as merging

    assert tuple(m.value for m in command.Method) == merging.METHODS
    assert (command.DEFAULT_RADIUS_M, command.DEFAULT_ITERATIONS) == (merging.DEFAULT_RADIUS_M,
                                                                      merging.DEFAULT_ITERATIONS)


# the run it writes, on a database of synthetic scenarios

@pytest.fixture(scope="module")
def _template(synthetic_datasets, tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = synthetic_datasets(flat=(8, 61))
    db = ingest_into(tmp_path_factory.mktemp("ensemble") / "fmae.duckdb", root)
    with Database(db).writer() as con:
        truth = con.sql("select scenario_id, track_id, x, y from focal_ground_truth order by scenario_id").fetchnumpy()
        ids, tracks = list(truth["scenario_id"]), list(truth["track_id"])
        gt = np.stack([np.stack(truth["x"]), np.stack(truth["y"])], -1)
        for r, seed in enumerate((1, 2, 3)):
            rng = np.random.default_rng(seed)
            noise = rng.normal(scale=1.5, size=(len(ids), 6, 60, 2)).cumsum(axis=2) * 0.3
            write_run(con, RunInfo(f"r{r}", "submission"),
                      predictions_table(ids, tracks, gt[:, None] + noise, rng.dirichlet(np.ones(6), size=len(ids))))
            if r == 0:  # a run lacking the last two scenarios
                write_run(con, RunInfo("partial", "submission"),
                          predictions_table(ids[:-2], tracks[:-2], gt[:-2, None] + noise[:-2],
                                            np.full((len(ids) - 2, 6), 1 / 6)))
                write_run(con, RunInfo("tail", "submission"),  # only those two
                          predictions_table(ids[-2:], tracks[-2:], gt[-2:, None] + noise[-2:], np.full((2, 6), 1 / 6)))
    assert runner.invoke(app, ["predict", "--db", str(db), "--run", "cv", "--model", "cv"]).exit_code == 0
    return db


@pytest.fixture
def db(_template: Path, tmp_path: Path) -> Path:
    path = tmp_path / "fmae.duckdb"
    shutil.copyfile(_template, path)
    return path


def _rows(db: Path, sql: str, params: dict | None = None) -> list[tuple]:
    with Database(db).reader() as con:
        return con.execute(sql, params or {}).fetchall()


def _invoke(db: Path, *args: str):
    return runner.invoke(app, ["ensemble", "--db", str(db), *args])


@pytest.mark.parametrize("method", ["kmeans", "nms"])
def test_an_ensemble_of_one_run_is_that_run(db: Path, method: str) -> None:
    result = _invoke(db, "--run", "r0", "--out-run", "e", "--method", method)
    assert result.exit_code == 0, result.output
    pairs = _rows(db, """
        select o.scenario_id, o.mode, o.probability, e.probability, e.track_id = o.track_id
        from predictions o join predictions e on e.scenario_id = o.scenario_id and e.x = o.x and e.y = o.y
        where o.run = 'r0' and e.run = 'e'""")
    total = _rows(db, "select count(*) from predictions where run = 'r0'")[0][0]
    assert len(pairs) == total == _rows(db, "select count(*) from predictions where run = 'e'")[0][0]
    assert all(abs(p_run - p_ens) <= 1e-9 and same_track for _, _, p_run, p_ens, same_track in pairs)


@pytest.mark.parametrize("modes", [6, 3])
def test_the_ensemble_is_an_ordinary_run(db: Path, modes: int, tmp_path: Path) -> None:
    result = _invoke(db, "--run", "r0", "--run", "r1", "--run", "r2", "--out-run", "e", "--modes", str(modes))
    assert result.exit_code == 0, result.output
    assert "run e: 8 scenarios, ensemble of 3 runs" in result.stdout
    per_scenario = _rows(db, "select count(*), sum(probability), max(mode) from predictions where run = 'e' "
                             "group by scenario_id")
    assert len(per_scenario) == 8
    assert all(count <= modes and abs(total - 1.0) < 1e-9 and top == count - 1 for count, total, top in per_scenario)
    assert max(count for count, _, _ in per_scenario) == modes  # 18 pooled modes: every output mode is used
    kind, num_modes, config = _rows(db, "select kind, num_modes, model_config from runs where run = 'e'")[0]
    recorded = json.loads(config)["ensemble"]
    assert kind == "ensemble" and num_modes == modes
    assert [m["run"] for m in recorded["members"]] == ["r0", "r1", "r2"] and recorded["method"] == "kmeans"
    assert recorded["radius_m"] == 2.0 and recorded["iterations"] == 10 and recorded["modes"] == modes
    # modes come by falling probability; scored, exported and checked like any run
    ordered = _rows(db, "select bool_and(probability <= prev) from (select probability, lag(probability, 1, 2.0) "
                        "over (partition by scenario_id order by mode) as prev from predictions where run = 'e')")
    assert ordered == [(True,)]
    ws = api.open(db)
    assert ws.metrics(["e", "r0"])["count"].to_list() == [8, 8]
    assert set(ws.metrics("e", by="city")["city"].to_list())
    with Database(db).reader() as con:
        assert write_submission(con, "e", tmp_path / "e.parquet") == 8
    assert_consistent(db)


def test_weights_set_each_runs_share_of_the_probability(db: Path) -> None:
    # r0 moved 200 m away: its modes never share a cluster with r1's, so its share is its weight's
    with Database(db).writer() as con:
        con.execute("insert into runs select * replace ('far' as run) from runs where run = 'r0'")
        con.execute("insert into predictions select * replace ('far' as run, list_transform(x, lambda v: v + 200) as x, "
                    "null as ade_m, null as fde_m) from predictions where run = 'r0'")
    result = _invoke(db, "--run", "far", "--run", "r1", "--weight", "3", "--weight", "1", "--out-run", "e")
    assert result.exit_code == 0, result.output
    shares = _rows(db, """
        select sum(e.probability) filter (where f.run is not null), count(distinct e.scenario_id)
        from predictions e left join predictions f on f.run = 'far' and f.scenario_id = e.scenario_id and f.x = e.x
        where e.run = 'e' group by e.scenario_id""")
    assert all(share == pytest.approx(0.75) for share, _ in shares) and len(shares) == 8


def test_huge_weights_whose_sum_overflows_keep_their_ratio(db: Path) -> None:
    """Issue 22 #20: weights of 1e308 summed to inf, every mode's weight became 0 and the ensemble
    blamed "all scenarios rejected"; only the ratio matters, so 3e307 : 1e307 is 3 : 1."""
    assert _invoke(db, "--run", "r0", "--run", "r1", "--weight", "3", "--weight", "1", "--out-run", "small").exit_code == 0
    result = _invoke(db, "--run", "r0", "--run", "r1", "--weight", "1.5e308", "--weight", "5e307", "--out-run", "huge")
    assert result.exit_code == 0, result.output
    differ = _rows(db, "select count(*) from (select scenario_id, mode, probability, x, y from predictions where run = "
                       "'small' except select scenario_id, mode, probability, x, y from predictions where run = 'huge')")
    assert differ == [(0,)] and _rows(db, "select num_scenarios from runs where run = 'huge'") == [(8,)]
    tiny = _invoke(db, "--run", "r0", "--run", "r1", "--weight", "1e308", "--weight", "1e-300", "--out-run", "tiny")
    assert tiny.exit_code == 2 and "beyond what a double holds" in tiny.stderr, tiny.output
    assert_consistent(db)


def test_the_python_api_writes_the_same_run(db: Path) -> None:
    ws = api.open(db)
    result = ws.ensemble(["r0", "r1"], "by_api", method="nms", modes=4, weights=[2.0, 1.0])
    assert result.write.scenarios == 8 and result.left_out == 0 and result.pooled_modes == 12
    assert set(result.seconds) == {"read", "merge", "store"}
    assert _invoke(db, "--run", "r0", "--run", "r1", "--out-run", "by_cli", "--method", "nms", "--modes", "4",
                   "--weight", "2", "--weight", "1").exit_code == 0
    differ = _rows(db, "select count(*) from (select scenario_id, mode, probability, x, y from predictions where run = "
                       "'by_api' except select scenario_id, mode, probability, x, y from predictions where run = 'by_cli')")
    assert differ == [(0,)] and ws.runs().filter(ws.runs()["run"] == "by_api")["kind"].to_list() == ["ensemble"]


def test_runs_over_different_scenarios_are_refused_unless_intersect(db: Path) -> None:
    missing = sorted(r[0] for r in _rows(db, "select scenario_id from predictions where run = 'r1' except "
                                             "select scenario_id from predictions where run = 'partial'"))
    result = _invoke(db, "--run", "r1", "--run", "partial", "--out-run", "e")
    assert result.exit_code == 2
    line = result.stderr.strip()
    assert len(line.splitlines()) == 1 and "partial lacks 2" in line and all(s in line for s in missing)
    assert "--intersect" in line and "r1 lacks" not in line
    assert _rows(db, "select count(*) from runs where run = 'e'") == [(0,)]
    result = _invoke(db, "--run", "r1", "--run", "partial", "--out-run", "e", "--intersect")
    assert result.exit_code == 0, result.output
    assert "2 scenario(s) not covered by every run were left out" in result.stderr
    covered = {r[0] for r in _rows(db, "select distinct scenario_id from predictions where run = 'e'")}
    assert len(covered) == 6 and not covered & set(missing)
    assert json.loads(_rows(db, "select model_config from runs where run = 'e'")[0][0])["ensemble"][
        "scenarios_left_out"] == 2


def test_runs_with_no_scenario_in_common_are_refused_even_with_intersect(db: Path) -> None:
    result = _invoke(db, "--run", "partial", "--run", "tail", "--out-run", "e", "--intersect")
    assert result.exit_code == 2
    assert result.stderr.strip() == "error: runs partial, tail have no scenario in common; nothing to ensemble"
    assert _rows(db, "select count(*) from runs where run = 'e'") == [(0,)]


def _multi_agent(db: Path) -> None:
    result = runner.invoke(app, ["predict", "--db", str(db), "--run", "joint", "--model", "cv", "--task", "multi-agent"])
    assert result.exit_code == 0, result.output


@pytest.mark.parametrize(
    ("args", "prepare", "message"),
    [
        (["--run", "r0", "--run", "nope", "--out-run", "e"], None, "no run named nope in the database; runs: cv, "),
        (["--run", "r0", "--run", "cv", "--out-run", "e"], None,
         "run cv has 1 mode per scenario, fewer than --modes 6; leave it out or pass --modes 1"),
        (["--run", "r0", "--run", "r1", "--out-run", "r1", "--replace"], None,
         "--out-run r1 is also a member (--run); give the ensemble a new name"),
        (["--run", "r0", "--run", "r1", "--out-run", "cv"], None,
         "run cv already exists; pass --replace to replace it, or choose another --out-run"),
        (["--run", "r0", "--run", "joint", "--out-run", "e"], _multi_agent,
         "run joint is a multi-agent run; ensembles merge single-agent (focal track) runs only"),
        (["--run", "r0", "--run", "r0", "--out-run", "e"], None, "--run r0 given more than once"),
        (["--run", "r0", "--run", "r1", "--weight", "2", "--out-run", "e"], None,
         "1 --weight for 2 --run; give one weight per run"),
        (["--run", "r0", "--run", "r1", "--weight", "2", "--weight", "0", "--out-run", "e"], None,
         "--weight 0: weights must be positive and finite"),
    ],
    ids=["unknown-run", "fewer-modes", "out-is-member", "out-exists", "multi-agent", "repeated", "weights-count",
         "weight-zero"],
)
def test_bad_input_is_one_line_and_writes_nothing(db: Path, args: list[str], prepare, message: str) -> None:
    if prepare is not None:
        prepare(db)
    before = _rows(db, "select run, created_at from runs order by run")
    result = _invoke(db, *args)
    assert result.exit_code == 2, result.output
    line = result.stderr.strip()
    assert len(line.splitlines()) == 1 and line.startswith("error: ") and message in line, line
    assert _rows(db, "select run, created_at from runs order by run") == before
    assert_consistent(db)


def test_replace_replaces_an_existing_run(db: Path) -> None:
    assert _invoke(db, "--run", "r0", "--run", "r1", "--out-run", "e").exit_code == 0
    result = _invoke(db, "--run", "r0", "--run", "r1", "--run", "r2", "--out-run", "e", "--replace")
    assert result.exit_code == 0, result.output
    config = json.loads(_rows(db, "select model_config from runs where run = 'e'")[0][0])
    assert [m["run"] for m in config["ensemble"]["members"]] == ["r0", "r1", "r2"]
    assert_consistent(db)


def test_cv_runs_ensemble_with_one_mode(db: Path) -> None:
    with Database(db).writer() as con:
        con.execute("insert into runs select * replace ('cv2' as run) from runs where run = 'cv'")
        con.execute("insert into predictions select * replace ('cv2' as run, list_transform(x, lambda v: v + 1) as x) "
                    "from predictions where run = 'cv'")
    result = _invoke(db, "--run", "cv", "--run", "cv2", "--out-run", "e", "--modes", "1")
    assert result.exit_code == 0, result.output
    # the two constant-velocity endpoints are 1 m apart: one cluster, probability 1, the first run's trajectory
    assert _rows(db, "select count(*), min(probability), max(mode) from predictions where run = 'e'") == [(8, 1.0, 0)]
    same = _rows(db, "select count(*) from predictions e join predictions c using (scenario_id, x) "
                     "where e.run = 'e' and c.run = 'cv'")
    assert same == [(8,)]


# an ensemble of trained models

TRAIN_SCENARIOS, VAL_SCENARIOS, EPOCHS, LR = 32, 16, 6, 5e-3  # see the note in the test


@pytest.mark.slow
def test_an_ensemble_of_three_seeds_beats_the_mean_of_its_members(synthetic_datasets, tmp_path: Path) -> None:
    """Three tiny scratch models (seeds 0, 1, 2) on the same synthetic scenarios, scored on held-out ones.

    At this budget (32 training scenarios, 6 epochs at lr 5e-3) the ensemble's minFDE6 and
    brier-minFDE6 are below the mean of its members' (about 33.1 and 33.5 against 34.4 m). With
    fewer scenarios or epochs the models are near-identical and over-confident, and the
    ensemble's split probability can cost it the brier comparison.
    """
    from tests.trainers.helpers import tiny_config
    from trainers.config import Recipe
    from trainers.training import train

    root = synthetic_datasets(train=(TRAIN_SCENARIOS, 41), val=(VAL_SCENARIOS, 42))
    db = ingest_into(tmp_path / "fmae.duckdb", root, features=True)
    quiet = Console(file=io.StringIO())
    members = []
    for seed in range(3):
        out = tmp_path / f"seed{seed}"
        config = tiny_config(db, out, epochs=EPOCHS, seed=seed,
                             recipe=Recipe(epochs=EPOCHS, batch_size=8, warmup_epochs=1, lr=LR))
        train(config, console=quiet)
        api.predict(db, f"seed{seed}", checkpoint=out / "best.ckpt", split="val", console=quiet)
        members.append(f"seed{seed}")
    for method in ("kmeans", "nms"):
        written = api.ensemble(db, members, method, method=method)
        assert written.write.scenarios == VAL_SCENARIOS
    table = api.open(db).metrics([*members, "kmeans", "nms"])
    scores = {row["run"]: row for row in table.to_dicts()}
    print({run: (round(row["minFDE6"], 3), round(row["brier_minFDE6"], 3)) for run, row in scores.items()})
    for metric in ("minFDE6", "brier_minFDE6"):
        mean = np.mean([scores[m][metric] for m in members])
        for method in ("kmeans", "nms"):
            assert scores[method][metric] < mean, (method, metric, scores)
    assert_consistent(db)
