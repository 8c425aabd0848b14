"""Every selection rule exercised on both sides, against the reference, on an edited real scenario.

Also the vectorised resampling and L-infinity test against av2's own functions, degenerate
boundaries included.
"""

from __future__ import annotations

import logging
import warnings
from pathlib import Path

import numpy as np
import pytest
from av2.geometry.interpolate import interp_arc
from av2.map.lane_segment import WPT_INFINITY_NORM_INTERP_NUM, LaneSegment
from av2.map.map_primitives import Polyline

from fmae_eval.database.db import connect
from fmae_eval.features import extract_features
from fmae_eval.features.constants import LANE_SEARCH_INTERP_POINTS, SCENE_RADIUS_M
from fmae_eval.features.lanes import interp_boundaries, lanes_in_box
from tests.features.helpers import assert_matches_reference
from tests.features.reference import reference_features
from tests.features.stress import RADIUS_TARGETS, off_lane_points, write_stress_scenario
from tests.helpers import ingest_into

REAL_LANES = 71
ADDED_LANES_SELECTED = 2  # the one crossing the box and the one leaving it


@pytest.fixture(scope="module")
def stress(real_scenario_dir: Path, tmp_path_factory: pytest.TempPathFactory):
    root = tmp_path_factory.mktemp("stress")
    targets = off_lane_points(real_scenario_dir)
    assert len(targets) == 3
    scenario_dir, moved = write_stress_scenario(real_scenario_dir, root / "val", targets)
    db = ingest_into(root / "stress.duckdb", scenario_dir)
    con = connect(db, read_only=True)
    try:
        sample = extract_features(con, [scenario_dir.name])[0]
    finally:
        con.close()
    return sample, reference_features(scenario_dir), moved, targets


def test_stress_scenario_matches_the_reference(stress) -> None:
    sample, expected, _, _ = stress
    assert_matches_reference(sample, expected)


def test_stress_scenario_exercises_every_rule(stress) -> None:
    sample, _, moved, off_lane = stress
    kept = set(sample["track_ids"])
    for track_id, (dx, dy) in moved.items():
        if np.hypot(dx, dy) > SCENE_RADIUS_M:
            assert track_id not in kept, f"track {track_id} at {np.hypot(dx, dy):.2f} m is beyond the radius"
        if (dx, dy) in off_lane:
            assert track_id not in kept, f"track {track_id} is 20 m from every lane"
    assert sum((dx, dy) in RADIUS_TARGETS and np.hypot(dx, dy) <= SCENE_RADIUS_M for dx, dy in moved.values()) == 2
    # crossing lane (no waypoint in the box) in; far, spike (only an unsampled tip inside) and
    # repeated-first-waypoint (NaN resampling) lanes out
    assert sample["lane_positions"].shape[0] == REAL_LANES + ADDED_LANES_SELECTED
    assert int(sample["lane_padding_mask"].any(dim=1).sum()) >= 4


def _random_polylines(rng: np.random.Generator, count: int) -> list[np.ndarray]:
    lines = []
    for _ in range(count):
        n = int(rng.integers(1, 25))
        line = np.cumsum(rng.normal(size=(n, 2)) * 20.0, axis=0) + rng.normal(size=2) * 100.0
        kind = rng.random()
        if n >= 2 and kind < 0.1:
            line[1] = line[0]  # zero first chord
        elif n >= 2 and kind < 0.2:
            line[-1] = line[-2]  # zero last chord
        elif n >= 3 and kind < 0.3:
            line[n // 2] = line[n // 2 - 1]  # zero chord inside
        elif kind < 0.35:
            line[:] = line[0]  # all points equal
        lines.append(line)
    return lines


def test_resampling_equals_av2_interp_arc() -> None:
    assert LANE_SEARCH_INTERP_POINTS == WPT_INFINITY_NORM_INTERP_NUM
    lines = _random_polylines(np.random.default_rng(3), 400)
    got = interp_boundaries(np.concatenate(lines), np.array([len(p) for p in lines]), LANE_SEARCH_INTERP_POINTS)
    for line, resampled in zip(lines, got):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            try:
                expected = interp_arc(LANE_SEARCH_INTERP_POINTS, line)
            except IndexError:  # one waypoint: av2's lane query falls back to the raw waypoint
                expected = np.repeat(line[:1], LANE_SEARCH_INTERP_POINTS, axis=0)
        np.testing.assert_allclose(resampled, expected, rtol=0, atol=1e-9)  # NaN where av2 has NaN


def test_box_test_equals_av2_lane_query(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.CRITICAL, logger="av2.map.lane_segment")  # av2 logs each fallback with a traceback
    rng = np.random.default_rng(5)
    lefts, rights = _random_polylines(rng, 300), _random_polylines(rng, 300)
    center = np.array([10.0, -20.0])
    radius = 60.0
    flat = np.concatenate(lefts + rights)
    lengths = np.array([len(p) for p in lefts + rights])
    got = lanes_in_box(flat, lengths, np.repeat(center[None], len(lefts), axis=0), radius)
    expected = []
    for i, (left, right) in enumerate(zip(lefts, rights)):
        segment = LaneSegment(
            id=i, is_intersection=False, lane_type="VEHICLE",
            right_lane_boundary=Polyline.from_array(np.pad(right, ((0, 0), (0, 1)))),
            left_lane_boundary=Polyline.from_array(np.pad(left, ((0, 0), (0, 1)))),
            right_mark_type="NONE", left_mark_type="NONE", predecessors=[], successors=[],
        )
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            expected.append(segment.is_within_l_infinity_norm_radius(center, radius))
    assert got.tolist() == expected
    assert 0 < sum(expected) < len(expected)
    assert any(min(len(a), len(b)) == 1 for a, b in zip(lefts, rights))  # av2's raw-waypoint fallback ran


def test_lane_distance_rule_equals_brute_force() -> None:
    from fmae_eval.features.agents import near_lane_mask
    from fmae_eval.features.lanes import LaneFeatures

    rng = np.random.default_rng(11)
    agents_per_scene, lanes_per_scene = [7, 1, 30, 12], [3, 4, 0, 9]
    centers = rng.uniform(-150, 150, size=(sum(agents_per_scene), 2))
    centers[rng.random(len(centers)) < 0.2] = rng.integers(-30, 30, size=2) * 5.0  # on cell edges
    positions = rng.uniform(-150, 150, size=(sum(lanes_per_scene), 20, 2))
    positions[rng.random(positions.shape[:2]) < 0.1] = 0.0  # padded points
    agent_scene = np.repeat(np.arange(4), agents_per_scene)
    agent_starts = np.concatenate([[0], np.cumsum(agents_per_scene)])
    lane_starts = np.concatenate([[0], np.cumsum(lanes_per_scene)])
    # an agent just inside and one just outside the limit from a lane point of scene 0
    centers[1] = positions[0, 5] + [4.999, 0.0]
    centers[2] = positions[0, 5] + [0.0, -5.001]
    lanes = LaneFeatures(lane_starts=lane_starts, positions=positions, centers=positions[:, 0],
                         angles=np.zeros(len(positions)), attr=np.zeros((len(positions), 3)),
                         padding_mask=np.zeros(positions.shape[:2], bool), bad_type_scenes=np.zeros(0, np.int64))
    got = near_lane_mask(centers, agent_scene, agent_starts, lanes)
    expected = []
    for s in range(4):
        points = positions[lane_starts[s] : lane_starts[s + 1]].reshape(-1, 2)
        for a in range(agent_starts[s], agent_starts[s + 1]):
            near = len(points) > 0 and np.linalg.norm(points - centers[a], axis=1).min() < 5.0
            expected.append(a == agent_starts[s] or near)
    assert got.tolist() == expected
    assert got[1]
    assert 0 < sum(expected) < len(expected)
