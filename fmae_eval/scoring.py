"""The per-row scores of stored forecasts, kept true to the current ingest: ade_m / fde_m against the
ground truth, and leaves_drivable against the scenario's drivable areas (single-agent forecasts)."""

from __future__ import annotations

import duckdb
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from fmae_eval.database.mode_scores import score_modes
from fmae_eval.database.schema import rescore_rows
from fmae_eval.database.transaction import registered
from fmae_eval.geometry import points_in_polygons
from fmae_eval.tasks import SINGLE_AGENT, TASKS

DRIVABLE_TABLE = "drivable_areas"
DRIVABLE_PREDICTIONS = TASKS[SINGLE_AGENT].predictions_table  # the forecasts scored against drivable areas
_STAGED_FLAGS = "_fmae_drivable_flags"


def rescore_predictions(con: duckdb.DuckDBPyConnection, scenarios_relation: str) -> None:
    """Recomputes ade_m / fde_m of every stored forecast of the scenarios in `scenarios_relation`
    (a relation with a scenario_id column) against the current ground truth: each task's
    predictions table against its view of the ground truth (predictions against focal_ground_truth,
    joint_predictions against scored_ground_truth), by `rescore_rows`; and leaves_drivable of the
    single-agent forecasts against the current drivable areas (`score_drivable`); then each task's per-mode
    scores (`fmae_eval.database.mode_scores.score_modes`: what the metric families read of each mode).

    Ingest calls it inside the transaction that replaces those scenarios' ground truth.
    """
    for task in TASKS.values():
        rescore_rows(con, task, scenarios_relation)
        score_modes(con, task, f"scenario_id in (select scenario_id from {scenarios_relation})")
    score_drivable(con, f"scenario_id in (select scenario_id from {scenarios_relation})")


def _ring_offsets(areas: pa.Table) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Every ring of `areas` (exteriors, then holes): the vertices' x and y (flat), each ring's first vertex
    (offsets, one more than rings) and its row (polygon) in `areas`."""
    def flat(column: pa.ChunkedArray | pa.Array) -> np.ndarray:
        return pc.list_flatten(column).to_numpy(zero_copy_only=False).astype(np.float64)

    x, y = areas.column("x").combine_chunks(), areas.column("y").combine_chunks()
    hx, hy = areas.column("holes_x").combine_chunks(), areas.column("holes_y").combine_chunks()
    holes_x, holes_y = pc.list_flatten(hx), pc.list_flatten(hy)
    lengths = np.concatenate([pc.list_value_length(x).to_numpy(zero_copy_only=False),
                              pc.list_value_length(holes_x).to_numpy(zero_copy_only=False)]).astype(np.int64)
    owner = np.concatenate([np.arange(areas.num_rows), pc.list_parent_indices(hx).to_numpy()]).astype(np.int64)
    xs = np.concatenate([flat(x), flat(holes_x)])
    ys = np.concatenate([flat(y), flat(holes_y)])
    return xs, ys, np.concatenate([[0], np.cumsum(lengths)]), owner


def _edges(areas: pa.Table) -> tuple[np.ndarray, np.ndarray]:
    """Every edge of every ring of `areas`: (E, 4) x1, y1, x2, y2 (each ring closed from its last vertex to
    its first) and the row (polygon) of `areas` each belongs to."""
    xs, ys, offsets, owner = _ring_offsets(areas)
    lengths = np.diff(offsets)
    ring = np.repeat(np.arange(len(lengths)), lengths)
    following = np.arange(len(xs)) + 1
    last = offsets[1:] - 1
    following[last] = offsets[:-1]  # the closing edge
    return np.stack([xs, ys, xs[following], ys[following]], axis=1), owner[ring]


PAIRS_PER_PASS = 1_000_000  # (point, edge) pairs one vectorised pass compares: a dozen arrays that long, ~100 MB


def drivable_flags(forecasts: pa.Table, areas: pa.Table) -> np.ndarray:
    """Whether each forecast row leaves its scenario's drivable area at any step: (rows,) float, 1.0
    (leaves), 0.0 (stays in) or NaN (its scenario has no drivable area: unknown).

    forecasts: columns scenario_id, x, y (x, y: each row's positions, metres, a list per row);
    areas: drivable_areas rows (schemas/045_drivable_areas.sql) of those scenarios (others are ignored).
    `fmae_eval.geometry.points_in_polygons`' rule: even-odd per polygon, the boundary drivable. Only the
    pairs a ray towards +x can cross are formed: with each scenario's points sorted by y, the points an
    edge straddles (half-open, y_low <= y < y_high) are one run of them, found by binary search.
    """
    flags = np.full(forecasts.num_rows, np.nan)
    if not forecasts.num_rows or not areas.num_rows:
        return flags
    edges, polygon = _edges(areas)
    area_ids = areas.column("scenario_id").combine_chunks().cast(pa.string())
    ids = forecasts.column("scenario_id").combine_chunks().cast(pa.string())
    names = pc.unique(ids)
    code_of_row = pc.index_in(ids, names).to_numpy(zero_copy_only=False).astype(np.int64)
    code_of_area = pc.fill_null(pc.index_in(area_ids, names), -1).to_numpy(zero_copy_only=False).astype(np.int64)
    edge_code = code_of_area[polygon]
    keep = edge_code >= 0
    edges, polygon, edge_code = edges[keep], polygon[keep], edge_code[keep]
    steps = pc.list_value_length(forecasts.column("x").combine_chunks()).to_numpy(zero_copy_only=False).astype(np.int64)
    xs = pc.list_flatten(forecasts.column("x").combine_chunks()).to_numpy(zero_copy_only=False).astype(np.float64)
    ys = pc.list_flatten(forecasts.column("y").combine_chunks()).to_numpy(zero_copy_only=False).astype(np.float64)
    point_row = np.repeat(np.arange(forecasts.num_rows), steps)
    point_code = code_of_row[point_row]
    has_area = np.zeros(len(names), dtype=bool)
    has_area[edge_code] = True
    # points by (scenario code, y) and edges by scenario code: each scenario's a consecutive run
    point_order = np.lexsort((ys, point_code))
    sorted_y = ys[point_order]
    edge_order = np.argsort(edge_code, kind="stable")
    point_bounds = np.searchsorted(point_code[point_order], np.arange(len(names) + 1))
    edge_bounds = np.searchsorted(edge_code[edge_order], np.arange(len(names) + 1))
    low = np.minimum(edges[:, 1], edges[:, 3])
    high = np.maximum(edges[:, 1], edges[:, 3])
    first = np.zeros(len(edges), dtype=np.int64)  # each edge's straddled points: point_order[first:end]
    end = np.zeros(len(edges), dtype=np.int64)
    for c in np.flatnonzero(has_area):
        run = edge_order[edge_bounds[c]:edge_bounds[c + 1]]
        segment = sorted_y[point_bounds[c]:point_bounds[c + 1]]
        first[run] = point_bounds[c] + np.searchsorted(segment, low[run], side="left")
        end[run] = point_bounds[c] + np.searchsorted(segment, high[run], side="left")
    inside = _inside(xs, ys, point_order, edges, polygon, first, end)
    outside = ~inside & has_area[point_code]
    if outside.any():  # on an edge counts as inside: only the points found outside are measured
        where = np.flatnonzero(outside)
        by_code = where[np.argsort(point_code[where], kind="stable")]
        bounds = np.searchsorted(point_code[by_code], np.arange(len(names) + 1))
        for c in np.flatnonzero(np.diff(bounds)):
            points = by_code[bounds[c]:bounds[c + 1]]
            edge_set = edge_order[edge_bounds[c]:edge_bounds[c + 1]]
            on_edge = points_in_polygons(xs[points], ys[points], edges[edge_set], np.zeros(0, dtype=np.int64),
                                         boundary_only=True)
            outside[points[on_edge]] = False
    leaves = np.bincount(point_row, weights=outside, minlength=forecasts.num_rows) > 0
    known = has_area[code_of_row]
    flags[known] = leaves[known].astype(np.float64)
    return flags


def _inside(xs: np.ndarray, ys: np.ndarray, point_order: np.ndarray, edges: np.ndarray, polygon: np.ndarray,
            first: np.ndarray, end: np.ndarray) -> np.ndarray:
    """Whether each point (of xs, ys) is inside some polygon by the even-odd rule: the crossings, right of
    the point, of the edges that straddle its y (edge k straddles the points point_order[first[k]:end[k]]),
    counted per (point, polygon), odd inside. In passes of about PAIRS_PER_PASS pairs, their parities
    added after."""
    counts = end - first
    cumulative = np.cumsum(counts)
    keys: list[np.ndarray] = []
    num_polygons = int(polygon.max()) + 1 if len(polygon) else 1
    start = 0
    while start < len(edges):
        stop = max(int(np.searchsorted(cumulative, cumulative[start] - counts[start] + PAIRS_PER_PASS, "right")),
                   start + 1)
        n = counts[start:stop]
        edge = np.repeat(np.arange(start, stop), n)
        offset = np.arange(len(edge)) - np.repeat(np.cumsum(n) - n, n)
        point = point_order[first[edge] + offset]
        x1, y1, x2, y2 = (edges[edge, k] for k in range(4))
        qx, qy = xs[point], ys[point]
        crossed = qx < x1 + (qy - y1) * (x2 - x1) / (y2 - y1)  # y2 != y1 where the edge straddles
        keys.append(_odd(point[crossed] * num_polygons + polygon[edge[crossed]]))
        start = stop
    inside = np.zeros(len(xs), dtype=bool)
    if keys:
        inside[_odd(np.concatenate(keys)) // num_polygons] = True  # the parities of the passes, added
    return inside


def _odd(keys: np.ndarray) -> np.ndarray:
    """The distinct values occurring an odd number of times in `keys`."""
    values, counts = np.unique(keys, return_counts=True)
    return values[counts % 2 == 1]


def fresh_drivable_flags(con: duckdb.DuckDBPyConnection, where: str = "true",
                         params: dict[str, object] | None = None) -> tuple[pa.Table, np.ndarray]:
    """The single-agent forecast rows matching `where` (SQL over the predictions table, with `params`)
    as columns run, scenario_id, track_id, mode, leaves_drivable, x, y, and their flags computed now
    (`drivable_flags`)."""
    rows = con.sql(
        f"select run, scenario_id, track_id, mode, leaves_drivable, x, y from {DRIVABLE_PREDICTIONS} where {where}",
        params=params or None).to_arrow_table()
    areas = con.sql(
        f"select scenario_id, x, y, holes_x, holes_y from {DRIVABLE_TABLE} "
        f"where scenario_id in (select distinct scenario_id from {DRIVABLE_PREDICTIONS} where {where}) "
        "order by scenario_id, area_index", params=params or None).to_arrow_table()
    return rows, drivable_flags(rows, areas)


def score_drivable(con: duckdb.DuckDBPyConnection, where: str = "true", params: dict[str, object] | None = None) -> None:
    """Writes leaves_drivable of the single-agent forecast rows matching `where` (SQL over the predictions
    table's columns, with `params`): whether the row leaves its scenario's drivable area at any step, null when the
    scenario has none. Run as the rows are written and as a re-ingest replaces their scenarios, inside
    the caller's transaction."""
    has_areas = con.sql(
        f"select count(*) from {DRIVABLE_TABLE} where scenario_id in "
        f"(select distinct scenario_id from {DRIVABLE_PREDICTIONS} where {where})", params=params or None).fetchall()
    if not has_areas[0][0]:  # none of these scenarios has a drivable area: unknown, without reading the forecasts
        con.execute(f"update {DRIVABLE_PREDICTIONS} set leaves_drivable = null where ({where}) "
                    "and leaves_drivable is not null", params or {})
        return
    rows, flags = fresh_drivable_flags(con, where, params)
    if not rows.num_rows:
        return
    staged = rows.select(["run", "scenario_id", "track_id", "mode"]).append_column(
        "leaves", pa.array(flags > 0.5, pa.bool_(), mask=np.isnan(flags)))
    with registered(con, **{_STAGED_FLAGS: staged}):
        con.execute(f"""
            update {DRIVABLE_PREDICTIONS} p set leaves_drivable = s.leaves
            from {_STAGED_FLAGS} s
            where p.run = s.run and p.scenario_id = s.scenario_id and p.track_id = s.track_id and p.mode = s.mode
        """)
