"""`fmae viz scenario|worst|metrics|training` with multi-agent (joint) runs, the task read from the runs
table: each joint world one group of lines across every scored track in a colour of its own, its
probability in the legend, the best world marked, every scored track's ground truth above the forecasts;
worst scenarios by AvgMinFDE6; the multi-agent metric bars; the multi-agent validation curves.

The database is real: synthetic scenarios ingested, the constant-velocity baselines of both tasks, a
six-world joint run around the ground truth (the multi-agent tests' writer) and a tiny multi-agent model
trained for two epochs by `fmae train scratch --task multi-agent` and predicted from.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from matplotlib.collections import LineCollection, PathCollection
from typer.testing import CliRunner

from fmae_eval import api
from fmae_eval.cli import app
from fmae_eval.database.db import Database, connect
from fmae_eval.tasks import MULTI_AGENT, TASKS
from fmae_eval.viz.charts import metrics_chart, training_figure
from fmae_eval.viz.colors import WORLD_COLORS
from fmae_eval.viz.data import load_scene, training_history
from fmae_eval.viz.output import TRUTH_COLOR
from fmae_eval.viz.scenes import scenario_figure
from tests.helpers import query_rows as rows
from tests.multiagent.helpers import noisy_worlds, scored_scenes, write_joint_run
from tests.viz.conftest import add_history
from tests.viz.test_figures import assert_png, assert_title_clear_of_legend, pixels_of, svg_text

runner = CliRunner()
WORLDS = 6
TRAIN_EPOCHS = 2


def invoke(*args: object):
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def ma_db(synth_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Runs cv (single-agent), cv-ma (multi-agent constant velocity), worlds (six joint worlds around the
    ground truth), ma (a tiny multi-agent model, from training run ma-train) and training run sa-train
    (single-agent epochs, as the figure tests record them)."""
    folder = tmp_path_factory.mktemp("viz_multiagent")
    db = folder / "ma.duckdb"
    api.ingest([synth_dataset], db)
    api.predict(db, "cv", cv=True)
    api.predict(db, "cv-ma", cv=True, task=MULTI_AGENT)
    con = connect(db)
    try:
        scenes = scored_scenes(con)
        write_joint_run(con, "worlds", scenes, noisy_worlds(scenes, seed=3, modes=WORLDS))
    finally:
        con.close()
    out = folder / "ma-train"
    trained = invoke("train", "scratch", "--db", db, "--out", out, "--task", MULTI_AGENT, "--size", "tiny",
                     "--epochs", TRAIN_EPOCHS, "--batch-size", 4, "--warmup-epochs", 0)
    assert trained.exit_code == 0, trained.output
    assert invoke("predict", "--db", db, "--checkpoint", out / "best.ckpt", "--run", "ma").exit_code == 0
    add_history(db, "sa-train", "scratch", None)
    return db


def _scenario(db: Path) -> str:
    """The scored scenario with the most scored tracks (ties: the lowest id)."""
    return rows(db, "select scenario_id from joint_scenario_metrics where run = 'worlds' "
                    "order by num_tracks desc, scenario_id limit 1")[0][0]


def _scene_figure(db: Path, scenario: str, runs: list[str]):
    with Database(db).reader() as con:
        scene = load_scene(con, scenario, runs)  # the task: the runs', from the runs table
    return scene, scenario_figure(scene, runs)


def _legend_texts(panel) -> list[str]:
    return [t.get_text() for legend in panel.legends for t in legend.get_texts()]


def test_a_joint_scene_draws_each_world_across_every_scored_track(ma_db: Path) -> None:
    scenario = _scenario(ma_db)
    scene, fig = _scene_figure(ma_db, scenario, ["worlds", "cv-ma"])
    assert scene.task is TASKS[MULTI_AGENT]
    truth = {t: np.column_stack([x, y]) for t, x, y in rows(
        ma_db, "select track_id, x, y from scored_ground_truth where scenario_id = ?", [scenario])}
    assert len(truth) >= 3
    best, fde, ade = rows(ma_db, "select best_mode, AvgMinFDE6, AvgMinADE6 from joint_scenario_metrics "
                                 "where run = 'worlds' and scenario_id = ?", [scenario])[0]
    probability = dict(rows(ma_db, "select mode, any_value(probability) from joint_predictions where run = 'worlds' "
                                   "and scenario_id = ? group by mode", [scenario]))
    assert len(probability) == WORLDS

    panels = fig.subfigs
    assert len(panels) == 2  # one panel per run, the run named in its title
    ax = panels[0].axes[0]
    assert ax.get_title(loc="left") == (f"worlds: AvgMinFDE6 {fde:.2f} m, AvgMinADE6 {ade:.2f} m "
                                        f"({WORLDS} joint worlds)")
    worlds = {c.get_gid(): c for c in ax.collections if isinstance(c, LineCollection)
              and (c.get_gid() or "").startswith("world:")}
    assert sorted(worlds) == [f"world:worlds:{k}" for k in range(WORLDS)]  # one line group per world
    for k, group in worlds.items():
        world = int(k.rsplit(":", 1)[1])
        assert len(group.get_segments()) == len(truth)  # across every scored track
        assert {tuple(np.round(c[:3], 4)) for c in group.get_colors()} == {
            tuple(np.round(int(WORLD_COLORS[world][i:i + 2], 16) / 255, 4) for i in (1, 3, 5))}
    widths = {k: float(c.get_linewidths()[0]) for k, c in worlds.items()}
    assert widths[f"world:worlds:{best}"] > max(w for k, w in widths.items() if k != f"world:worlds:{best}")
    assert [c.get_gid() for c in ax.collections if isinstance(c, PathCollection)
            and (c.get_gid() or "").startswith("best:")] == [f"best:worlds:{best}"]

    # the legend: each world's probability, the most probable first, the best world named with its AvgMinFDE6
    texts = [t for t in _legend_texts(panels[0]) if t.startswith("world ")]
    ordered = sorted(probability, key=lambda k: (-probability[k], k))
    assert [t.split(":")[0] for t in texts] == [f"world {k}" for k in ordered]
    for k, text in zip(ordered, texts):
        assert text.startswith(f"world {k}: p = {probability[k]:.2f}")
        assert (", the best" in text) == (k == best)
    assert f"world {best}: p = {probability[best]:.2f}, the best (AvgMinFDE6 {fde:.2f} m)" in texts

    # every scored track's ground truth, drawn above every forecast
    truths = [line for line in ax.lines if line.get_gid() == "truth"]
    assert len(truths) == len(truth)
    drawn = sorted(np.column_stack(line.get_data()).tolist() for line in truths)
    assert drawn == sorted(t.tolist() for t in truth.values())
    assert min(line.get_zorder() for line in truths) > max(c.get_zorder() for c in worlds.values())
    assert "ground truth of every scored track (6 s), drawn above the forecasts" in _legend_texts(panels[0])

    # the constant-velocity run's one world in the other panel, the best of one
    other = panels[1].axes[0]
    assert [c.get_gid() for c in other.collections if isinstance(c, LineCollection)
            and (c.get_gid() or "").startswith("world:")] == ["world:cv-ma:0"]
    assert any(t.startswith("world 0: p = 1.00, the best") for t in _legend_texts(panels[1]))


def test_viz_scenario_of_a_joint_run_needs_no_task(ma_db: Path, tmp_path: Path) -> None:
    scenario = _scenario(ma_db)
    result = invoke("viz", "scenario", "--db", ma_db, "--scenario", scenario, "--run", "worlds", "--run", "ma",
                    "--out", tmp_path / "s.png")
    assert result.exit_code == 0, result.output
    assert_png(tmp_path / "s.png")
    assert pixels_of(tmp_path / "s.png", TRUTH_COLOR) > 200
    assert sum(pixels_of(tmp_path / "s.png", c) > 20 for c in WORLD_COLORS[:WORLDS]) >= 4
    result = invoke("viz", "scenario", "--db", ma_db, "--scenario", scenario, "--run", "worlds",
                    "--out", tmp_path / "s.svg")
    assert result.exit_code == 0, result.output
    text = svg_text(tmp_path / "s.svg")
    assert "AvgMinFDE6" in text and "the best" in text and "p = " in text and scenario in text


def test_without_runs_the_scene_takes_the_joint_runs_when_no_single_agent_run_covers_it(
        ma_db: Path, tmp_path: Path) -> None:
    db = tmp_path / "copy.duckdb"
    shutil.copy(ma_db, db)
    scenario = _scenario(db)
    figure = api.viz_scenario(db, scenario, tmp_path / "a.png")
    assert figure.runs == ("cv",)  # the single-agent runs first, as before
    con = connect(db)
    try:
        con.execute("delete from predictions")
        con.execute("delete from runs where run = 'cv'")
    finally:
        con.close()
    figure = api.viz_scenario(db, scenario, tmp_path / "b.png")
    assert figure.runs == ("cv-ma", "worlds", "ma") and figure.without == ()


def test_runs_of_two_tasks_are_refused_in_one_line(ma_db: Path, tmp_path: Path) -> None:
    scenario = _scenario(ma_db)
    for command in (["scenario", "--scenario", scenario], ["metrics"]):
        result = invoke("viz", *command, "--db", ma_db, "--run", "worlds", "--run", "cv", "--out", tmp_path / "x.png")
        assert result.exit_code == 2, result.output
        assert "runs worlds (multi-agent) and cv (single-agent) are of different tasks" in result.stderr
        assert len(result.stderr.strip().splitlines()) == 1 and "Traceback" not in result.output
    assert not list(tmp_path.iterdir())


def test_worst_joint_scenarios_rank_by_avg_min_fde(ma_db: Path, tmp_path: Path) -> None:
    expected = rows(ma_db, "select scenario_id, AvgMinFDE6 from joint_scenario_metrics where run = 'worlds' "
                           "order by AvgMinFDE6 desc, scenario_id limit 3")
    result = invoke("viz", "worst", "--db", ma_db, "--run", "worlds", "-n", 3, "--out", tmp_path / "w.svg")
    assert result.exit_code == 0, result.output
    text = svg_text(tmp_path / "w.svg")
    assert "the 3 worst scenarios of run worlds by AvgMinFDE6" in text
    at = [text.index(f"#{rank} {scenario}") for rank, (scenario, _) in enumerate(expected, start=1)]
    assert at == sorted(at)
    for _, value in expected:
        assert f"AvgMinFDE6 {value:.2f}" in text
    assert "joint worlds: one colour each" in text

    # ActorMR6 per scenario: its missed actors over its actors
    by_mr = rows(ma_db, "select scenario_id, missed_actors / num_tracks from joint_scenario_metrics "
                        "where run = 'worlds' order by 2 desc, scenario_id limit 2")
    result = invoke("viz", "worst", "--db", ma_db, "--run", "worlds", "-n", 2, "--by", "ActorMR6",
                    "--out", tmp_path / "mr.svg")
    assert result.exit_code == 0, result.output
    text = svg_text(tmp_path / "mr.svg")
    for rank, (scenario, value) in enumerate(by_mr, start=1):
        assert f"#{rank} {scenario}" in text and f"ActorMR6 {value:.2f}" in text

    result = invoke("viz", "worst", "--db", ma_db, "--run", "worlds", "--by", "minFDE6", "--out", tmp_path / "x.png")
    assert result.exit_code == 2 and "run worlds is a multi-agent run; choose one of AvgMinADE6" in result.stderr
    folder = invoke("viz", "worst", "--db", ma_db, "--run", "ma", "-n", 2, "--out", tmp_path / "folder")
    assert folder.exit_code == 0, folder.output
    for path in [Path(p) for p in folder.stdout.split()]:
        assert_png(path)


@pytest.mark.parametrize("split", ["city", "difficulty", "overall"])
def test_multi_agent_metric_bars_are_the_multi_agent_metrics(ma_db: Path, split: str) -> None:
    runs = ["worlds", "cv-ma"]
    table = api.metrics(ma_db, runs, by=split, task=MULTI_AGENT).table
    fig = metrics_chart(table, split, runs, task=TASKS[MULTI_AGENT])
    assert_title_clear_of_legend(fig)
    titles = [ax.get_title(loc="left").replace("\n", " ") for ax in fig.axes]
    assert titles == ["AvgMinADE6 (m)", "AvgMinFDE6 (m)", "ActorMR6 (share of actors with FDE > 2 m)"]
    for ax, metric in zip(fig.axes, ("AvgMinADE6", "AvgMinFDE6", "ActorMR6")):
        for run in runs:
            heights = [p.get_height() for p in ax.patches if p.get_gid() == f"run:{run}"]
            values = [r[metric] for r in table.to_pylist() if r["run"] == run]
            assert len(heights) == len(values) > 0
            np.testing.assert_allclose(heights, values, rtol=1e-12)


@pytest.mark.parametrize("split", ["city", "source,city"])
def test_viz_metrics_of_multi_agent_runs(ma_db: Path, tmp_path: Path, split: str) -> None:
    result = invoke("viz", "metrics", "--db", ma_db, "--run", "worlds", "--run", "cv-ma", "--by", split,
                    "--out", tmp_path / "m.svg")
    assert result.exit_code == 0, result.output
    text = svg_text(tmp_path / "m.svg")
    assert "multi-agent metrics by" in text and "AvgMinFDE6 (m)" in text and "ActorMR6" in text and "n=" in text
    assert "minFDE6 (m)" not in text.replace("AvgMinFDE6 (m)", "")
    assert invoke("viz", "metrics", "--db", ma_db, "--run", "ma", "--out", tmp_path / "m.png").exit_code == 0
    assert_png(tmp_path / "m.png")


def test_training_curves_of_a_multi_agent_run(ma_db: Path, tmp_path: Path) -> None:
    epochs = rows(ma_db, "select epoch, val_terms['AvgMinADE6'], val_terms['AvgMinFDE6'], val_terms['ActorMR6'], "
                         "is_best from train_epochs where run_name = 'ma-train' order by epoch")
    assert len(epochs) == TRAIN_EPOCHS
    (best_epoch,) = rows(ma_db, "select best_epoch from train_runs where name = 'ma-train'")[0]
    with Database(ma_db).reader() as con:
        histories = training_history(con, ["ma-train", "sa-train"])
    assert histories[0].task is TASKS[MULTI_AGENT]
    fig = training_figure(histories)
    axes = {ax.get_title(loc="left"): ax for ax in fig.axes if ax.get_title(loc="left")}
    fde_ax = axes["validation AvgMinFDE6 (solid), AvgMinADE6 (dotted), m"]
    mr_ax = axes["validation ActorMR6"]
    assert "validation minFDE6 (solid), minADE6 (dotted), m" in axes and "validation MR6" in axes  # sa-train's own
    x = [e + 1 for e, *_ in epochs]
    fde_lines = [np.asarray(line.get_ydata(), dtype=float) for line in fde_ax.lines
                 if list(line.get_xdata()) == x]
    np.testing.assert_allclose(fde_lines[0], [e[2] for e in epochs])  # AvgMinFDE6, solid
    np.testing.assert_allclose(fde_lines[1], [e[1] for e in epochs])  # AvgMinADE6, dotted
    assert fde_ax.lines[1].get_linestyle() == ":"
    np.testing.assert_allclose(mr_ax.lines[0].get_ydata(), [e[3] for e in epochs])
    stars = [c for c in fde_ax.collections if isinstance(c, PathCollection) and len(c.get_offsets())]
    star = [tuple(c.get_offsets()[0]) for c in stars if c.get_sizes()[0] == 90]
    assert star == [(best_epoch + 1, pytest.approx(epochs[best_epoch][2]))]

    result = invoke("viz", "training", "--db", ma_db, "--train-run", "ma-train", "--out", tmp_path / "t.svg")
    assert result.exit_code == 0, result.output
    text = svg_text(tmp_path / "t.svg")
    assert "validation AvgMinFDE6" in text and "validation ActorMR6" in text and "ma-train (scratch)" in text
