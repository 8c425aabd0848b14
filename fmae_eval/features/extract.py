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
from fmae_eval.features.fetch import StorageRanges, fetch_rows, fetch_scenes
from fmae_eval.features.lanes import lane_features
from fmae_eval.features.multiagent import NO_SCORED_TRACK, scored_mask, unscored_scenes
from fmae_eval.features.sample import (
    AGENT_KEYS,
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
    """
    spec = feature_task(task)
    joint = spec.task.scene_on_av  # every scored track, the scene around the AV
    ids = list(scenario_ids)
    if not ids:
        return [], []
    scenes, failures = fetch_scenes(con, ids, ranges, joint, spec.steps)
    num_scenes = len(scenes.scenario_ids)
    if num_scenes == 0:
        return [], failures
    agent_rows, lane_rows = fetch_rows(con, scenes, ranges, joint)
    lanes = lane_features(lane_rows, scenes.origin, scenes.theta, num_scenes)
    agents = agent_features(agent_rows, scenes.origin, scenes.theta, spec.steps)
    always = scored_mask(agents.attr) if joint else None
    keep = near_lane_mask(agents.centers, agent_rows.agent_scene, agent_rows.agent_starts, lanes, always)

    bad: dict[int, str] = {}
    for s in agents.duplicate_scenes:
        bad[int(s)] = "a track has two rows at one timestep; re-ingest the scenario"
    for s in agents.bad_type_scenes:
        bad[int(s)] = _failure_texts(con, scenes.scenario_ids[s], "object_type", "object_states",
                                     OBJECT_TYPE_INDEX, "object_type")
    for s in lanes.bad_type_scenes:
        bad[int(s)] = _failure_texts(con, scenes.scenario_ids[s], "lane_type", "lane_segments",
                                     LANE_TYPE_INDEX, "lane_type")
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
    for s, scenario_id in enumerate(scenes.scenario_ids):
        if s in bad:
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
    return [by_id[i] for i in ids if i in by_id], failures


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
