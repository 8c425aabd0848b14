"""`fmae viz ...`: every figure, for the real scenario and for synthetic data, as a valid PNG or SVG
that is not empty (the runs' colours are in it), and the errors a user can make."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread
from typer.testing import CliRunner

from fmae_eval.cli import app
from fmae_eval.viz.colors import BASELINE_COLORS, RUN_COLORS
from fmae_eval.viz.output import TRUTH_COLOR
from tests.helpers import REAL_SCENARIO_ID

runner = CliRunner()
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
SVG_NS = "{http://www.w3.org/2000/svg}"


def invoke(*args: str):
    result = runner.invoke(app, [str(a) for a in args])
    return result


def pixels_of(png: Path, hex_color: str, tolerance: float = 0.02) -> int:
    """How many pixels of the PNG have this colour."""
    image = imread(png)[..., :3]
    rgb = np.array([int(hex_color[i:i + 2], 16) / 255 for i in (1, 3, 5)])
    return int((np.abs(image - rgb).max(axis=-1) < tolerance).sum())


def assert_png(path: Path, min_side: int = 300) -> np.ndarray:
    assert path.read_bytes()[:8] == PNG_MAGIC
    image = imread(path)
    assert min(image.shape[:2]) >= min_side
    assert (image[..., :3] < 0.9).any(axis=-1).mean() > 0.01, "the figure is (almost) blank"
    return image


def assert_title_clear_of_legend(fig) -> None:
    """The figure's title and its legend do not cover each other once laid out (drawn as it is saved)."""
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    title = fig.get_suptitle() and fig._suptitle.get_window_extent(renderer)
    assert title, "the figure has no title"
    for legend in fig.legends:
        assert not title.overlaps(legend.get_window_extent(renderer)), (fig.get_suptitle(), title, legend)


def svg_text(path: Path) -> str:
    root = ET.parse(path).getroot()
    assert root.tag == f"{SVG_NS}svg"
    return " ".join(t.strip() for t in root.itertext() if t.strip())


def test_scenario_png_and_svg(any_db: tuple[Path, str], tmp_path: Path) -> None:
    db, scenario = any_db
    result = invoke("viz", "scenario", "--db", db, "--scenario", scenario, "--out", tmp_path / "s.png")
    assert result.exit_code == 0, result.output
    assert result.stdout.strip() == str(tmp_path / "s.png")
    assert_png(tmp_path / "s.png")
    assert pixels_of(tmp_path / "s.png", TRUTH_COLOR) > 50  # the ground truth is drawn
    # tiny in the first colour, cv (a constant-velocity run) in the baseline's grey
    assert pixels_of(tmp_path / "s.png", RUN_COLORS[0]) > 50 and pixels_of(tmp_path / "s.png", BASELINE_COLORS[0]) > 50

    result = invoke("viz", "scenario", "--db", db, "--scenario", scenario, "--run", "tiny", "--run", "cv",
                    "--out", tmp_path / "s.svg")
    assert result.exit_code == 0, result.output
    text = svg_text(tmp_path / "s.svg")
    assert scenario in text and "minFDE6" in text and "minADE6" in text
    assert text.index("tiny:") < text.index("cv:")  # the legend follows --run
    assert " m" in text  # the scale bar's label


def test_scenario_legend_numbers_are_the_scenario_metrics(real_db: Path, tmp_path: Path) -> None:
    from fmae_eval import api

    row = api.open(real_db).scenario_metrics("cv").row(0, named=True)
    invoke("viz", "scenario", "--db", real_db, "--scenario", REAL_SCENARIO_ID, "--run", "cv", "--out",
           tmp_path / "s.svg")
    assert f"cv: minFDE6 {row['minFDE6']:.2f} m, minADE6 {row['minADE6']:.2f} m" in svg_text(tmp_path / "s.svg")


def test_reconstruct(any_db: tuple[Path, str], pretrain_checkpoint: Path, tmp_path: Path) -> None:
    db, scenario = any_db
    out = tmp_path / "r.png"
    result = invoke("viz", "reconstruct", "--db", db, "--checkpoint", pretrain_checkpoint, "--scenario", scenario,
                    "--seed", "3", "--out", out)
    assert result.exit_code == 0, result.output
    image = assert_png(out)
    assert image.shape[1] > 2 * image.shape[0]  # three panels side by side
    from fmae_eval.viz.reconstruct import KIND_COLORS

    for color in KIND_COLORS.values():  # history, future and lane tokens, each in its colour
        assert pixels_of(out, color) > 50, color

    svg = tmp_path / "r.svg"
    assert invoke("viz", "reconstruct", "--db", db, "--checkpoint", pretrain_checkpoint, "--scenario", scenario,
                  "--seed", "3", "--out", svg).exit_code == 0
    text = svg_text(svg)
    assert "original scene" in text and "masked input" in text and "reconstruction" in text and "seed 3" in text


def test_reconstruct_refuses_a_forecasting_checkpoint(real_db: Path, tmp_path: Path) -> None:

    result = invoke("viz", "reconstruct", "--db", real_db, "--checkpoint", real_db.parent / "tiny.ckpt",
                    "--scenario", REAL_SCENARIO_ID, "--out", tmp_path / "r.png")
    assert result.exit_code == 2 and "forecast checkpoint has no decoder" in result.stderr
    assert not (tmp_path / "r.png").exists()


@pytest.mark.parametrize("split", ["city", "difficulty", "overall"])
def test_metrics_chart(any_db: tuple[Path, str], tmp_path: Path, split: str) -> None:
    db, _ = any_db
    result = invoke("viz", "metrics", "--db", db, "--run", "cv", "--run", "tiny", "--split", split,
                    "--out", tmp_path / "m.svg")
    assert result.exit_code == 0, result.output
    text = svg_text(tmp_path / "m.svg")
    assert "cv" in text and "tiny" in text and "minFDE6" in text and "MR6" in text and "n=" in text
    assert invoke("viz", "metrics", "--db", db, "--run", "cv", "--run", "tiny", "--split", split,
                  "--out", tmp_path / "m.png").exit_code == 0
    assert pixels_of(tmp_path / "m.png", RUN_COLORS[0]) > 200
    assert pixels_of(tmp_path / "m.png", BASELINE_COLORS[0]) > 200


def test_worst_sheet_and_folder(any_db: tuple[Path, str], tmp_path: Path) -> None:
    from fmae_eval import api

    db, _ = any_db
    worst = api.open(db).scenario_metrics("tiny").sort(["minFDE6", "scenario_id"], descending=[True, False])
    result = invoke("viz", "worst", "--db", db, "--run", "tiny", "-n", "3", "--out", tmp_path / "w.svg")
    assert result.exit_code == 0, result.output
    text = svg_text(tmp_path / "w.svg")
    shown = min(3, worst.height)
    for rank, scenario in enumerate(worst["scenario_id"][:shown], start=1):
        assert f"#{rank} {scenario}" in text
    result = invoke("viz", "worst", "--db", db, "--run", "tiny", "-n", "2", "--by", "minADE6", "--out",
                    tmp_path / "folder")
    assert result.exit_code == 0, result.output
    written = [Path(p) for p in result.stdout.split()]
    assert written[0] == tmp_path / "folder" / "worst.png" and len(written) == 1 + min(2, worst.height)
    for path in written:
        assert_png(path)


def test_training_curves(real_db: Path, tmp_path: Path) -> None:
    result = invoke("viz", "training", "--db", real_db, "--train-run", "tiny-train", "--train-run", "tiny-pretrain",
                    "--out", tmp_path / "t.svg")
    assert result.exit_code == 0, result.output
    text = svg_text(tmp_path / "t.svg")
    assert "tiny-train (scratch)" in text and "tiny-pretrain (pretrain)" in text and "learning rate" in text
    assert "validation minFDE6" in text
    assert invoke("viz", "training", "--db", real_db, "--train-run", "tiny-train", "--out", tmp_path / "t.png"
                  ).exit_code == 0
    assert_png(tmp_path / "t.png")


def test_errors_name_what_to_do(real_db: Path, tmp_path: Path) -> None:

    jpg = invoke("viz", "scenario", "--db", real_db, "--scenario", REAL_SCENARIO_ID, "--out", tmp_path / "s.jpg")
    assert jpg.exit_code == 2 and "use .png or .svg" in jpg.stderr
    unknown = invoke("viz", "scenario", "--db", real_db, "--scenario", "nope", "--out", tmp_path / "s.png")
    assert unknown.exit_code == 2 and "no scenario nope" in unknown.stderr
    run = invoke("viz", "metrics", "--db", real_db, "--run", "missing", "--out", tmp_path / "m.png")
    assert run.exit_code == 2 and "no run named missing" in run.stderr and "cv" in run.stderr
    training = invoke("viz", "training", "--db", real_db, "--train-run", "missing", "--out", tmp_path / "t.png")
    assert training.exit_code == 2 and "no training run named missing" in training.stderr
    before = real_db.read_bytes()
    over = invoke("viz", "metrics", "--db", real_db, "--run", "cv", "--out", real_db.with_suffix(".png"))
    assert over.exit_code == 0  # a sibling is fine
    itself = invoke("viz", "scenario", "--db", real_db, "--scenario", REAL_SCENARIO_ID, "--out", real_db)
    assert itself.exit_code == 2 and real_db.read_bytes() == before
    assert not list(tmp_path.iterdir())


def _lines_by_gid(fig) -> dict[str, tuple[object, object]]:
    return {line.get_gid(): (ax, line) for ax in fig.axes for line in ax.get_lines() if line.get_gid()}


def test_training_epochs_phases_learning_rate_and_the_cost_of_pre_training(colored_db: Path, tmp_path: Path) -> None:
    from fmae_eval.database.db import connect
    from fmae_eval.viz.charts import training_figure
    from fmae_eval.viz.data import training_history
    from tests.viz.conftest import EPOCHS

    con = connect(colored_db, read_only=True)
    try:
        histories = training_history(con, ["ft-train", "tiny-train"])
    finally:
        con.close()
    pre = histories[0].pretraining
    assert pre is not None and pre.name == "ft-pretrain"  # found from --init as given (relative)

    fig = training_figure(histories, x="epoch")
    lines = _lines_by_gid(fig)
    assert list(lines["train:tiny-train"][1].get_xdata()) == list(range(1, EPOCHS + 1))  # as the log counts
    pre_ax, ft_ax = lines["train:ft-pretrain"][0], lines["train:ft-train"][0]
    assert pre_ax is not ft_ax and lines["train:tiny-train"][0] is ft_ax  # the phases' losses apart
    assert pre_ax.get_title(loc="left").startswith("pre-training loss")
    assert ft_ax.get_title(loc="left").startswith("forecasting loss")
    lr_ax = next(ax for ax in fig.axes if ax.get_title(loc="left").startswith("learning rate"))
    fig.canvas.draw()
    ticks = [t.get_text() for t in lr_ax.get_yticklabels() if t.get_text()]
    assert ticks and not any("0.000" in t for t in ticks), ticks  # 2.5e-4..1e-3: a mantissa and ×10^k
    assert "10^" in lr_ax.yaxis.get_offset_text().get_text()

    scenarios = 6  # add_history's num_train_scenarios
    fig = training_figure(histories)  # auto: samples, since ft-train's pre-training is known
    lines = _lines_by_gid(fig)
    assert lines["train:ft-pretrain"][1].get_xdata().tolist() == [scenarios * e for e in range(1, EPOCHS + 1)]
    cost = scenarios * EPOCHS  # ft-pretrain's epochs up to its last checkpoint: all of them
    assert lines["train:ft-train"][1].get_xdata().tolist() == [cost + scenarios * e for e in range(1, EPOCHS + 1)]
    assert lines["train:tiny-train"][1].get_xdata().tolist() == [scenarios * e for e in range(1, EPOCHS + 1)]
    assert "scenarios seen" in lines["train:ft-train"][0].get_xlabel()
    fig = training_figure(histories, x="time")  # add_history's epochs take 1 s each
    assert _lines_by_gid(fig)["train:ft-train"][1].get_xdata().tolist() == [EPOCHS + e for e in range(1, EPOCHS + 1)]

    result = invoke("viz", "training", "--db", colored_db, "--train-run", "ft-train", "--x", "time",
                    "--out", tmp_path / "t.png")
    assert result.exit_code == 0, result.output
    assert_png(tmp_path / "t.png")
    wrong = invoke("viz", "training", "--db", colored_db, "--train-run", "ft-train", "--x", "steps",
                   "--out", tmp_path / "u.png")
    assert wrong.exit_code == 2 and "steps" in wrong.stderr and not (tmp_path / "u.png").exists()


def test_reconstruction_colours_each_token_kind_over_its_hidden_target(real_db: Path, pretrain_checkpoint: Path) -> None:
    from fmae_eval.database.db import connect
    from fmae_eval.features import extract_features
    from fmae_eval.models.checkpoint import load_model
    from fmae_eval.viz.reconstruct import KIND_COLORS, TOKEN_KINDS, reconstruct, reconstruction_figure, tokens

    con = connect(real_db, read_only=True)
    try:
        sample = extract_features(con, [REAL_SCENARIO_ID])[0]
    finally:
        con.close()
    model, _ = load_model(pretrain_checkpoint)
    rec = reconstruct(model, sample, seed=3)
    fig = reconstruction_figure(rec, "mae.ckpt")
    panel = fig.axes[2]  # original, masked input, reconstruction
    drawn = {c.get_gid(): c for c in panel.collections if c.get_gid()}
    assert len({KIND_COLORS[k] for k in TOKEN_KINDS}) == len(TOKEN_KINDS)
    for kind in TOKEN_KINDS:
        points, valid, hat, visible, present = tokens(rec, kind)
        hidden = [i for i in range(len(points)) if present[i] and not visible[i] and valid[i].sum() > 1]
        assert hidden, kind  # the real scenario hides some of every kind with this seed
        rebuilt, target = drawn[f"reconstructed:{kind}"], drawn[f"target:{kind}"]
        for collection in (rebuilt, target):
            assert [tuple(np.round(c, 6)) for c in collection.get_colors()[:, :3]] == [
                tuple(np.round([int(KIND_COLORS[kind][i:i + 2], 16) / 255 for i in (1, 3, 5)], 6))]
        # each hidden token's target overlaid, and its reconstruction, one polyline each
        assert len(target.get_segments()) == len(rebuilt.get_segments()) == len(hidden)
        for segment, i in zip(target.get_segments(), hidden):
            assert np.allclose(segment, points[i][valid[i]])
        for segment, i in zip(rebuilt.get_segments(), hidden):
            assert np.allclose(segment, hat[i][valid[i]])


@pytest.mark.parametrize("task", ["single-agent", "multi-agent"])
@pytest.mark.parametrize("runs", [["cv"], ["pretrain+finetune", "scratch", "cv"], ["a-long-run-name", "another-long-one",
                                                                                    "cv", "cv-ma"]])
def test_a_metrics_chart_title_never_runs_under_its_legend(task: str, runs: list[str]) -> None:
    """The overall chart with intervals has the longest title ("... (whiskers: 95 % bootstrap intervals ...)") and
    the narrowest figure: it breaks into lines, or the legend goes below the panels."""
    import pyarrow as pa

    from fmae_eval.tasks import TASKS
    from fmae_eval.viz.charts import chart_metrics, metrics_chart

    metrics = [m for m, _ in chart_metrics(TASKS[task])]
    rows = [{"run": run, "count": 8, **{k: v for m in metrics for k, v in ((m, 1.5), (f"{m}_lo", 1.2), (f"{m}_hi", 1.8))}}
            for run in runs]
    fig = metrics_chart(pa.Table.from_pylist(rows), "overall", runs, task=TASKS[task])
    assert "whiskers" in fig.get_suptitle()
    assert_title_clear_of_legend(fig)
    assert [t.get_text() for t in fig.legends[0].get_texts()] == runs
