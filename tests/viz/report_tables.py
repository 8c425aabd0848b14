"""Reading the report back: its metric tables as numbers, to compare with `fmae metrics --format json`."""

from __future__ import annotations

import json
import math
import re
from html import unescape
from html.parser import HTMLParser
from pathlib import Path

from typer.testing import CliRunner

from fmae_eval.cli import app
from fmae_eval.metrics import METRIC_COLUMNS, SLICES

# What the browser test evaluates in the page: the same structure as `metric_tables` below.
TABLES_JS = """
Array.from(document.querySelectorAll('table.metrics')).map(t => ({
  slice: t.dataset.slice,
  rows: Array.from(t.tBodies[0].rows).map(r => ({
    run: r.dataset.run, key: r.dataset.key,
    cells: Object.fromEntries(Array.from(r.querySelectorAll('td[data-metric]')).map(
      c => [c.dataset.metric, {value: c.dataset.value, text: c.querySelector('.v').textContent}]))
  }))
}))
"""


class _Tables(HTMLParser):
    """Collects every `table.metrics`: slice, and per row its run, key and metric cells."""

    def __init__(self) -> None:
        super().__init__()
        self.tables: list[dict] = []
        self._row: dict | None = None
        self._cell: dict | None = None
        self._in_value = False

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        a = dict(attrs)
        if tag == "table" and "metrics" in (a.get("class") or "").split():
            self.tables.append({"slice": a["data-slice"], "rows": []})
        elif tag == "tr" and "data-run" in a and self.tables:
            self._row = {"run": a["data-run"], "key": a["data-key"], "cells": {}}
            self.tables[-1]["rows"].append(self._row)
        elif tag == "td" and self._row is not None and "data-metric" in a:
            self._cell = {"value": a.get("data-value"), "text": ""}
            self._row["cells"][a["data-metric"]] = self._cell
        elif tag == "span" and self._cell is not None and a.get("class") == "v":
            self._in_value = True

    def handle_endtag(self, tag: str) -> None:
        if tag == "span":
            self._in_value = False
        elif tag == "td":
            self._cell = None
        elif tag == "tr":
            self._row = None

    def handle_data(self, data: str) -> None:
        if self._in_value and self._cell is not None:
            self._cell["text"] += data


def metric_tables(html: str) -> list[dict]:
    parser = _Tables()
    parser.feed(html)
    return parser.tables


def metrics_json(db: Path, runs: list[str], slice_name: str) -> list[dict]:
    args = ["metrics", "--db", str(db), "--split", slice_name, "--format", "json"]
    for run in runs:
        args += ["--run", run]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)


# DuckDB's parallel avg() adds in thread order, so the same query run twice over many scenarios can
# differ in the last bits (about 1e-15 with 25,000 scenarios; `fmae metrics` twice does too). Below
# a few thousand rows it runs on one thread and the values are identical.
SAME_QUERY_REL_TOL = 1e-12


def assert_tables_match_metrics(tables: list[dict], db: Path, runs: list[str]) -> None:
    """Every slice's table holds the rows and numbers of `fmae metrics --split SLICE --format json`:
    the full value (data-value) and the shown one (3 decimals; counts with thousands separators)."""
    by_slice = {t["slice"]: t["rows"] for t in tables}
    assert sorted(by_slice) == sorted(SLICES)
    for slice_name in SLICES:
        expected = metrics_json(db, runs, slice_name)
        rows = by_slice[slice_name]
        assert len(rows) == len(expected), slice_name
        for row, want in zip(rows, expected):
            key = "all" if slice_name == "overall" else str(want[slice_name])
            assert (row["run"], row["key"]) == (want["run"], key)
            assert int(row["cells"]["count"]["value"]) == want["count"]
            assert row["cells"]["count"]["text"] == f"{want['count']:,}"
            for metric in METRIC_COLUMNS:
                cell = row["cells"][metric]
                assert math.isclose(float(cell["value"]), want[metric], rel_tol=SAME_QUERY_REL_TOL), (slice_name, metric)
                assert cell["text"] == f"{want[metric]:.3f}", (slice_name, metric)


_PIVOT = re.compile(r'<table class="sortable pivot" data-slice="([^"]*)" data-metric="([^"]*)">(.*?)</table>', re.S)
_HEAD = re.compile(r"<th [^>]*><button [^>]*>(.*?)</button></th>", re.S)
_ROW = re.compile(r'<tr data-key="([^"]*)">(.*?)</tr>', re.S)
_COUNT = re.compile(r'<td class="num[^"]*" data-value="(\d+)" data-metric="count"><span class="v">[^<]*</span>(.*?)</td>',
                    re.S)
_CELL = re.compile(r'<td class="num( best)?" data-run="([^"]*)" data-key="([^"]*)"(?: data-value="([^"]*)")?'
                   r'(?: data-metric="([^"]*)")?><span class="v">([^<]*)</span>(.*?)</td>', re.S)
_SPREAD = re.compile(r'<span class="ci" title="95% bootstrap interval[^"]*">±([0-9.]+)</span>')
_DELTA = re.compile(r'<span class="delta (\w+)"><span title="difference to ([^"]*)">([^<]*)</span>'
                    r'(?: <span class="ci" [^>]*>\[([^,]*), ([^\]]*)\](\*?)</span>)?</span>')


_FAMILY_PIVOT = re.compile(r'<table class="sortable pivot" data-slice="([^"]*)" data-metric="([^"]*)" '
                           r'data-family="([^"]*)">(.*?)</table>', re.S)


def family_pivot_tables(html: str) -> dict[tuple[str, str, str], dict]:
    """Every pivot table of the metric families' section (report/families.py), keyed (family, slice, metric),
    each as `pivot_tables` gives it."""
    return {(family, slice_name, metric): _pivot(metric, body)
            for slice_name, metric, family, body in _FAMILY_PIVOT.findall(html)}


def pivot_tables(html: str) -> dict[tuple[str, str], dict]:
    """Every `table.pivot`, keyed (slice, metric): its heading texts, and per row (in page order) its slice
    value, count (and whether it carries †) and per run the cell: value (data-value), text, bold, ± and
    the difference (kind, baseline, text, bounds, *)."""
    return {(slice_name, metric): _pivot(metric, body) for slice_name, metric, body in _PIVOT.findall(html)}


def _pivot(metric: str, body: str) -> dict:
    """One pivot table's heading texts and rows (`pivot_tables`)."""
    head = [unescape(re.sub(r"<[^>]+>", "", h)).strip() for h in _HEAD.findall(body)]
    rows = []
    for key, row in _ROW.findall(body):
        count = _COUNT.search(row)
        assert count is not None, row
        cells = {}
        for best, run, cell_key, value, cell_metric, text, extra in _CELL.findall(row):
            assert unescape(cell_key) == unescape(key) and cell_metric in (metric, "")
            spread = _SPREAD.search(extra)
            delta = _DELTA.search(extra)
            cells[unescape(run)] = {
                "value": value or None, "text": text, "best": bool(best),
                "spread": spread.group(1) if spread else None,
                "delta": None if delta is None else {
                    "kind": delta.group(1), "baseline": unescape(delta.group(2)), "text": delta.group(3),
                    "lo": delta.group(4), "hi": delta.group(5), "sure": delta.group(6) == "*"}}
        rows.append({"key": unescape(key), "count": int(count.group(1)), "small": "†" in count.group(2),
                     "cells": cells})
    return {"head": head, "rows": rows}
