"""Drivable-area compliance (issue 25 item 4): drivable areas ingested into their own table, the per-mode
flag written with each forecast and kept fresh, and the drivable family of `fmae metrics` against a NumPy
reference written from the definition (ray casting, one point at a time), independent of the SQL."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from typer.testing import CliRunner

from fmae_eval import scoring
from fmae_eval.check import check_database
from fmae_eval.cli import app
from fmae_eval.database.db import connect
from fmae_eval.geometry import points_in_polygons, ring_edges
from fmae_eval.metrics import compute_intervals, compute_metrics
from fmae_eval.predict.store import RunInfo, predictions_table, write_run
from fmae_eval.vocabulary import MetricChoice
from tests.helpers import REAL_SCENARIO_ID
from tests.metrics.helpers import CITIES, add_scenario

runner = CliRunner()
TOL = 1e-9
CHOICE = MetricChoice(families=("drivable",), ks=(1, 3, 6))

# a 20 m x 20 m square with a 4 m x 4 m square hole in the middle
SQUARE = (np.array([0.0, 20.0, 20.0, 0.0]), np.array([0.0, 0.0, 20.0, 20.0]))
HOLE = (np.array([8.0, 12.0, 12.0, 8.0]), np.array([8.0, 8.0, 12.0, 12.0]))


def reference_inside(x: float, y: float, polygons: list[list[tuple[np.ndarray, np.ndarray]]]) -> bool:
    """Whether (x, y) is in the union of `polygons` (each a list of rings, the first its exterior), the
    boundary included: the even-odd rule, crossing by crossing, and the distance to each edge."""
    for rings in polygons:
        crossings = 0
        for rx, ry in rings:
            for i in range(len(rx)):
                x1, y1, x2, y2 = rx[i], ry[i], rx[(i + 1) % len(rx)], ry[(i + 1) % len(rx)]
                # on the edge
                length2 = (x2 - x1) ** 2 + (y2 - y1) ** 2
                t = 0.0 if length2 == 0 else min(1.0, max(0.0, ((x - x1) * (x2 - x1) + (y - y1) * (y2 - y1)) / length2))
                if (x1 + t * (x2 - x1) - x) ** 2 + (y1 + t * (y2 - y1) - y) ** 2 <= 1e-12:
                    return True
                if (y1 > y) != (y2 > y) and x < x1 + (y - y1) * (x2 - x1) / (y2 - y1):
                    crossings += 1
        if crossings % 2:
            return True
    return False


def reference_leaves(forecast: np.ndarray, polygons) -> bool:
    """Whether a (60, 2) forecast has a position outside the drivable area."""
    return any(not reference_inside(float(px), float(py), polygons) for px, py in forecast)


def add_areas(con, scenario_id: str, polygons) -> None:
    """drivable_areas rows of hand-made polygons (each a list of rings, the first its exterior)."""
    for i, rings in enumerate(polygons):
        (x, y), holes = rings[0], rings[1:]
        con.execute("insert into drivable_areas values (?, ?, ?, ?, ?, ?, ?)",
                    [scenario_id, i, i, x.tolist(), y.tolist(), [h[0].tolist() for h in holes],
                     [h[1].tolist() for h in holes]])


def line(start, end) -> np.ndarray:
    """60 positions from `start` to `end`, evenly spaced."""
    t = np.linspace(0.0, 1.0, 60)[:, None]
    return np.asarray(start, float) * (1 - t) + np.asarray(end, float) * t


def test_points_in_polygons_agrees_with_the_reference() -> None:
    rng = np.random.default_rng(3)
    angles = np.sort(rng.uniform(0, 2 * np.pi, 40))
    radius = rng.uniform(5, 15, 40)
    star = (60 + radius * np.cos(angles), 10 + radius * np.sin(angles))
    polygons = [[SQUARE, HOLE], [star], [(np.array([30.0, 40, 35]), np.array([0.0, 0, 8]))]]
    px, py = rng.uniform(-10, 80, 3000), rng.uniform(-10, 30, 3000)
    px[:4], py[:4] = [10, 0, 20, 8], [10, 5, 20, 10]  # in the hole, on edges, on a hole's edge
    rings = [r for p in polygons for r in p]
    starts = np.cumsum([0] + [sum(len(r[0]) for r in p) for p in polygons[:-1]])
    got = points_in_polygons(px, py, ring_edges(rings), starts)
    expected = np.array([reference_inside(a, b, polygons) for a, b in zip(px, py)])
    assert (got == expected).all()
    assert got[:4].tolist() == [False, True, True, True]


@pytest.mark.parametrize("pairs_per_pass", [50, 4_000_000])
def test_drivable_flags_agree_with_the_reference(monkeypatch: pytest.MonkeyPatch, pairs_per_pass: int) -> None:
    """`drivable_flags` on several scenarios at once (their polygons differ; one has none, one has areas
    and no forecast), with points on vertices, on horizontal edges and in holes, in one pass and in
    many (their crossing parities added): each row as the one-point-at-a-time reference has it."""
    monkeypatch.setattr(scoring, "PAIRS_PER_PASS", pairs_per_pass)
    rng = np.random.default_rng(11)
    triangle = (np.array([30.0, 40, 35]), np.array([0.0, 0, 8]))
    scenes: dict[str, list] = {"none": []}
    for k in range(5):
        angles = np.sort(rng.uniform(0, 2 * np.pi, 30))
        radius = rng.uniform(4, 12, 30)
        star = (50 + k + radius * np.cos(angles), 10 + radius * np.sin(angles))
        scenes[f"s{k}"] = [[SQUARE, HOLE], [star]] + ([[triangle]] if k % 2 else [])
    rows: list[tuple[str, np.ndarray]] = []
    for sid in scenes:
        for _ in range(6):
            start, end = rng.uniform([-5, -5], [70, 25], (2, 2))
            rows.append((sid, line(start, end)))
        rows.append((sid, np.tile([[10.0, 10.0]], (60, 1))))  # in the hole
        rows.append((sid, np.column_stack([np.linspace(1, 19, 60), np.full(60, 20.0)])))  # on the top edge
        rows.append((sid, np.column_stack([np.full(60, 35.0), np.linspace(0, 8, 60)])))  # triangle's vertex y's
    forecasts = pa.table({"scenario_id": [r[0] for r in rows], "x": [r[1][:, 0].tolist() for r in rows],
                          "y": [r[1][:, 1].tolist() for r in rows]})
    area_rows = [(sid, rings) for sid, polygons in [*scenes.items(), ("unused", [[SQUARE]])] for rings in polygons]
    areas = pa.table({"scenario_id": [a[0] for a in area_rows],
                      "x": [a[1][0][0].tolist() for a in area_rows], "y": [a[1][0][1].tolist() for a in area_rows],
                      "holes_x": [[h[0].tolist() for h in a[1][1:]] for a in area_rows],
                      "holes_y": [[h[1].tolist() for h in a[1][1:]] for a in area_rows]})
    flags = scoring.drivable_flags(forecasts, areas)
    expected = [np.nan if not scenes[sid] else float(reference_leaves(f, scenes[sid])) for sid, f in rows]
    np.testing.assert_array_equal(flags, expected)
    assert 0 < np.nansum(flags) < len(rows) - 9


def test_hand_cases_across_the_hole_along_the_edge_and_outside(metrics_db) -> None:
    cases = {
        "across_hole": line((2, 10), (18, 10)),  # straight through the hole: leaves
        "along_edge": line((0, 0), (20, 0)),  # on the boundary all along: stays
        "outside": line((25, 5), (30, 5)),  # never on the area: leaves
        "inside": line((2, 2), (6, 2)),  # in the area, away from the hole: stays
    }
    for sid in cases:
        add_scenario(metrics_db, sid, np.zeros((60, 2)), focal="f")
        add_areas(metrics_db, sid, [[SQUARE, HOLE]])
    ids = list(cases)
    forecasts = np.stack([cases[s] for s in ids])[:, None]
    write_run(metrics_db, RunInfo("r", "submission"), predictions_table(ids, ["f"] * 4, forecasts, np.ones((4, 1))))
    flags = dict(metrics_db.execute("select scenario_id, leaves_drivable from predictions").fetchall())
    assert flags == {"across_hole": True, "along_edge": False, "outside": True, "inside": False}
    for sid, forecast in cases.items():
        assert flags[sid] == reference_leaves(forecast, [[SQUARE, HOLE]])
    row = compute_metrics(metrics_db, ["r"], choice=MetricChoice(families=("drivable",), ks=(1,))).to_pylist()[0]
    assert row["offroad1"] == pytest.approx(0.5) and row["drivable_known"] == 1.0


def test_family_agrees_with_the_numpy_reference_per_slice(metrics_db) -> None:
    rng = np.random.default_rng(7)
    n, modes = 24, 6
    polygons = [[SQUARE, HOLE], [(np.array([20.0, 40, 40, 20]), np.array([0.0, 0, 6, 6]))]]
    forecasts = np.empty((n, modes, 60, 2))
    probabilities = rng.dirichlet(np.ones(modes), size=n)
    probabilities[0] = 1 / modes  # ties: the lower mode first
    known = np.ones(n, dtype=bool)
    types = ["vehicle"] * n
    for i in range(n):
        for m in range(modes):
            start = rng.uniform(1, 19, 2)
            forecasts[i, m] = line(start, start + rng.normal(0, 8, 2))
        sid = f"s{i}"
        if i % 5 == 4:
            known[i] = False  # no drivable area: unknown
        if i % 7 == 6:
            types[i] = "pedestrian"  # not vehicle-like: unknown
        add_scenario(metrics_db, sid, np.zeros((60, 2)), city=CITIES[i % 3], focal="f", object_type=types[i])
        if known[i]:
            add_areas(metrics_db, sid, polygons)
    ids = [f"s{i}" for i in range(n)]
    write_run(metrics_db, RunInfo("r", "submission"), predictions_table(ids, ["f"] * n, forecasts, probabilities))
    leaves = np.array([[reference_leaves(forecasts[i, m], polygons) for m in range(modes)] for i in range(n)])
    scored = known & np.array([t == "vehicle" for t in types])
    order = np.argsort(-probabilities, axis=1, kind="stable")

    def expected(rows: np.ndarray) -> dict[str, float]:
        out = {"drivable_known": scored[rows].mean(), "count": len(rows)}
        s = rows[scored[rows]]
        for k in (1, 3, 6):
            top = np.take_along_axis(leaves[s], order[s][:, :k], axis=1)
            out[f"offroad{k}"] = top.any(axis=1).mean()
            if k > 1:
                out[f"offroad_modes{k}"] = top.mean(axis=1).mean()
        return out

    cities = np.array([CITIES[i % 3] for i in range(n)])
    for slice_name in ("overall", "city"):
        table = compute_metrics(metrics_db, ["r"], slice_name, choice=CHOICE).to_pylist()
        intervals = compute_intervals(metrics_db, ["r"], slice_name, choice=CHOICE).to_pylist()
        for row, interval in zip(table, intervals):
            rows = np.arange(n) if slice_name == "overall" else np.flatnonzero(cities == row["city"])
            for name, value in expected(rows).items():
                assert row[name] == pytest.approx(value, abs=TOL), (slice_name, name)
                if name != "count":
                    assert interval[name] == pytest.approx(value, abs=TOL)
                    assert interval[f"{name}_lo"] <= value + TOL <= interval[f"{name}_hi"] + 2 * TOL
    assert [v for v in check_database(metrics_db)[0] if v.check.startswith("drivable")] == []


def test_scenario_without_drivable_areas_is_unknown_never_compliant(metrics_db) -> None:
    add_scenario(metrics_db, "bare", np.zeros((60, 2)), focal="f")
    write_run(metrics_db, RunInfo("r", "submission"),
              predictions_table(["bare"], ["f"], line((0, 0), (1, 0))[None, None], np.ones((1, 1))))
    assert metrics_db.execute("select leaves_drivable from predictions").fetchall() == [(None,)]
    row = compute_metrics(metrics_db, ["r"], choice=CHOICE).to_pylist()[0]
    assert row["drivable_known"] == 0.0
    assert np.isnan(row["offroad1"])  # no scenario scored: no share, and never 0 (compliant)


def test_real_scenario_drivable_areas_round_trip(real_scenario_dir: Path, tmp_path: Path) -> None:
    db = tmp_path / "real.duckdb"
    assert runner.invoke(app, ["ingest", "av2", str(real_scenario_dir), "--db", str(db)]).exit_code == 0
    archive = json.loads((real_scenario_dir / f"log_map_archive_{REAL_SCENARIO_ID}.json").read_text())
    con = connect(db, read_only=True)
    rows = con.execute("select area_id, x, y, holes_x from drivable_areas order by area_index").fetchall()
    areas = list(archive["drivable_areas"].values())
    assert [r[0] for r in rows] == [a["id"] for a in areas] == [11055391, 11055393]
    assert [len(r[1]) for r in rows] == [len(a["area_boundary"]) for a in areas] == [153, 105]

    def shoelace(x, y) -> float:
        x, y = np.asarray(x), np.asarray(y)
        return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))

    for (_, x, y, holes), area in zip(rows, areas):
        assert holes == []
        assert shoelace(x, y) == pytest.approx(shoelace([p["x"] for p in area["area_boundary"]],
                                                        [p["y"] for p in area["area_boundary"]]), rel=1e-12)
        assert shoelace(x, y) > 100.0
    # the constant-velocity baseline scored against them, and fmae check agrees
    con.close()
    assert runner.invoke(app, ["predict", "--db", str(db), "--run", "cv", "--model", "cv"]).exit_code == 0
    con = connect(db, read_only=True)
    assert con.execute("select count(*) from predictions where leaves_drivable is not null").fetchall()[0][0] == 1
    stays = con.execute("select not leaves_drivable from predictions").fetchall()[0][0]
    assert check_database(con)[0] == []
    con.close()
    # through the command line, as the other families: csv with the family's columns, and the table's caption
    result = runner.invoke(app, ["metrics", "--db", str(db), "--run", "cv", "--metrics", "leaderboard,drivable",
                                 "--format", "csv"])
    assert result.exit_code == 0, result.output
    row = next(csv.DictReader(io.StringIO(result.stdout)))
    assert float(row["drivable_known"]) == 1.0 and float(row["offroad1"]) == (0.0 if stays else 1.0)
    assert {"minFDE6", "offroad6", "offroad_modes6"} <= row.keys()
    table = runner.invoke(app, ["metrics", "--db", str(db), "--run", "cv", "--metrics", "drivable"])
    assert table.exit_code == 0 and "DAknown = share of scenarios with a drivable area" in table.output


def test_malformed_polygon_is_one_line_error_and_no_half_written_scenario(scenario_copy, tmp_path: Path) -> None:
    bad_dir, bad_id = scenario_copy("bad")
    map_path = next(bad_dir.glob("log_map_archive_*.json"))
    data = json.loads(map_path.read_text())
    first = next(iter(data["drivable_areas"].values()))
    first["area_boundary"] = first["area_boundary"][:2]
    map_path.write_text(json.dumps(data))
    db = tmp_path / "fmae.duckdb"
    result = runner.invoke(app, ["ingest", "av2", str(bad_dir), "--db", str(db)])
    assert result.exit_code == 1, result.output
    con = connect(db, read_only=True)
    errors = con.execute("select source_uri, scenario_id, stage, error from ingest_errors").fetchall()
    assert len(errors) == 1
    uri, scenario_id, stage, error = errors[0]
    assert (scenario_id, stage, Path(uri).name) == (bad_id, "read_map", map_path.name)
    assert "malformed drivable area" in error and "at least 3" in error and "\n" not in error
    for table in ("scenarios", "object_states", "lane_segments", "drivable_areas", "ground_truth"):
        assert con.execute(f"select count(*) from {table}").fetchall()[0][0] == 0, table


def test_reingest_replaces_drivable_areas_and_rescores(scenario_copy, tmp_path: Path) -> None:
    case_dir, _ = scenario_copy("case")
    db = tmp_path / "fmae.duckdb"
    assert runner.invoke(app, ["ingest", "av2", str(case_dir), "--db", str(db)]).exit_code == 0
    assert runner.invoke(app, ["predict", "--db", str(db), "--run", "cv", "--model", "cv"]).exit_code == 0
    con = connect(db, read_only=True)
    before = con.execute("select count(*) from drivable_areas").fetchall()[0][0]
    assert before > 0
    con.close()
    # the same files again: the same rows, not twice as many
    assert runner.invoke(app, ["ingest", "av2", str(case_dir), "--db", str(db), "--replace"]).exit_code == 0
    con = connect(db, read_only=True)
    assert con.execute("select count(*) from drivable_areas").fetchall()[0][0] == before
    con.close()
    # the map now has no drivable area far from everything: every mode leaves it, re-scored on re-ingest
    map_path = next(case_dir.glob("log_map_archive_*.json"))
    data = json.loads(map_path.read_text())
    data["drivable_areas"] = {"1": {"id": 1, "area_boundary": [
        {"x": 9e5, "y": 9e5, "z": 0.0}, {"x": 9e5 + 1, "y": 9e5, "z": 0.0}, {"x": 9e5, "y": 9e5 + 1, "z": 0.0}]}}
    map_path.write_text(json.dumps(data))
    assert runner.invoke(app, ["ingest", "av2", str(case_dir), "--db", str(db), "--replace"]).exit_code == 0
    con = connect(db, read_only=True)
    assert con.execute("select count(*) from drivable_areas").fetchall() == [(1,)]
    assert con.execute("select bool_and(leaves_drivable) from predictions").fetchall() == [(True,)]
    assert check_database(con)[0] == []
    con.close()
    # no drivable area at all: unknown again
    data["drivable_areas"] = {}
    map_path.write_text(json.dumps(data))
    assert runner.invoke(app, ["ingest", "av2", str(case_dir), "--db", str(db), "--replace"]).exit_code == 0
    con = connect(db, read_only=True)
    assert con.execute("select count(leaves_drivable) from predictions").fetchall() == [(0,)]
    assert check_database(con)[0] == []


def test_check_finds_stale_flags_and_bad_polygons(metrics_db) -> None:
    add_scenario(metrics_db, "a", np.zeros((60, 2)), focal="f")
    add_areas(metrics_db, "a", [[SQUARE]])
    add_scenario(metrics_db, "b", np.zeros((60, 2)), focal="f")  # no drivable area: its flag stays null
    write_run(metrics_db, RunInfo("r", "submission"),
              predictions_table(["a", "b"], ["f"] * 2, np.stack([line((2, 2), (3, 3))] * 2)[:, None], np.ones((2, 1))))
    assert [v for v in check_database(metrics_db)[0] if v.check.startswith("drivable")] == []
    metrics_db.execute("update predictions set leaves_drivable = true")
    metrics_db.execute("insert into drivable_areas values ('a', 1, null, [1.0, 2.0], [1.0, 2.0], [], [])")
    found = [v.line() for v in check_database(metrics_db)[0] if v.check.startswith("drivable")]
    assert found == ["drivable_areas: scenario a: drivable area 1: its exterior ring has 2 vertices (a polygon needs "
                     "3); re-ingest it with --replace",
                     "drivable_flags_current: run r, scenario b: 1 modes' leaves_drivable are set but the scenario has "
                     "no drivable area (unknown); re-run fmae predict (or fmae ingest --replace the scenario again)",
                     "drivable_flags_current: run r, scenario a: 1 modes' leaves_drivable differ from the scenario's "
                     "current drivable areas; re-run fmae predict (or fmae ingest --replace the scenario again)"]
