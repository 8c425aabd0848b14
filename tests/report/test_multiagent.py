"""`fmae report` with multi-agent (joint) runs, alone and beside single-agent runs: one section per task,
each with its task's metrics (read back from the page and compared with `fmae metrics [--task multi-agent]`),
its distributions (the CDF of AvgMinFDE6 against numpy, the actors' miss rate at 2 m against ActorMR6), its
worst table ranked by AvgMinFDE6 and its drill-down scenes (every scored track's ground truth, each joint
world's paths); one colour per run across the page."""

from __future__ import annotations

import json
import math
import re
from html import unescape
from pathlib import Path

import numpy as np
from typer.testing import CliRunner

from fmae_eval import api
from fmae_eval.cli import app
from fmae_eval.database.db import connect
from fmae_eval.metrics import SLICES
from fmae_eval.report.drill import CM
from fmae_eval.tasks import MULTI_AGENT
from fmae_eval.vocabulary import metric_names
from tests.helpers import query_rows as rows
from tests.report.conftest import MA_RUNS, MA_WORLDS
from tests.report.test_finding import decode, page_data
from tests.viz.report_tables import metric_tables, metrics_json

runner = CliRunner()
SA_RUNS = ("cv", "pretrain+finetune")
TOLERANCE = 1e-9


def report(db: Path, out: Path, runs: tuple[str, ...], *extra: str) -> str:
    args = ["report", "--db", str(db), "--out", str(out), *(a for r in runs for a in ("--run", r)), *extra]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    return out.read_text(encoding="utf-8")


def task_part(html: str, task: str) -> str:
    """The page's part of one task: its `<div class="task">`, up to the next one (or the dialog)."""
    start = html.index(f'<div class="task" data-task="{task}">')
    ends = [i for i in (html.find('<div class="task" ', start + 1), html.find('<div id="lightbox"', start)) if i > 0]
    return html[start:min(ends)]


def assert_metrics_of(part: str, db: Path, runs: tuple[str, ...], task: str | None) -> None:
    """Every slice's table of `part` holds `fmae metrics [--task TASK] --split SLICE --format json`'s rows."""
    tables = {t["slice"]: t["rows"] for t in metric_tables(part)}
    assert sorted(tables) == sorted(SLICES)
    names = metric_names(task or "single-agent")
    for slice_name in SLICES:
        expected = metrics_json(db, list(runs), slice_name) if task is None else _task_metrics(db, runs, slice_name, task)
        found = tables[slice_name]
        assert len(found) == len(expected), slice_name
        for row, want in zip(found, expected):
            key = "all" if slice_name == "overall" else str(want[slice_name])
            assert (unescape(row["run"]), unescape(row["key"])) == (want["run"], key)
            assert int(row["cells"]["count"]["value"]) == want["count"]
            for metric in names:
                cell = row["cells"][metric]
                assert math.isclose(float(cell["value"]), want[metric], rel_tol=TOLERANCE, abs_tol=TOLERANCE), \
                    (slice_name, metric)
                assert cell["text"] == f"{want[metric]:.3f}"


def _task_metrics(db: Path, runs: tuple[str, ...], slice_name: str, task: str) -> list[dict]:
    args = ["metrics", "--db", str(db), "--task", task, "--split", slice_name, "--format", "json"]
    result = runner.invoke(app, [*args, *(a for r in runs for a in ("--run", r))])
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)


def test_a_mixed_report_has_a_section_per_task_with_its_numbers(mixed_db: Path, tmp_path: Path) -> None:
    html = report(mixed_db, tmp_path / "mixed.html", (*SA_RUNS, *MA_RUNS), "--worst", "2", "--sample", "1",
                  "--drill-rows", "3")
    single, multi = task_part(html, "single-agent"), task_part(html, "multi-agent")
    assert '<h2 class="task-title" id="task-single-agent">' in single
    assert '<h2 class="task-title" id="task-multi-agent">' in multi
    # each section holds its own task's numbers, over the scenarios its runs share
    assert_metrics_of(single, mixed_db, SA_RUNS, None)
    assert_metrics_of(multi, mixed_db, MA_RUNS, MULTI_AGENT)
    # each with its own roles: the constant-velocity run is each task's baseline, the other its focus
    assert "Baseline: " in multi and "<b>cv-ma</b> (by default: the constant-velocity run)" in multi
    assert "<b>worlds</b> (by default: the first run that is not the baseline)" in multi
    # the first section keeps a one-task page's ids; the multi-agent one's are prefixed
    for name in ("runs", "distributions", "training", "worst", "gallery", "slice-city"):
        assert f'<section id="{name}">' in single and f'<section id="multi-agent-{name}">' in multi
    assert 'id=worst-table' in single and 'id="multi-agent-worst-table" data-prefix="multi-agent-"' in multi

    # one colour per run across the page: every swatch of a run has its colour, and no two runs share one
    swatches = re.findall(r'<td class="run"><span class="swatch" style="background:(#[0-9a-f]{6})"></span>([^<]+)</td>',
                          html)
    colors: dict[str, set[str]] = {}
    for color, name in swatches:
        colors.setdefault(unescape(name), set()).add(color)
    assert sorted(colors) == sorted((*SA_RUNS, *MA_RUNS)) and all(len(c) == 1 for c in colors.values())
    assert len({next(iter(c)) for c in colors.values()}) == len(colors)
    data = page_data(html)
    assert [r["name"] for r in data["runs"]] == [*SA_RUNS, *MA_RUNS]
    assert {r["name"]: {r["color"]} for r in data["runs"]} == colors
    assert [(s["prefix"], s["task"], s["fde"]) for s in data["sections"]] == [
        ("", "single-agent", "minFDE6"), ("multi-agent-", "multi-agent", "AvgMinFDE6")]


def test_the_multi_agent_section_ranks_draws_and_distributes_by_its_task(mixed_db: Path, tmp_path: Path) -> None:
    html = report(mixed_db, tmp_path / "ma.html", MA_RUNS, "--worst", "2", "--sample", "2", "--drill-rows", "3")
    metrics = {r[0]: r[1:] for r in rows(
        mixed_db, "select scenario_id, AvgMinFDE6, AvgMinADE6, best_mode, missed_actors, num_tracks "
                  "from joint_scenario_metrics where run = 'worlds'")}
    # the worst table: the focus run's scenarios by AvgMinFDE6, highest first, its values in the cells
    worst = re.findall(r'<tr data-scenario="([^"]+)" data-city', html)
    assert worst == sorted(metrics, key=lambda i: (-metrics[i][0], i))
    assert "The 14 scenarios with the highest AvgMinFDE6 of run worlds" in html
    assert "<button type=\"button\">worlds AvgMinFDE6</button>" in html
    first = html[html.index(f'<tr data-scenario="{worst[0]}"'):]
    first = first[:first.index("</tr>")]
    values = [float(v) for v in re.findall(r'data-value="([^"]+)"', first)][1:]  # after the rank
    assert math.isclose(values[2], metrics[worst[0]][0], rel_tol=TOLERANCE)  # worlds' AvgMinFDE6
    assert math.isclose(values[3], metrics[worst[0]][1], rel_tol=TOLERANCE)

    # the distributions: the CDF of AvgMinFDE6 over the scenarios, and the actors' miss rate (ActorMR6 at 2 m)
    section = html[html.index('<section id="distributions">'):html.index('<section id="training">')]
    assert "CDF of per-scenario AvgMinFDE6" in section and "at 2 m it is ActorMR6" in section
    overall = {r["run"]: r for r in _task_metrics(mixed_db, MA_RUNS, "overall", MULTI_AGENT)}
    fde = np.array([m[0] for m in metrics.values()])
    row = re.search(rf'<tr data-dist="{MA_RUNS.index("worlds")}">(.*?)</tr>', section).group(1)
    median, p90, p99, *miss = (float(v) for v in re.findall(r'data-value="([^"]+)"', row))
    np.testing.assert_allclose([median, p90, p99], np.quantile(fde, [0.5, 0.9, 0.99]), rtol=TOLERANCE)
    assert math.isclose(miss[2], overall["worlds"]["ActorMR6"], abs_tol=TOLERANCE)  # MR@2 m
    actors = rows(mixed_db, "select AvgMinFDE6 from joint_scenario_metrics_by_actor where run = 'worlds'")
    fde_actors = np.array([a[0] for a in actors])
    np.testing.assert_allclose(miss, [(fde_actors > t).mean() for t in (0.5, 1.0, 2.0, 3.0, 5.0)], atol=TOLERANCE)

    # the drill-down: each embedded scene holds every scored track's truth and each world across those tracks
    data = page_data(html)
    assert list(data["scenes"]) == list(dict.fromkeys([*worst[:3], *re.findall(
        r'<figure class="card" id="scenario-([^"]+)">', html)]))
    con = connect(mixed_db, read_only=True)
    try:
        for scenario_id, scene in data["scenes"].items():
            origin = np.asarray(scene["origin"])
            truth = con.execute("select track_id, x, y from scored_ground_truth where scenario_id = ? "
                                "order by track_id", [scenario_id]).fetchall()
            assert scene["truth"] is None and len(scene["truths"]) == len(truth) >= 2
            for codes, (_, x, y) in zip(scene["truths"], truth):
                np.testing.assert_allclose(decode(codes, CM) + origin, np.column_stack([x, y]), atol=0.0051)
            assert len(scene["scored"]) == len(truth) - 1  # the other scored tracks' histories beside the focal's
            forecast = next(f for f in scene["forecasts"] if data["runs"][f["r"]]["name"] == "worlds")
            assert len(forecast["w"]) == MA_WORLDS and all(len(w) == len(truth) for w in forecast["w"])
            assert forecast["best"] == metrics[scenario_id][2]
            assert math.isclose(forecast["metrics"]["AvgMinFDE6"], metrics[scenario_id][0], abs_tol=5e-5)
            assert math.isclose(forecast["metrics"]["ActorMR6"], metrics[scenario_id][3] / metrics[scenario_id][4],
                                abs_tol=5e-5)
            stored = con.execute(
                "select mode, track_id, x, y, fde_m from joint_predictions where run = 'worlds' and scenario_id = ? "
                "order by mode, track_id", [scenario_id]).fetchall()
            for mode, track, x, y, _ in stored:
                k = [t for t, *_ in truth].index(track)
                np.testing.assert_allclose(decode(forecast["w"][mode][k], CM) + origin, np.column_stack([x, y]),
                                           atol=0.0051)
            # a world's error in the side table: its tracks' average final error, the best world the lowest
            average = [np.mean([f for m, _, _, _, f in stored if m == mode]) for mode in range(MA_WORLDS)]
            np.testing.assert_allclose(forecast["fde"], average, atol=5e-4)
            assert int(np.argmin(average)) == forecast["best"]
    finally:
        con.close()


def test_a_multi_agent_report_through_the_api(mixed_db: Path, tmp_path: Path) -> None:
    """The API's report of joint runs says how big it is, and names both sections' scenarios."""
    result = api.report(mixed_db, [*MA_RUNS, "cv"], tmp_path / "r.html", gallery_worst=1, gallery_sample=0,
                        drill_rows=1)
    html = result.out.read_text(encoding="utf-8")
    assert result.bytes == len(html.encode("utf-8")) and result.gallery == 2  # one picture per section
    assert "single-agent: 14 scored scenarios · multi-agent: 14 scored scenarios" in html
    # a section's metric buttons are its task's, the one shown its rank metric
    assert re.search(r'<button type="button" class="metric-tab" data-metric="AvgMinFDE6" aria-pressed="true">',
                     task_part(html, "multi-agent"))
