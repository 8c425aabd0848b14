"""Agent features of a batch, from the candidate tracks' rows, with numpy scatter and masks."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fmae_eval.constants import XY
from fmae_eval.features.constants import (
    COMBINED_TYPE,
    FIRST_NO_FUTURE_TYPE,
    LANE_AGENT_MAX_DISTANCE_M,
)
from fmae_eval.features.fetch import AgentRows
from fmae_eval.features.lanes import LaneFeatures, to_local
from fmae_eval.features.sample import AV2_LAYOUT


@dataclass(frozen=True)
class AgentFeatures:
    """Per-agent arrays of a batch, scene-major (A agents), in float64 until stored."""

    x: np.ndarray  # (A, 50, 2)
    y: np.ndarray  # (A, 60, 2)
    attr: np.ndarray  # (A, 3) uint8
    positions: np.ndarray  # (A, 50, 2)
    centers: np.ndarray  # (A, 2)
    angles: np.ndarray  # (A, 110)
    velocity: np.ndarray  # (A, 110)
    velocity_diff: np.ndarray  # (A, 50)
    padding_mask: np.ndarray  # (A, 110)
    duplicate_scenes: np.ndarray  # scenes where a candidate track has two rows at one timestep
    bad_type_scenes: np.ndarray  # scenes where a candidate track's object type is not an AV2 type


def _wrap_angle(angle: np.ndarray) -> np.ndarray:
    return np.mod(angle + math.pi, 2.0 * math.pi) - math.pi


def agent_features(rows: AgentRows, origin: np.ndarray, theta: np.ndarray,
                   steps: tuple[int, int] = AV2_LAYOUT) -> AgentFeatures:
    """Local-frame tracks of every candidate agent (before the lane-distance drop rule).

    origin: (S, 2) world origin per scene; theta: (S,) focal heading per scene; steps: the task's
    (history, future) steps (Argoverse 2's 50 + 60, WOMD's 11 + 80), the current step the last of the history.
    """
    history_steps = steps[0]
    current = history_steps - 1
    total = steps[0] + steps[1]
    num_agents = len(rows.agent_scene)
    cell = rows.row_agent * total + rows.row_step
    rows_per_cell = np.bincount(cell, minlength=num_agents * total)
    duplicate_scenes = np.unique(rows.agent_scene[np.flatnonzero(rows_per_cell > 1) // total])

    scene = rows.agent_scene[rows.row_agent]
    observed = (rows_per_cell > 0).reshape(num_agents, total)
    positions = np.zeros((num_agents * total, XY))
    positions[cell] = to_local(rows.row_xy, origin[scene], theta[scene])
    angles = np.zeros(num_agents * total)
    angles[cell] = _wrap_angle(rows.row_heading - theta[scene])
    speed = np.zeros(num_agents * total)
    speed[cell] = np.sqrt(rows.row_velocity[:, 0] ** 2 + rows.row_velocity[:, 1] ** 2)
    positions = positions.reshape(num_agents, total, XY)
    angles = angles.reshape(num_agents, total)
    speed = speed.reshape(num_agents, total)

    # object type and category of each track's first row in the source file
    first_row = np.full(num_agents, np.iinfo(np.int64).max)
    np.minimum.at(first_row, rows.row_agent, rows.row_index)
    is_first = rows.row_index == first_row[rows.row_agent]
    type_index = np.zeros(num_agents, dtype=np.int64)
    category = np.zeros(num_agents, dtype=np.int64)
    type_index[rows.row_agent[is_first]] = rows.row_type[is_first]
    category[rows.row_agent[is_first]] = rows.row_category[is_first]
    bad_type_scenes = np.unique(rows.agent_scene[type_index < 0])
    type_index = np.maximum(type_index, 0)
    combined = np.asarray(COMBINED_TYPE)[type_index]

    padding = ~observed
    no_future = (type_index >= FIRST_NO_FUTURE_TYPE) | padding[:, current]
    padding[no_future, history_steps:] = True

    history, history_pad = positions[:, :history_steps], padding[:, :history_steps]
    both_seen = ~(history_pad[:, 1:] | history_pad[:, :-1])
    x = np.zeros((num_agents, history_steps, XY))
    x[:, 1:] = np.where(both_seen[..., None], history[:, 1:] - history[:, :-1], 0.0)
    velocity_diff = np.zeros((num_agents, history_steps))
    history_speed = speed[:, :history_steps]
    velocity_diff[:, 1:] = np.where(both_seen, history_speed[:, 1:] - history_speed[:, :-1], 0.0)
    now = positions[:, current : current + 1]
    future_seen = ~padding[:, history_steps:] & ~padding[:, current : current + 1]
    y = np.where(future_seen[..., None], positions[:, history_steps:] - now, 0.0)

    return AgentFeatures(
        x=x,
        y=y,
        attr=np.stack([type_index, category, combined], axis=1).astype(np.uint8),
        positions=history,
        centers=positions[:, current],
        angles=angles,
        velocity=speed,
        velocity_diff=velocity_diff,
        padding_mask=padding,
        duplicate_scenes=duplicate_scenes,
        bad_type_scenes=bad_type_scenes,
    )


_GRID_OFFSET = 1 << 10  # cell coordinates + offset stay in [0, 2 * offset): |local| <= 150 m is ~30 cells
_GRID_WIDTH = 2 * _GRID_OFFSET
_NEIGHBOURS = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 0), (0, 1), (1, -1), (1, 0), (1, 1))  # cell offsets


def _cell_keys(scene: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    cells = np.floor(points / LANE_AGENT_MAX_DISTANCE_M).astype(np.int64) + _GRID_OFFSET
    return scene.astype(np.int64) * _GRID_WIDTH * _GRID_WIDTH, cells


def near_lane_mask(centers: np.ndarray, agent_scene: np.ndarray, agent_starts: np.ndarray,
                   lanes: LaneFeatures, always: np.ndarray | None = None) -> np.ndarray:
    """(A,) True for the agents to keep: the first agent of each scene (the focal one), the agents
    ``always`` marks (multi-agent: the scored tracks), and every agent closer than
    LANE_AGENT_MAX_DISTANCE_M to some point of its scene's kept lanes (padded (0, 0) points
    included). A scene without lanes keeps only those first and marked agents.

    Exact, without a distance matrix per scene: lane points are bucketed into square cells of
    the distance limit, so a point that close to an agent lies in the agent's cell or one of
    its 8 neighbours; only those pairs are measured.
    """
    num_agents = len(centers)
    keep = np.zeros(num_agents, dtype=bool)
    if num_agents == 0:
        return keep
    lane_scene = np.repeat(np.arange(len(lanes.lane_starts) - 1), np.diff(lanes.lane_starts))
    points = lanes.positions.reshape(-1, XY)
    point_base, point_cells = _cell_keys(np.repeat(lane_scene, lanes.positions.shape[1]), points)
    point_keys = point_base + point_cells[:, 0] * _GRID_WIDTH + point_cells[:, 1]
    order = np.argsort(point_keys, kind="stable")
    sorted_keys, sorted_points = point_keys[order], points[order]

    agent_base, agent_cells = _cell_keys(agent_scene, centers)
    neighbour_cells = agent_cells[:, None, :] + np.asarray(_NEIGHBOURS)[None, :, :]  # (A, 9, 2)
    keys = agent_base[:, None] + neighbour_cells[..., 0] * _GRID_WIDTH + neighbour_cells[..., 1]
    lo = np.searchsorted(sorted_keys, keys, side="left").ravel()
    counts = np.searchsorted(sorted_keys, keys, side="right").ravel() - lo
    pair_agent = np.repeat(np.repeat(np.arange(num_agents), len(_NEIGHBOURS)), counts)
    first_pair = np.cumsum(counts) - counts
    pair_point = np.repeat(lo - first_pair, counts) + np.arange(int(counts.sum()))
    diff = centers[pair_agent] - sorted_points[pair_point]
    close = np.sqrt(diff[:, 0] * diff[:, 0] + diff[:, 1] * diff[:, 1]) < LANE_AGENT_MAX_DISTANCE_M
    keep[pair_agent[close]] = True
    focal = agent_starts[:-1][np.diff(agent_starts) > 0]
    keep[focal] = True
    if always is not None:
        keep |= always
    return keep
