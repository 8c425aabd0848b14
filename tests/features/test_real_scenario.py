"""The real AV2 scenario: the extractor against the reference implementation and known counts."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from fmae_eval.database.db import connect
from fmae_eval.features import extract_features
from tests.features.helpers import assert_matches_reference
from tests.features.reference import reference_features
from tests.helpers import REAL_SCENARIO_ID

FOCAL_TRACK_ID = "138951"


@pytest.fixture(scope="module")
def sample(real_db: Path) -> dict:
    con = connect(real_db, read_only=True)
    try:
        return extract_features(con, [REAL_SCENARIO_ID])[0]
    finally:
        con.close()


@pytest.fixture(scope="module")
def expected(real_scenario_dir: Path) -> dict:
    return reference_features(real_scenario_dir)


def test_matches_the_reference_implementation(sample: dict, expected: dict) -> None:
    assert_matches_reference(sample, expected)


def test_focal_track_first_and_local_frame(sample: dict) -> None:
    assert sample["track_ids"][0] == FOCAL_TRACK_ID
    assert sample["scenario_id"] == REAL_SCENARIO_ID and sample["city"] == "austin"
    assert torch.equal(sample["x_positions"][0, 49], torch.zeros(2))
    assert torch.equal(sample["x_centers"][0], torch.zeros(2))
    assert float(sample["x_angles"][0, 49]) == 0.0
    assert not sample["x_padding_mask"][0].any()  # the focal track is observed for all 110 steps
    assert sample["x_attr"][0].tolist() == [0, 3, 0]  # vehicle, focal category, vehicle/bus
    np.testing.assert_allclose(sample["origin"].numpy(), [-421.9219, 1445.4825], atol=1e-3)


def test_agent_and_lane_counts(sample: dict, real_db: Path) -> None:
    """58 tracks; those at the current step within 150 m, then those near a kept lane; 71 lanes."""
    con = connect(real_db, read_only=True)
    try:
        candidates = con.execute(
            "with o as (select position_x x, position_y y from object_states where track_id = ? and timestep = 49) "
            "select count(*), count(*) filter (sqrt((s.position_x - o.x) ** 2 + (s.position_y - o.y) ** 2) <= 150) "
            "from object_states s, o where s.timestep = 49",
            [FOCAL_TRACK_ID],
        ).fetchall()[0]
    finally:
        con.close()
    assert candidates == (25, 20)  # 25 tracks at the current step, 20 within 150 m
    assert len(sample["track_ids"]) == 20  # all 20 are within 5 m of a lane point
    assert sample["lane_positions"].shape[0] == 71  # every lane segment of the map reaches the 150 m box
    assert int(sample["lane_padding_mask"].any(dim=1).sum()) == 3  # three of them leave it
    no_future = sample["x_attr"][:, 0] >= 5
    assert sample["x_padding_mask"][no_future][:, 50:].all()
