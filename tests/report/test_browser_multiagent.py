"""A report of single-agent and multi-agent runs as a reader uses it, in headless Chromium: real clicks on a
multi-agent thumbnail (the drill-down opens with that scenario's id, each joint world drawn across every scored
track in the run's colour, every scored track's ground truth above them, the toggles of that section's runs
alone), on a run's toggle (its colour leaves the drawn scene), on a metric button of one section (the other
section's tables stay as they were) and keys typed into the multi-agent section's filter. Screenshots of the
mixed page (its top and the multi-agent section's) and of an open multi-agent drill-down are saved (to FMAE_SCREENSHOT_DIR too, when set)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread
from typer.testing import CliRunner

from fmae_eval.cli import app
from fmae_eval.metrics import SLICES
from tests.helpers import query_rows as rows
from tests.report.conftest import MA_RUNS, MA_WORLDS
from tests.report.test_browser import _keep, chromium, count, crop, type_text  # noqa: F401 (chromium: a fixture)
from tests.viz import browser as browser_client
from tests.viz.browser import Browser
from tests.viz.test_figures import pixels_of

RUNS = ["cv", "pretrain+finetune", *MA_RUNS]
WIDTH = 1400
PREFIX = "multi-agent-"
SLOW_MACHINE_TIMEOUT_S = 300.0


@pytest.mark.slow  # a headless Chromium subprocess
def test_a_mixed_report_in_chromium(chromium: str, mixed_db: Path, tmp_path: Path,  # noqa: F811
                                    monkeypatch: pytest.MonkeyPatch) -> None:
    # the page holds two parts' pictures and scenes: on a loaded shared machine its load and the first
    # calls take longer than the browser client's one minute
    monkeypatch.setattr(browser_client, "TIMEOUT_S", SLOW_MACHINE_TIMEOUT_S)
    page = tmp_path / "mixed.html"
    args = ["report", "--db", str(mixed_db), "--out", str(page), *(a for r in RUNS for a in ("--run", r)),
            "--worst", "3", "--sample", "2", "--drill-rows", "4"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    worlds = str(RUNS.index("worlds"))
    with Browser(chromium, width=WIDTH, height=1000) as browser:
        browser.open(page)
        # the page's top and the multi-agent section's (viewport shots: the whole page is some 18,000 pixels tall)
        whole = browser.screenshot(tmp_path / "mixed-page.png", full_page=False)
        browser.evaluate("document.getElementById('task-multi-agent').scrollIntoView()")
        section = browser.screenshot(tmp_path / "mixed-multi-agent.png", full_page=False)

        # a metric button of the multi-agent section: its tables switch, the single-agent section's stay
        shown = """Array.from(document.querySelectorAll('.task')).map(t => Array.from(t.querySelectorAll('.pivot-view'))
            .filter(v => !v.hidden).map(v => v.dataset.metric))"""
        before_tab = browser.evaluate(shown)
        browser.click(f"#{PREFIX}slice-city .metric-tab[data-metric='ActorMR6']")
        after_tab = browser.evaluate(shown)

        # a multi-agent thumbnail: its drill-down, each world across every scored track, the truth on top
        sid = browser.evaluate(f"document.querySelector('#{PREFIX}gallery .card code.sid').textContent")
        browser.click(f"#{PREFIX}gallery .gallery .card:nth-child(1) .layers img")
        opened = browser.evaluate("[document.getElementById('lightbox').hidden, "
                                  "document.getElementById('drill-id').textContent]")
        drawn = browser.evaluate("""(() => {
            const svg = document.querySelector('#drill-scene svg');
            const world = svg.querySelector('g');
            const order = Array.from(world.children).map(c => c.getAttribute('class') || c.tagName);
            return {runs: Array.from(svg.querySelectorAll('g.run')).map(g => [g.dataset.run, g.querySelectorAll('path.mode').length]),
                    last: order[order.length - 1], truths: svg.querySelectorAll('g.truth polygon').length,
                    histories: svg.querySelectorAll('path.history').length,
                    metrics: Array.from(document.querySelectorAll('#drill-side .drill-metrics thead th')).map(h => h.textContent),
                    toggles: Array.from(document.querySelectorAll('.drill .run-toggles label')).filter(l => !l.hidden)
                        .map(l => l.textContent)};
        })()""")
        drill = browser.screenshot(tmp_path / "mixed-drill.png", full_page=False)
        box = browser.evaluate("(() => { const r = document.querySelector('#drill-scene svg').getBoundingClientRect(); "
                               "return [r.left, r.top, r.right, r.bottom].map(Math.round); })()")

        # a toggle: the worlds run's paths leave the drill-down, its gallery layers and its distribution lines
        visible = {where: f"{where}[data-run='{worlds}']" for where in
                   ("#drill-scene g.run", ".card img.layer", "svg.dist path")}
        shown_before = {w: count(browser, s) for w, s in visible.items()}
        browser.click(f".drill .run-toggle[data-run='{worlds}']")
        shown_after = {w: count(browser, s) for w, s in visible.items()}
        toggled = browser.screenshot(tmp_path / "mixed-drill-toggled.png", full_page=False)
        browser.click("#drill-close")

        # the multi-agent section's filter: part of the id of its last row that opens a scene (--drill-rows and
        # the gallery's) leaves that row alone there, not elsewhere
        ids = (f"Array.from(document.getElementById('{PREFIX}worst-table').tBodies[0].rows)"
               ".filter(r => r.classList.contains('drill-row')).map(r => r.dataset.scenario)")
        target = browser.evaluate(ids)[-1]
        type_text(browser, f"#{PREFIX}worst-id", target[:8])
        filtered = browser.evaluate(f"""Array.from(document.getElementById('{PREFIX}worst-table').tBodies[0].rows)
            .filter(r => !r.hidden).map(r => r.dataset.scenario)""")
        single_rows = browser.evaluate("Array.from(document.getElementById('worst-table').tBodies[0].rows)"
                                       ".filter(r => !r.hidden).length")
        browser.click(f"#{PREFIX}worst-table tbody tr:not([hidden]) td:nth-child(3)")
        row_opened = browser.evaluate("document.getElementById('drill-id').textContent")
        seen = browser.page_report()

    assert seen.errors == []
    assert [u for u in seen.requests if not u.startswith("data:")] == [page.resolve().as_uri()]  # no network
    slices = len(SLICES)
    assert before_tab == [["minFDE6"] * slices, ["AvgMinFDE6"] * slices]  # each section its own rank metric
    assert after_tab == [["minFDE6"] * slices, ["ActorMR6"] * slices]

    tracks = rows(mixed_db, "select count(*) from scored_ground_truth where scenario_id = ?", [sid])[0][0]
    assert opened == [False, sid] and tracks >= 2
    assert sorted(drawn["runs"]) == [[str(RUNS.index("cv-ma")), tracks], [worlds, MA_WORLDS * tracks]]
    assert drawn["last"] == "truth" and drawn["truths"] == tracks and drawn["histories"] == tracks
    assert drawn["metrics"][1:] == ["AvgMinADE6", "AvgMinFDE6", "ActorMR6", "AvgBrierMinFDE6"]
    assert drawn["toggles"] == list(MA_RUNS)  # the dialog's toggles: the multi-agent section's runs
    assert shown_before == {"#drill-scene g.run": 1, ".card img.layer": 5, "svg.dist path": 2}
    assert shown_after == {"#drill-scene g.run": 0, ".card img.layer": 0, "svg.dist path": 0}
    assert filtered == [target] and single_rows > 1 and row_opened == target

    # the pictures: the worlds run's colour is in the drawn scene, and gone once toggled; the ground truth stays
    color = next(r["color"] for r in json.loads(
        page.read_text(encoding="utf-8").split("const FMAE_DATA = ", 1)[1].split(";\n", 1)[0])["runs"]
        if r["name"] == "worlds")
    scene, scene_toggled = (crop(shot, box, tmp_path / f"ma-scene-{i}.png") for i, shot in enumerate((drill, toggled)))
    assert pixels_of(scene, color, 0.02) > 10 and pixels_of(scene_toggled, color, 0.02) == 0
    assert pixels_of(scene_toggled, "#d62728", 0.02) > 50
    for shot in (whole, section, drill, toggled):
        image = imread(shot)
        assert image.shape[1] == WIDTH and np.asarray(image).std() > 0.01
        _keep(shot)
