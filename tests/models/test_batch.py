"""The sample contract, collate and the random sample generator."""

from __future__ import annotations

import pytest
import torch

from fmae_eval.constants import (
    AV2_CURRENT_TIMESTEP_INDEX,
    AV2_HISTORY_NUM_TIMESTEPS,
    AV2_SCENARIO_NUM_TIMESTEPS,
    CENTERLINE_NUM_POINTS,
)
from fmae_eval.models.batch import (
    AGENT_FIELDS,
    LANE_FIELDS,
    SampleError,
    collate,
    validate_sample,
)

from .helpers import random_sample


@pytest.fixture
def samples():
    g = torch.Generator().manual_seed(1)
    return [random_sample(3, 4, g, "a"), random_sample(6, 9, g, "b"), random_sample(1, 0, g, "c")]


def test_random_sample_follows_the_contract():
    g = torch.Generator().manual_seed(7)
    s = random_sample(12, 8, g)
    assert validate_sample(s) == (12, 8)
    pad = s["x_padding_mask"]
    assert not pad[:, AV2_CURRENT_TIMESTEP_INDEX].any()  # every agent is seen now
    assert torch.equal(s["x_centers"], s["x_positions"][:, AV2_CURRENT_TIMESTEP_INDEX])
    assert torch.equal(s["x_centers"][0], torch.zeros(2)) and float(s["x_angles"][0, AV2_CURRENT_TIMESTEP_INDEX]) == 0.0
    hist_pad = pad[:, :AV2_HISTORY_NUM_TIMESTEPS]
    assert (s["x"][:, 0] == 0).all()
    assert (s["x"][:, 1:][hist_pad[:, 1:] | hist_pad[:, :-1]] == 0).all()
    assert (s["y"][pad[:, AV2_HISTORY_NUM_TIMESTEPS:]] == 0).all()
    no_future_types = s["x_attr"][:, 0] >= 5
    assert pad[no_future_types][:, AV2_HISTORY_NUM_TIMESTEPS:].all()
    lanes = s["lane_positions"]
    assert (lanes[s["lane_padding_mask"]] == 0).all()
    mid = CENTERLINE_NUM_POINTS // 2
    torch.testing.assert_close(s["lane_centers"], (lanes[:, mid - 1] + lanes[:, mid]) / 2)
    assert not s["lane_padding_mask"].all(dim=1).any()


def test_collate_pads_with_fully_masked_entries(samples):
    batch = collate(samples)
    for key, (shape, dtype) in AGENT_FIELDS.items():
        assert batch[key].shape == (3, 6, *shape) and batch[key].dtype == dtype
    for key, (shape, dtype) in LANE_FIELDS.items():
        assert batch[key].shape == (3, 9, *shape) and batch[key].dtype == dtype
    assert batch["num_actors"].tolist() == [3, 6, 1]
    assert batch["num_lanes"].tolist() == [4, 9, 0]
    assert batch["x_key_padding_mask"].tolist()[0] == [False] * 3 + [True] * 3
    assert batch["x_padding_mask"][0, 3:].all() and batch["lane_padding_mask"][2].all()
    assert batch["lane_key_padding_mask"][0].tolist() == [False] * 4 + [True] * 5
    assert (batch["x"][0, 3:] == 0).all() and (batch["lane_positions"][0, 4:] == 0).all()
    assert torch.equal(batch["x"][1], samples[1]["x"])
    assert batch["origin"].shape == (3, 2) and batch["theta"].shape == (3,)
    assert batch["scenario_id"] == ["a", "b", "c"]
    assert batch["x_padding_mask"].shape[-1] == AV2_SCENARIO_NUM_TIMESTEPS


def test_collate_always_has_a_lane_slot():
    g = torch.Generator().manual_seed(2)
    batch = collate([random_sample(2, 0, g)])
    assert batch["lane_positions"].shape[1] == 1 and batch["lane_key_padding_mask"].all()


def test_collate_carries_extra_keys_as_lists(samples):
    samples[0]["track_ids"] = ["focal", "x", "y"]
    batch = collate(samples)
    assert batch["track_ids"] == [["focal", "x", "y"], None, None]


@pytest.mark.parametrize(
    "key,value,message",
    [
        ("x_attr", lambda s: s["x_attr"].long(), "dtype"),
        ("x", lambda s: s["x"][:, :10], "shape"),
        ("lane_centers", lambda s: s["lane_centers"][:2], "shape"),
        ("y", lambda s: None, "missing"),
        ("theta", lambda s: torch.zeros(1), "theta"),
    ],
)
def test_validate_sample_names_the_problem(key, value, message):
    g = torch.Generator().manual_seed(3)
    s = random_sample(3, 4, g, "scn-42")
    s[key] = value(s)
    with pytest.raises(SampleError, match=message) as err:
        collate([s])
    assert "scn-42" in str(err.value) and key in str(err.value)


def test_empty_collate_is_an_error():
    with pytest.raises(ValueError):
        collate([])
