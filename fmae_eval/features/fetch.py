"""Reading a batch of scenarios' raw rows out of DuckDB, as numpy arrays, in four queries.

1. scenes: per scenario its city, focal track, sorted distinct timesteps, and the focal
   state at the current step (the origin; the multi-agent task: the AV's) -- or why it has none;
2. agents: the candidate tracks (a row at the current step within SCENE_RADIUS_M of the
   origin), ordered focal first, then by the row order at the current step (the multi-agent
   task: plus every scored track, all in row order; ``fmae_eval/features/multiagent.py``);
3. agent rows: every row of those tracks, with the object type mapped to its index;
4. lanes: lane segments whose boundary bounding box reaches the L-infinity search box
   (a conservative prefilter; the exact av2 test runs in numpy, see `lanes.py`).

Step indexing, the radius and the ordering are done by SQL; nothing here loops over rows.

Given `StorageRanges` (where each scenario's rows lie, by rowid), every scan is also limited
to the batch's rowid span, which DuckDB turns into skipped row groups: a batch of scenarios
stored together then costs the same in a table of a thousand scenarios or of a million.
"""

from __future__ import annotations

from dataclasses import dataclass

import duckdb
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from fmae_eval.constants import (
    CENTERLINE_NUM_POINTS,
    XY,
)
from fmae_eval.database.transaction import registered
from fmae_eval.features.constants import (
    AV_TRACK_ID,
    LANE_PREFILTER_MARGIN_M,
    LANE_TYPE_INDEX,
    OBJECT_TYPE_INDEX,
    SCENE_RADIUS_M,
    SCORED_CATEGORY_MIN,
    UNKNOWN_INDEX,
)
from fmae_eval.features.sample import AV2_LAYOUT, FeatureFailure

_IDS = "_fmae_feature_ids"
_SCENES = "_fmae_feature_scenes"
_AGENTS = "_fmae_feature_agents"
_TIMESTEP_KEY_SPAN = 1 << 17  # > the range of a smallint timestep, so (scene, timestep) packs into one int64
_ALL_ROWS = (0, (1 << 62) - 1)  # a rowid span that limits nothing


def _case(column: str, mapping: dict[str, int]) -> str:
    whens = " ".join(f"when '{name}' then {index}" for name, index in mapping.items())
    return f"(case {column} {whens} else {UNKNOWN_INDEX} end)::tinyint"


def _scenes_sql(current: int) -> str:
    """One row per requested scenario (two for a duplicated focal row): its steps, the focal state at
    the current step (index `current`), and the AV's (count and state, for the multi-agent scene's origin)."""
    return f"""
with steps as (
    -- the distinct (scenario, timestep) pairs first, then one sorted list of them per scenario (a third
    -- less CPU than listing every row's timestep and taking the list's distinct values)
    select scenario_id, list(timestep order by timestep) as timesteps
    from (
        select o.scenario_id, o.timestep
        from object_states o
        where o.scenario_id in (select scenario_id from {_IDS}) and o.rowid between $object_lo and $object_hi
        group by all
    )
    group by scenario_id
),
av as (
    select o.scenario_id, o.timestep, count(*) as av_rows, any_value(o.position_x) as av_x,
           any_value(o.position_y) as av_y, any_value(o.heading) as av_heading
    from object_states o
    where o.scenario_id in (select scenario_id from {_IDS}) and o.track_id = '{AV_TRACK_ID}'
      and o.rowid between $object_lo and $object_hi
    group by all
)
select i.pos, i.scenario_id, s.scenario_id is not null as present, s.city, s.focal_track_id, s.ingested_at,
       coalesce(len(st.timesteps), 0) as num_timesteps, st.timesteps[{current + 1}] as now_timestep,
       coalesce(st.timesteps, []::smallint[]) as timesteps,
       f.position_x as origin_x, f.position_y as origin_y, f.heading as theta,
       coalesce(av.av_rows, 0) as av_rows, av.av_x, av.av_y, av.av_heading
from {_IDS} i
left join scenarios s on s.scenario_id = i.scenario_id
left join steps st on st.scenario_id = i.scenario_id
left join av on av.scenario_id = i.scenario_id and av.timestep = st.timesteps[{current + 1}]
left join object_states f
    on f.scenario_id = i.scenario_id and f.track_id = s.focal_track_id and f.timestep = st.timesteps[{current + 1}]
   and f.rowid between $object_lo and $object_hi
order by i.pos
"""


def _agents_sql(joint: bool) -> str:
    """Candidates: a row at the current step within the radius; single-agent: the focal track first,
    then step-49 row order. Multi-agent (the paper code's multi-agent extractor): scored tracks
    (category 2, 3) whatever their distance, all in step-49 row order."""
    near = (f"sqrt((o.position_x - g.origin_x) * (o.position_x - g.origin_x) "
            f"+ (o.position_y - g.origin_y) * (o.position_y - g.origin_y)) <= {SCENE_RADIUS_M}")
    if joint:
        return f"""
select g.scene, o.track_id
from object_states o
join {_SCENES} g on o.scenario_id = g.scenario_id and o.timestep = g.now_timestep
where o.rowid between $object_lo and $object_hi and ({near} or o.object_category >= {SCORED_CATEGORY_MIN})
order by g.scene, o.row_index
"""
    return f"""
select g.scene, o.track_id
from object_states o
join {_SCENES} g on o.scenario_id = g.scenario_id and o.timestep = g.now_timestep
where o.rowid between $object_lo and $object_hi and {near}
order by g.scene, o.track_id = g.focal_track_id desc, o.row_index
"""


def _agent_rows_sql() -> str:
    return f"""
select a.agent, o.timestep, o.position_x, o.position_y, o.heading, o.velocity_x, o.velocity_y,
       {_case("o.object_type", OBJECT_TYPE_INDEX)} as type_index, o.object_category, o.row_index
from object_states o
join {_AGENTS} a on o.scenario_id = a.scenario_id and o.track_id = a.track_id
where o.rowid between $object_lo and $object_hi
"""


def _lanes_sql() -> str:
    reach = SCENE_RADIUS_M + LANE_PREFILTER_MARGIN_M

    def overlaps(axis: str) -> str:
        low = f"least(list_min(l.left_boundary_{axis}), list_min(l.right_boundary_{axis}))"
        high = f"greatest(list_max(l.left_boundary_{axis}), list_max(l.right_boundary_{axis}))"
        return f"{low} < g.origin_{axis} + {reach} and {high} > g.origin_{axis} - {reach}"

    return f"""
select g.scene, l.lane_index, {_case("l.lane_type", LANE_TYPE_INDEX)} as type_index, l.is_intersection,
       l.lane_width_m, l.left_boundary_x, l.left_boundary_y, l.right_boundary_x, l.right_boundary_y,
       l.centerline_x, l.centerline_y
from lane_segments l
join {_SCENES} g on l.scenario_id = g.scenario_id
where l.rowid between $lane_lo and $lane_hi and {overlaps("x")} and {overlaps("y")}
"""


@dataclass(frozen=True)
class StorageRanges:
    """The rowid span of each scenario's rows in object_states and lane_segments.

    Valid while those tables are not written to (a build writes only the feature tables).
    """

    object_rows: dict[str, tuple[int, int]]
    lane_rows: dict[str, tuple[int, int]]

    def storage_order(self, scenario_ids: list[str]) -> list[str]:
        """`scenario_ids` sorted by where their rows lie, so consecutive batches read few row groups."""
        last = _ALL_ROWS[1]
        return sorted(scenario_ids, key=lambda i: self.object_rows.get(i, (last, last))[0])

    def params(self, scenario_ids: list[str]) -> dict[str, int]:
        """The rowid spans covering `scenario_ids`: object_lo/hi and lane_lo/hi ((0, -1) where none is stored)."""
        def span(ranges: dict[str, tuple[int, int]]) -> tuple[int, int]:
            known = [ranges[i] for i in scenario_ids if i in ranges]
            if not known:
                return 0, -1  # nothing of these scenarios is stored
            return min(lo for lo, _ in known), max(hi for _, hi in known)

        object_lo, object_hi = span(self.object_rows)
        lane_lo, lane_hi = span(self.lane_rows)
        return {"object_lo": object_lo, "object_hi": object_hi, "lane_lo": lane_lo, "lane_hi": lane_hi}


def storage_ranges(con: duckdb.DuckDBPyConnection) -> StorageRanges:
    """One pass over the raw tables' scenario_id columns (about a second per 50 million rows)."""
    def ranges(table: str) -> dict[str, tuple[int, int]]:
        rows = con.execute(f"select scenario_id, min(rowid), max(rowid) from {table} group by scenario_id").fetchall()
        return {r[0]: (int(r[1]), int(r[2])) for r in rows}

    return StorageRanges(ranges("object_states"), ranges("lane_segments"))


def _params(ranges: StorageRanges | None, scenario_ids: list[str]) -> dict[str, int]:
    if ranges is None:
        return {"object_lo": _ALL_ROWS[0], "object_hi": _ALL_ROWS[1], "lane_lo": _ALL_ROWS[0], "lane_hi": _ALL_ROWS[1]}
    return ranges.params(scenario_ids)


@dataclass(frozen=True)
class Scenes:
    """The scenarios of a batch that have an origin; scene s is row s of every array."""

    scenario_ids: list[str]
    cities: list[str]
    focal_track_ids: list[str]
    ingested_at: list  # datetime of each scenario's ingest, for cache freshness
    origin: np.ndarray  # (S, 2) float64, world frame
    theta: np.ndarray  # (S,) float64
    timestep_keys: np.ndarray  # sorted (scene, timestep) keys of every scene's distinct timesteps
    timestep_starts: np.ndarray  # (S,) index of each scene's first key
    current: int = AV2_LAYOUT[0] - 1  # index of the current step among a scene's timesteps


@dataclass(frozen=True)
class AgentRows:
    """Candidate agents (scene-major, focal first) and all their rows."""

    agent_scene: np.ndarray  # (A,) scene of each agent
    agent_starts: np.ndarray  # (S + 1,) agents of scene s are agent_starts[s]:agent_starts[s + 1]
    track_ids: list[str]  # (A,)
    row_agent: np.ndarray  # (R,)
    row_step: np.ndarray  # (R,) index into the scene's sorted distinct timesteps
    row_xy: np.ndarray  # (R, 2) world position
    row_heading: np.ndarray  # (R,)
    row_velocity: np.ndarray  # (R, 2)
    row_type: np.ndarray  # (R,) object type index, UNKNOWN_INDEX when not an AV2 type
    row_category: np.ndarray  # (R,)
    row_index: np.ndarray  # (R,) row position in the source file


@dataclass(frozen=True)
class LaneRows:
    """Lane segments that pass the SQL prefilter, in no particular order."""

    lane_scene: np.ndarray  # (L,)
    lane_index: np.ndarray  # (L,) position in the map file
    type_index: np.ndarray  # (L,) UNKNOWN_INDEX when not VEHICLE/BIKE/BUS
    is_intersection: np.ndarray  # (L,) bool
    width: np.ndarray  # (L,) metres
    boundary_xy: np.ndarray  # (P, 2) waypoints of the 2L boundaries: all left ones, then all right ones
    boundary_lengths: np.ndarray  # (2L,)
    centerline: np.ndarray  # (L, CENTERLINE_NUM_POINTS, 2) world frame


def _column(table: pa.Table, name: str, dtype=None) -> np.ndarray:
    values = table.column(name).to_numpy()
    return values if dtype is None else values.astype(dtype, copy=False)


def _flat(table: pa.Table, name: str) -> tuple[np.ndarray, np.ndarray]:
    column = table.column(name)
    values = pc.list_flatten(column).to_numpy()
    return values, pc.list_value_length(column).to_numpy()


def _scene_failure(row: dict, steps: tuple[int, int] = AV2_LAYOUT) -> str | None:
    current, total = steps[0] - 1, steps[0] + steps[1]
    if not row["present"]:
        return "not in the database; ingest it first (`fmae ingest av2 PATH --db DB`)"
    num_steps = row["num_timesteps"]
    if num_steps <= current:
        return (f"has {num_steps} distinct timesteps; features need at least {current + 1} "
                f"(the current step is index {current}); re-ingest the complete scenario or leave it out")
    if num_steps > total:
        return (f"has {num_steps} distinct timesteps; features hold at most {total}; "
                f"cut the log into {total}-step windows when ingesting it")
    if row["origin_x"] is None:
        return (f"focal track {row['focal_track_id']} has no state at the current step (timestep "
                f"{row['now_timestep']}, index {current}), so there is no origin; "
                "check the scenario's focal_track_id or leave the scenario out")
    return None


def _centre_on_av(row: dict) -> str | None:
    """Multi-agent: the scene's origin becomes the AV's current state (when the scenario has one);
    the reason it cannot, else None."""
    if row["av_rows"] > 1:
        return (f"track {AV_TRACK_ID} has {row['av_rows']} rows at timestep {row['now_timestep']}; "
                "re-ingest the scenario")
    if row["av_rows"] == 1:
        row["origin_x"], row["origin_y"], row["theta"] = row["av_x"], row["av_y"], row["av_heading"]
    return None


def fetch_scenes(con: duckdb.DuckDBPyConnection, scenario_ids: list[str],
                 ranges: StorageRanges | None = None, joint: bool = False,
                 layout: tuple[int, int] = AV2_LAYOUT) -> tuple[Scenes, list[FeatureFailure]]:
    """The scenes of a batch and the scenarios that have none (a FeatureFailure each). The origin is
    the focal track's current state; ``joint`` (Task.scene_on_av): the AV's, where the scenario has an
    AV track. `layout`: the task's (history, future) steps, the current step the last of the history."""
    ids = pa.table({"scenario_id": pa.array(scenario_ids, pa.string()),
                    "pos": pa.array(np.arange(len(scenario_ids), dtype=np.int32))})
    params = _params(ranges, scenario_ids)
    with registered(con, **{_IDS: ids}):
        table = con.sql(_scenes_sql(layout[0] - 1), params={k: params[k] for k in ("object_lo", "object_hi")}).to_arrow_table()
    meta = table.drop_columns(["timesteps"]).to_pylist()
    pos = _column(table, "pos", np.int64)
    rows_per_pos = np.bincount(pos, minlength=len(scenario_ids))
    failures: list[FeatureFailure] = []
    keep = np.zeros(len(meta), dtype=bool)
    for i, row in enumerate(meta):
        if i > 0 and pos[i] == pos[i - 1]:
            continue  # the second focal row of a duplicated (track, timestep), reported below
        if rows_per_pos[pos[i]] > 1:
            reason = (f"focal track {row['focal_track_id']} has {rows_per_pos[pos[i]]} rows at timestep "
                      f"{row['now_timestep']}; re-ingest the scenario")
        else:
            reason = _scene_failure(row, layout)
            if reason is None and joint:
                reason = _centre_on_av(row)
        if reason is None:
            keep[i] = True
        else:
            failures.append(FeatureFailure(row["scenario_id"], reason))
    good = np.flatnonzero(keep)
    steps, lengths = _flat(table, "timesteps")
    step_values = steps[np.repeat(keep, lengths)].astype(np.int64)
    scene_of_step = np.repeat(np.arange(len(good), dtype=np.int64), lengths[good])
    keys = scene_of_step * _TIMESTEP_KEY_SPAN + step_values
    scenes = Scenes(
        scenario_ids=[meta[g]["scenario_id"] for g in good],
        cities=[meta[g]["city"] for g in good],
        focal_track_ids=[meta[g]["focal_track_id"] for g in good],
        ingested_at=[meta[g]["ingested_at"] for g in good],
        origin=np.array([[meta[g]["origin_x"], meta[g]["origin_y"]] for g in good], dtype=np.float64).reshape(-1, XY),
        theta=np.array([meta[g]["theta"] for g in good], dtype=np.float64),
        timestep_keys=keys,
        timestep_starts=np.concatenate([[0], np.cumsum(lengths[good])[:-1]]).astype(np.int64),
        current=layout[0] - 1,
    )
    return scenes, failures


def _scenes_table(scenes: Scenes) -> pa.Table:
    now = scenes.timestep_keys[scenes.timestep_starts + scenes.current] % _TIMESTEP_KEY_SPAN
    return pa.table({
        "scenario_id": pa.array(scenes.scenario_ids, pa.string()),
        "scene": pa.array(np.arange(len(scenes.scenario_ids), dtype=np.int32)),
        "now_timestep": pa.array(now.astype(np.int16)),
        "origin_x": pa.array(scenes.origin[:, 0]),
        "origin_y": pa.array(scenes.origin[:, 1]),
        "focal_track_id": pa.array(scenes.focal_track_ids, pa.string()),
    })


def fetch_rows(con: duckdb.DuckDBPyConnection, scenes: Scenes,
               ranges: StorageRanges | None = None, joint: bool = False) -> tuple[AgentRows, LaneRows]:
    """The agent and lane rows of `scenes` (which must all have an origin); candidates and their
    order as ``_agents_sql(joint)``."""
    num_scenes = len(scenes.scenario_ids)
    params = _params(ranges, scenes.scenario_ids)
    object_span = {k: params[k] for k in ("object_lo", "object_hi")}
    lane_span = {k: params[k] for k in ("lane_lo", "lane_hi")}
    with registered(con, **{_SCENES: _scenes_table(scenes)}):
        agents = con.sql(_agents_sql(joint), params=object_span).to_arrow_table()
        agent_scene = _column(agents, "scene", np.int64)
        agent_table = pa.table({
            "scenario_id": pa.array(np.array(scenes.scenario_ids, dtype=object)[agent_scene], pa.string()),
            "track_id": agents.column("track_id"),
            "agent": pa.array(np.arange(len(agent_scene), dtype=np.int32)),
        })
        with registered(con, **{_AGENTS: agent_table}):
            rows = con.sql(_agent_rows_sql(), params=object_span).to_arrow_table()
            lanes = con.sql(_lanes_sql(), params=lane_span).to_arrow_table()

    row_agent = _column(rows, "agent", np.int64)
    keys = agent_scene[row_agent] * _TIMESTEP_KEY_SPAN + _column(rows, "timestep", np.int64)
    row_step = np.searchsorted(scenes.timestep_keys, keys) - scenes.timestep_starts[agent_scene[row_agent]]
    agent_rows = AgentRows(
        agent_scene=agent_scene,
        agent_starts=np.searchsorted(agent_scene, np.arange(num_scenes + 1)),
        track_ids=agents.column("track_id").to_pylist(),
        row_agent=row_agent,
        row_step=row_step,
        row_xy=np.stack([_column(rows, "position_x"), _column(rows, "position_y")], axis=1),
        row_heading=_column(rows, "heading"),
        row_velocity=np.stack([_column(rows, "velocity_x"), _column(rows, "velocity_y")], axis=1),
        row_type=_column(rows, "type_index", np.int64),
        row_category=_column(rows, "object_category", np.int64),
        row_index=_column(rows, "row_index", np.int64),
    )

    boundary_x, boundary_y, lengths = [], [], []
    for side in ("left", "right"):
        xs, n = _flat(lanes, f"{side}_boundary_x")
        ys, _ = _flat(lanes, f"{side}_boundary_y")
        boundary_x.append(xs)
        boundary_y.append(ys)
        lengths.append(n)
    num_lanes = lanes.num_rows
    centerline = np.stack([_flat(lanes, "centerline_x")[0], _flat(lanes, "centerline_y")[0]], axis=1)
    lane_rows = LaneRows(
        lane_scene=_column(lanes, "scene", np.int64),
        lane_index=_column(lanes, "lane_index", np.int64),
        type_index=_column(lanes, "type_index", np.int64),
        is_intersection=_column(lanes, "is_intersection", bool),
        width=_column(lanes, "lane_width_m", np.float64),
        boundary_xy=np.stack([np.concatenate(boundary_x), np.concatenate(boundary_y)], axis=1).astype(np.float64),
        boundary_lengths=np.concatenate(lengths).astype(np.int64),
        centerline=centerline.reshape(num_lanes, CENTERLINE_NUM_POINTS, XY),
    )
    return agent_rows, lane_rows
