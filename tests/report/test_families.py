"""The metric families beyond the leaderboard in `fmae report --metrics ...` and `fmae viz metrics --metrics ...`
(issue 25): the report's family tables hold the numbers of `fmae metrics --metrics ... --format json` on the same
database (to 1e-9), with their intervals where the metric has one and their differences to the baseline; a family
the runs' task does not score is left out of them with a note; the figure's bars are the metric values. The page
in headless Chromium: a family's metric button switches that family's tables and no other; its screenshot is
saved (to FMAE_SCREENSHOT_DIR too, when set)."""

from __future__ import annotations

import json
import math
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from fmae_eval import api
from fmae_eval.api.figures import metrics_figure
from fmae_eval.cli import app
from fmae_eval.database.db import Database
from fmae_eval.intervals import has_interval
from fmae_eval.metrics import SLICES
from fmae_eval.report.collect import ReportConfig
from fmae_eval.report.families import collect_families, family_metrics, restrict
from fmae_eval.tasks import MULTI_AGENT, SINGLE_AGENT
from fmae_eval.vocabulary import MetricChoice, task_metrics
from tests.viz.browser import Browser, find_chromium
from tests.viz.report_tables import family_pivot_tables

RUNS = ["cv", "scratch", "pretrain+finetune"]  # cv is the baseline: the constant-velocity run
FAMILIES = "horizons,brier,drivable,calibration,overlap,map"
OPTIONS = ["--metrics", FAMILIES, "--k", "1,6", "--horizons", "3", "--miss-threshold", "1.5"]
CHOICE = MetricChoice.from_options(FAMILIES.split(","), [1, 6], [3.0], 1.5)
TOLERANCE = 1e-9

runner = CliRunner()


def _runs(runs: list[str]) -> list[str]:
    return [a for r in runs for a in ("--run", r)]


@pytest.fixture(scope="module")
def family_report(finding_db: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """The report of the finding database's three runs with every single-agent family (and a small gallery)."""
    out = tmp_path_factory.mktemp("families") / "report.html"
    result = runner.invoke(app, ["report", "--db", str(finding_db), "--out", str(out), *_runs(RUNS),
                                 "--worst", "2", "--sample", "2", "--drill-rows", "4", *OPTIONS])
    assert result.exit_code == 0, result.output
    return out, out.read_text(encoding="utf-8")


def _metrics_json(db: Path, slice_name: str) -> list[dict]:
    result = runner.invoke(app, ["metrics", "--db", str(db), *_runs(RUNS), "--by", slice_name, "--format", "json",
                                 *OPTIONS])
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)


def _close(shown: str | None, want: float | None) -> bool:
    if want is None or (isinstance(want, float) and math.isnan(want)):
        return shown is None
    return shown is not None and math.isclose(float(shown), want, rel_tol=TOLERANCE, abs_tol=TOLERANCE)


def test_report_family_tables_equal_fmae_metrics(family_report: tuple[Path, str], finding_db: Path) -> None:
    _, html = family_report
    tables = family_pivot_tables(html)
    metrics = {family: family_metrics(CHOICE, family, SINGLE_AGENT) for family in FAMILIES.split(",")}
    assert {(f, s, m.name) for f, ms in metrics.items() for s in SLICES for m in ms} == set(tables)
    compared = with_interval = without_interval = 0
    for slice_name in SLICES:
        expected = _metrics_json(finding_db, slice_name)
        key = (lambda r: "all") if slice_name == "overall" else (lambda r, s=slice_name: str(r[s]))
        by = {(key(r), r["run"]): r for r in expected}
        for family, chosen in metrics.items():
            for metric in chosen:
                name = metric.name
                table = tables[(family, slice_name, name)]
                assert [r["key"] for r in table["rows"]] == list(dict.fromkeys(key(r) for r in expected))
                for row in table["rows"]:
                    assert row["count"] == by[(row["key"], "cv")]["count"]
                    for run in RUNS:
                        want, cell = by[(row["key"], run)], row["cells"][run]
                        assert _close(cell["value"], want[name]), (family, slice_name, name, run)
                        compared += 1
                        if has_interval(metric) and want[f"{name}_lo"] is not None:
                            with_interval += 1
                            assert cell["spread"] == f"{(want[f'{name}_hi'] - want[f'{name}_lo']) / 2:.3f}"
                        else:
                            without_interval += not has_interval(metric)
                            assert cell["spread"] is None, (family, slice_name, name, run)
                        if run == "cv" or want[name] is None:
                            assert cell["delta"] is None
                            continue
                        base = by[(row["key"], "cv")][name]
                        delta = want[f"{name}_diff"] if has_interval(metric) else want[name] - base
                        assert cell["delta"]["baseline"] == "cv" and cell["delta"]["text"] == f"{delta:+.3f}"
                        if not has_interval(metric):  # a plain difference is never coloured
                            assert cell["delta"]["kind"] in ("same", "unsure") and cell["delta"]["lo"] is None
                    # the best of a row in bold, by the metric's direction (mAP: the highest; drivable_known: none)
                    values = {run: float(c["value"]) for run, c in row["cells"].items() if c["value"] is not None}
                    bold = {run for run, c in row["cells"].items() if c["best"]}
                    if metric.better and len(values) > 1:
                        best = (max if metric.better == "higher" else min)(values.values())
                        assert bold == {run for run, v in values.items() if v == best}, (name, row["key"])
                    else:
                        assert bold == set(), (name, row["key"])
    assert compared > 1000 and with_interval and without_interval  # ECE and mAP have none


def test_report_family_section_is_self_contained_and_draws_reliability(family_report: tuple[Path, str]) -> None:
    _, html = family_report
    section = html[html.index('<section id="families">'):]
    assert '<a href="#families">Metric families</a>' in html
    assert "--metrics horizons,brier,drivable,calibration,overlap,map --k 1,6 --horizons 3 --miss-threshold 1.5" \
        in section
    # the calibration family's two reliability diagrams, inline SVG in the runs' colours, each run's curve
    for right in ("best", "hit"):
        start = section.index(f'<figure class="reliability" data-right="{right}">')
        figure = section[start:section.index("</figure>", start)]
        assert "<svg" in figure and "<img" not in figure and "http://" not in figure.replace(
            'xmlns="http://www.w3.org/2000/svg"', "").replace('xmlns:xlink="http://www.w3.org/1999/xlink"', "")
        for run in RUNS:
            assert f'id="reliability-single-agent-{right}-run:{run}' in figure
    assert "right = FDE within 1.5 m" in section
    assert "src=\"http" not in html and "href=\"http" not in html


def test_a_family_the_task_does_not_score_is_left_out_with_a_note(finding_db: Path, tmp_path: Path) -> None:
    out = tmp_path / "report.html"
    result = runner.invoke(app, ["report", "--db", str(finding_db), "--out", str(out), *_runs(["cv", "scratch"]),
                                 "--worst", "1", "--sample", "0", "--drill-rows", "0",
                                 "--metrics", "calibration,collisions"])
    assert result.exit_code == 0, result.output
    note = "the collisions family scores multi-agent runs only: left out of the single-agent runs (cv, scratch)"
    assert f"note: {note}" in result.stderr and "Traceback" not in result.output
    html = out.read_text(encoding="utf-8")
    assert f'<p class="note left-out">{note[:1].upper() + note[1:]}.</p>' in html
    families = {family for family, _, _ in family_pivot_tables(html)}
    assert families == {"calibration"}

    # only families of another task: the note, no family table, the leaderboard's tables as before
    result = runner.invoke(app, ["report", "--db", str(finding_db), "--out", str(out), *_runs(["cv", "scratch"]),
                                 "--worst", "1", "--sample", "0", "--drill-rows", "0", "--metrics", "collisions"])
    assert result.exit_code == 0, result.output
    html = out.read_text(encoding="utf-8")
    assert family_pivot_tables(html) == {} and "No family chosen scores the single-agent task" in html
    assert 'data-metric="minFDE6"' in html


def test_families_of_each_task_of_the_runs(finding_db: Path, tmp_path: Path) -> None:
    """The families are collected per task of the runs (the runs table's): a multi-agent run gets collisions and
    calibration, and the single-agent families are left out of it with a note."""
    db = tmp_path / "fmae.duckdb"
    shutil.copy(finding_db, db)
    api.predict(db, "cv-ma", cv=True, task=MULTI_AGENT)
    choice = MetricChoice.from_options(["calibration", "overlap", "collisions"], None, None, None)
    assert choice is not None
    config = ReportConfig(runs=("cv", "cv-ma"), choice=choice)
    with Database(db).reader() as con:
        families = collect_families(con, config, "cv", str(db))
    assert families is not None
    single, multi = families.tasks
    assert (single.task.name, single.runs, multi.task.name, multi.runs) == (SINGLE_AGENT, ("cv",), MULTI_AGENT,
                                                                            ("cv-ma",))
    assert [f.name for f in single.families] == ["calibration", "overlap"] and single.left_out == ("collisions",)
    assert [f.name for f in multi.families] == ["calibration", "collisions"] and multi.left_out == ("overlap",)
    assert "actor_type" in multi.skipped and "actor_type" not in multi.slices
    assert families.notes() == [
        "note: the collisions family scores multi-agent runs only: left out of the single-agent runs (cv)",
        "note: the overlap family scores single-agent runs only: left out of the multi-agent runs (cv-ma)",
        "note: the multi-agent runs' families are per scenario: not cut by actor_type (the leaderboard's tables are)"]
    scores = api.metrics(db, ["cv-ma"], task=MULTI_AGENT, families=["calibration", "collisions"])
    row = scores.table.to_pylist()[0]
    overall = multi.tables["overall"].to_pylist()[0]
    for name in ("ECE_best", "ECE_hit", "ActorCR6"):
        assert math.isclose(overall[name], row[name], rel_tol=TOLERANCE, abs_tol=TOLERANCE)
    assert restrict(choice, MULTI_AGENT)[1] == ("overlap",)


@pytest.mark.parametrize("options, message", [
    (["--metrics", "nope"], "error: --metrics 'nope': choose from"),
    (["--metrics", "horizons", "--k", "9"], "error: --k 9: give distinct K values from 1 to 6"),
    (["--horizons", "7"], "error: --horizons 7: give seconds of the future"),
    (["--k", "one"], "error: --k 'one': give comma-separated numbers"),
])
def test_report_refuses_bad_family_options_in_one_line(finding_db: Path, tmp_path: Path, options: list[str],
                                                        message: str) -> None:
    out = tmp_path / "report.html"
    result = runner.invoke(app, ["report", "--db", str(finding_db), "--out", str(out), *_runs(["cv"]), *options])
    assert result.exit_code == 2, result.output
    assert result.stderr.strip().startswith(message) and len(result.stderr.strip().splitlines()) == 1, result.stderr
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_viz_metrics_draws_the_families_values(finding_db: Path, tmp_path: Path) -> None:
    families, k, horizons = ["leaderboard", "horizons", "calibration", "map"], [1, 6], [3.0]
    fig = metrics_figure(finding_db, RUNS, by="city", families=families, k=k, horizons=horizons)
    scores = api.metrics(finding_db, RUNS, by="city", families=families, k=k, horizons=horizons)
    rows = scores.table.to_pylist()
    cities = list(dict.fromkeys(r["city"] for r in rows))
    by = {(r["run"], r["city"]): r for r in rows}
    panels = {ax.get_gid(): ax for ax in fig.axes if ax.get_gid()}
    choice = MetricChoice.from_options(families, k, horizons, None)
    assert choice is not None
    others = choice.metrics(SINGLE_AGENT)[len(task_metrics(SINGLE_AGENT)):]  # after the leaderboard's
    drawn = ["minADE6", "minFDE6", "MR6", *(m.name for m in others)]
    assert list(panels) == [f"metric:{name}" for name in drawn]
    for metric in others:
        ax = panels[f"metric:{metric.name}"]
        containers = {c.patches[0].get_gid(): c for c in ax.containers if hasattr(c, "patches")}
        assert list(containers) == [f"run:{run}" for run in RUNS]
        for run in RUNS:
            heights = [p.get_height() for p in containers[f"run:{run}"].patches]
            want = [by[(run, city)][metric.name] for city in cities]
            assert np.allclose(heights, want, rtol=0, atol=TOLERANCE), (metric.name, run)
            # whiskers where the metric has a bootstrap interval (horizons), none for ECE and mAP
            assert (containers[f"run:{run}"].errorbar is not None) == has_interval(metric), metric.name

    out = tmp_path / "families.svg"
    result = runner.invoke(app, ["viz", "metrics", "--db", str(finding_db), *_runs(RUNS), "--by", "city",
                                 "--out", str(out), "--metrics", "horizons,map", "--k", "6", "--horizons", "3"])
    assert result.exit_code == 0, result.output
    svg = out.read_text()
    assert 'id="metric:minFDE6@3s"' in svg and 'id="metric:mAP@6s"' in svg and 'id="metric:MR6"' not in svg

    # a family of another task: the one-line refusal of `fmae metrics`, no file
    refused = tmp_path / "refused.svg"
    result = runner.invoke(app, ["viz", "metrics", "--db", str(finding_db), *_runs(RUNS), "--out", str(refused),
                                 "--metrics", "collisions"])
    assert result.exit_code == 2 and not refused.exists()
    assert result.stderr.startswith("error: --metrics collisions: the collisions family is of the multi-agent task")


@pytest.mark.slow  # a headless Chromium subprocess
def test_family_tabs_in_chromium(family_report: tuple[Path, str], tmp_path: Path) -> None:
    chromium = find_chromium()
    if chromium is None:
        pytest.skip("headless Chromium not found: install Debian's package (`apt-get install chromium`)")
    page, _ = family_report
    shown = """(group) => Array.from(document.querySelectorAll('.pivot-view')).filter(v => !v.hidden
        && (v.dataset.group || '') === group).map(v => v.dataset.metric)"""
    with Browser(chromium, width=1400, height=1000) as browser:
        browser.open(page)
        leaderboard = browser.evaluate(f"({shown})('')")
        horizons = browser.evaluate(f"({shown})('single-agent:horizons')")
        assert set(horizons) == {"minADE1@3s"} and len(horizons) == len(SLICES)
        browser.click('.metric-tab[data-group="single-agent:horizons"][data-metric="MR6@3s_1.5m"]')
        assert set(browser.evaluate(f"({shown})('single-agent:horizons')")) == {"MR6@3s_1.5m"}
        assert browser.evaluate(f"({shown})('')") == leaderboard  # the slices' tables did not switch
        assert set(browser.evaluate(f"({shown})('single-agent:map')")) == {"mAP@3s"}
        browser.click('.metric-tab:not([data-group])[data-metric="MR6"]')  # and the slices' tabs leave families be
        assert set(browser.evaluate(f"({shown})('')")) == {"MR6"}
        assert set(browser.evaluate(f"({shown})('single-agent:horizons')")) == {"MR6@3s_1.5m"}
        browser.evaluate("document.querySelector('details.family-slice[data-slice=\"city\"]').open = true")
        report = browser.page_report()
        assert report.errors == [] and all(url.startswith(("file:", "data:", "about:")) for url in report.requests)
        top = browser.evaluate("document.querySelector('#families').getBoundingClientRect().top + window.scrollY")
        browser.evaluate(f"window.scrollTo(0, {top})")
        shot = browser.screenshot(tmp_path / "families.png", full_page=False)
    assert shot.stat().st_size > 10_000
    if os.environ.get("FMAE_SCREENSHOT_DIR"):
        keep = Path(os.environ["FMAE_SCREENSHOT_DIR"])
        keep.mkdir(parents=True, exist_ok=True)
        shutil.copy(shot, keep / shot.name)
