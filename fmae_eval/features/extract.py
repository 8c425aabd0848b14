"""Featurising scenarios straight from the raw tables: one SQL round trip per batch, numpy after.

`extract_batch` is the work horse (used by the cache builder); `extract_features` is the
direct, uncached API that raises for a scenario that cannot be featurised.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import duckdb
import numpy as np
import torch

from fmae_eval.features.agents import agent_features, near_lane_mask
from fmae_eval.features.constants import (
    LANE_TYPE_INDEX,
    OBJECT_TYPE_INDEX,
    FeatureTask,
    feature_task,
)
from fmae_eval.features.fetch import AgentRows, LaneRows, Scenes, StorageRanges, fetch_rows, fetch_scenes
from fmae_eval.features.lanes import lane_features
from fmae_eval.features.multiagent import NO_SCORED_TRACK, scored_mask, unscored_scenes
from fmae_eval.features.sample import (
    AGENT_KEYS,
    AV2_LAYOUT,
    LANE_KEYS,
    TENSOR_LAYOUT,
    FeatureError,
    FeatureFailure,
    make_sample,
)
from fmae_eval.tasks import SINGLE_AGENT


@dataclass(frozen=True)
class ScenarioFeatures:
    """One featurised scenario: numpy arrays in their stored dtypes, plus what the cache row keeps."""

    scenario_id: str
    city: str
    focal_track_id: str
    ingested_at: Any  # the scenarios.ingested_at it was computed from
    origin_xy: tuple[float, float]  # world frame, float64
    theta: float
    track_ids: list[str]
    arrays: dict[str, np.ndarray]  # keys of TENSOR_LAYOUT

    @property
    def num_agents(self) -> int:
        """How many agents (tracks) were featurised."""
        return len(self.track_ids)

    @property
    def num_lanes(self) -> int:
        """How many lane segments were featurised."""
        return int(self.arrays["lane_positions"].shape[0])

    def to_sample(self) -> dict[str, Any]:
        """The model contract's sample dict, tensors sharing the numpy arrays."""
        tensors = {key: torch.from_numpy(value) for key, value in self.arrays.items()}
        return make_sample(tensors, scenario_id=self.scenario_id, city=self.city, track_ids=self.track_ids,
                           origin_xy=self.origin_xy, theta=self.theta)


def _failure_texts(con: duckdb.DuckDBPyConnection, scenario_id: str, column: str, table: str,
                   known: dict[str, int], what: str) -> str:
    rows = con.execute(
        f"select distinct {column} from {table} where scenario_id = ? order by 1", [scenario_id]
    ).fetchall()
    unknown = [r[0] for r in rows if r[0] not in known]
    return (f"{what} {', '.join(repr(u) for u in unknown)} not one of {', '.join(known)}; "
            "fix the source data or extend the type table and bump FEATURE_VERSION")


@dataclass(frozen=True)
class FetchedBatch:
    """A batch's raw rows as `extract_batch` reads them from the database (`fetch_batch`): what
    `compute_batch` featurises without the database, here or on a Ray worker (`--engine ray`)."""

    scenario_ids: list[str]
    joint: bool
    failures: list[FeatureFailure]  # scenarios already refused by the read (no origin, ...)
    scenes: Scenes | None = None  # None: no scenario of the batch has an origin
    agent_rows: AgentRows | None = None
    lane_rows: LaneRows | None = None
    steps: tuple[int, int] = AV2_LAYOUT  # the task's history and future steps (`FeatureTask.steps`)


@dataclass(frozen=True)
class ComputedBatch:
    """`compute_batch`'s result: the features, the failures, and the scenarios whose failure is an
    unknown type, named by `resolve_failures` from the database (`pending`: failure index -> column)."""

    scenario_ids: list[str]
    features: list[ScenarioFeatures]
    failures: list[FeatureFailure]
    pending: dict[int, str]


# an unknown type's failure text is read from these (column -> table, the known types, what it is)
_TYPE_COLUMNS: dict[str, tuple[str, dict[str, int], str]] = {
    "object_type": ("object_states", OBJECT_TYPE_INDEX, "object_type"),
    "lane_type": ("lane_segments", LANE_TYPE_INDEX, "lane_type"),
}


def fetch_batch(con: duckdb.DuckDBPyConnection, scenario_ids: Sequence[str], ranges: StorageRanges | None = None,
                task: str | FeatureTask = SINGLE_AGENT) -> FetchedBatch:
    """The raw rows `compute_batch` featurises for `scenario_ids` (`extract_batch`'s SQL round trip)."""
    spec = feature_task(task)
    joint = spec.task.scene_on_av  # every scored track, the scene around the AV
    ids = list(scenario_ids)
    if not ids:
        return FetchedBatch(ids, joint, [], steps=spec.steps)
    scenes, failures = fetch_scenes(con, ids, ranges, joint, spec.steps)
    if len(scenes.scenario_ids) == 0:
        return FetchedBatch(ids, joint, failures, steps=spec.steps)
    agent_rows, lane_rows = fetch_rows(con, scenes, ranges, joint)
    return FetchedBatch(ids, joint, failures, scenes, agent_rows, lane_rows, spec.steps)


def resolve_failures(con: duckdb.DuckDBPyConnection, computed: ComputedBatch) -> tuple[list[ScenarioFeatures],
                                                                                      list[FeatureFailure]]:
    """`computed`'s features and failures, each unknown type's failure named from the database."""
    failures = list(computed.failures)
    for index, column in computed.pending.items():
        table, known, what = _TYPE_COLUMNS[column]
        scenario_id = failures[index].scenario_id
        failures[index] = FeatureFailure(scenario_id, _failure_texts(con, scenario_id, column, table, known, what))
    return computed.features, failures


def extract_batch(con: duckdb.DuckDBPyConnection, scenario_ids: Sequence[str],
                  ranges: StorageRanges | None = None,
                  task: str | FeatureTask = SINGLE_AGENT) -> tuple[list[ScenarioFeatures], list[FeatureFailure]]:
    """Features of `scenario_ids` (in that order) and the scenarios that could not be featurised.

    Reads only the raw tables (scenarios, object_states, lane_segments); works on a
    read-only connection. Never raises for one bad scenario: it comes back as a FeatureFailure.
    `ranges` (from `fetch.storage_ranges`, computed once for many batches) lets every scan skip
    the row groups that hold none of the batch's scenarios. `task` "multi-agent" gives the
    multi-agent task's features (fmae_eval/features/multiagent.py says what differs); "womd" those of the
    WOMD task: the multi-agent rules on WOMD's 11 + 80 steps (the task's ``scene_on_av``, ``history_steps``,
    ``future_steps``).
    The read (`fetch_batch`) and the numpy after it (`compute_batch`) are apart, so that the second
    can run elsewhere (`fmae features build --engine ray`).
    """
    return resolve_failures(con, compute_batch(fetch_batch(con, scenario_ids, ranges, task)))


def compute_batch(fetched: FetchedBatch) -> ComputedBatch:
    """The features of a fetched batch, in the order of its ids, and its failures (those of an unknown
    type pending: `resolve_failures` names them). Needs no database: a Ray task's work."""
    ids, joint, failures = fetched.scenario_ids, fetched.joint, list(fetched.failures)
    scenes, agent_rows, lane_rows = fetched.scenes, fetched.agent_rows, fetched.lane_rows
    if scenes is None or agent_rows is None or lane_rows is None:
        return ComputedBatch(ids, [], failures, {})
    num_scenes = len(scenes.scenario_ids)
    lanes = lane_features(lane_rows, scenes.origin, scenes.theta, num_scenes)
    agents = agent_features(agent_rows, scenes.origin, scenes.theta, fetched.steps)
    always = scored_mask(agents.attr) if joint else None
    keep = near_lane_mask(agents.centers, agent_rows.agent_scene, agent_rows.agent_starts, lanes, always)

    bad: dict[int, str] = {}
    unknown_type: dict[int, str] = {}  # scene -> the column whose types to name
    for s in agents.duplicate_scenes:
        bad[int(s)] = "a track has two rows at one timestep; re-ingest the scenario"
    for s in agents.bad_type_scenes:
        bad[int(s)] = ""
        unknown_type[int(s)] = "object_type"
    for s in lanes.bad_type_scenes:
        bad[int(s)] = ""
        unknown_type[int(s)] = "lane_type"
    if joint:
        for s in unscored_scenes(always, agent_rows.agent_scene, num_scenes):
            bad.setdefault(int(s), NO_SCORED_TRACK)

    kept = np.flatnonzero(keep)
    agent_starts = np.searchsorted(agent_rows.agent_scene[kept], np.arange(num_scenes + 1))
    agent_arrays = {
        "x": agents.x, "y": agents.y, "x_attr": agents.attr, "x_positions": agents.positions,
        "x_centers": agents.centers, "x_angles": agents.angles, "x_velocity": agents.velocity,
        "x_velocity_diff": agents.velocity_diff, "x_padding_mask": agents.padding_mask,
    }
    lane_arrays = {
        "lane_positions": lanes.positions, "lane_centers": lanes.centers, "lane_angles": lanes.angles,
        "lane_attr": lanes.attr, "lane_padding_mask": lanes.padding_mask,
    }
    dtypes = {spec.key: spec.dtype for spec in TENSOR_LAYOUT}
    agent_arrays = {k: agent_arrays[k][kept].astype(dtypes[k]) for k in AGENT_KEYS}
    lane_arrays = {k: lane_arrays[k].astype(dtypes[k], copy=False) for k in LANE_KEYS}
    track_ids = np.array(agent_rows.track_ids, dtype=object)[kept]

    by_id: dict[str, ScenarioFeatures] = {}
    pending: dict[int, str] = {}
    for s, scenario_id in enumerate(scenes.scenario_ids):
        if s in bad:
            if s in unknown_type and not bad[s]:
                pending[len(failures)] = unknown_type[s]
            failures.append(FeatureFailure(scenario_id, bad[s]))
            continue
        a0, a1 = agent_starts[s], agent_starts[s + 1]
        m0, m1 = lanes.lane_starts[s], lanes.lane_starts[s + 1]
        arrays = {k: v[a0:a1] for k, v in agent_arrays.items()} | {k: v[m0:m1] for k, v in lane_arrays.items()}
        by_id[scenario_id] = ScenarioFeatures(
            scenario_id=scenario_id,
            city=scenes.cities[s],
            focal_track_id=scenes.focal_track_ids[s],
            ingested_at=scenes.ingested_at[s],
            origin_xy=(float(scenes.origin[s, 0]), float(scenes.origin[s, 1])),
            theta=float(scenes.theta[s]),
            track_ids=list(track_ids[a0:a1]),
            arrays=arrays,
        )
    return ComputedBatch(ids, [by_id[i] for i in ids if i in by_id], failures, pending)


def extract_features(con: duckdb.DuckDBPyConnection, scenario_ids: Sequence[str],
                     task: str | FeatureTask = SINGLE_AGENT) -> list[dict[str, Any]]:
    """Samples of `scenario_ids` (in that order), computed now from the raw tables, not cached.

    Raises FeatureError naming every scenario that cannot be featurised and why.
    """
    features, failures = extract_batch(con, scenario_ids, task=task)
    if failures:
        shown = "; ".join(f.message() for f in failures[:3])
        more = f" (and {len(failures) - 3} more)" if len(failures) > 3 else ""
        raise FeatureError(f"{len(failures)} scenario(s) cannot be featurised: {shown}{more}")
    return [f.to_sample() for f in features]
