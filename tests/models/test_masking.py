"""Invariants of the pre-training masks over many random draws."""

from __future__ import annotations

import math

import pytest
import torch

from fmae_eval.models import PretrainModel, collate
from fmae_eval.models.masking import SceneMask, pack_visible, sample_scene_mask, unpack_into

from .helpers import TINY_PRETRAIN, random_sample


def random_scenes(g, batch=64, max_agents=12, max_lanes=15):
    num_agents = torch.randint(1, max_agents + 1, (batch,), generator=g)
    num_lanes = torch.randint(0, max_lanes + 1, (batch,), generator=g)
    agent_valid = torch.arange(max_agents)[None] < num_agents[:, None]
    lane_valid = torch.arange(max_lanes)[None] < num_lanes[:, None]
    has_future = (torch.rand(batch, max_agents, generator=g) < 0.7) & agent_valid
    has_future[:, 0] = True
    noise = torch.rand(batch, max_agents, generator=g) < 0.5  # garbage on padded agents must not count
    return agent_valid, has_future | (noise & ~agent_valid), lane_valid


@pytest.mark.parametrize("history_ratio,lane_ratio", [(0.5, 0.5), (0.4, 0.5), (0.0, 0.0), (1.0, 1.0), (0.75, 0.3)])
def test_masks_are_complementary_with_the_configured_ratios(history_ratio, lane_ratio):
    g = torch.Generator().manual_seed(11)
    for _ in range(20):  # 20 draws x 64 scenes
        agent_valid, has_future, lane_valid = random_scenes(g)
        mask = sample_scene_mask(agent_valid, has_future, lane_valid, history_ratio, lane_ratio, g)
        future = has_future & agent_valid
        hist, fut = mask.history_visible, mask.future_visible
        # an agent with a future shows exactly one of history and future
        assert torch.equal((hist ^ fut)[future], torch.ones(int(future.sum()), dtype=torch.bool))
        # one without a future always shows its history; padded agents show nothing
        assert hist[agent_valid & ~future].all() and not fut[agent_valid & ~future].any()
        assert not (hist | fut)[~agent_valid].any()
        assert not mask.lane_visible[~lane_valid].any()
        for b in range(agent_valid.shape[0]):
            n = int(future[b].sum())
            assert int(fut[b].sum()) == math.floor(n * history_ratio + 1e-9)  # hidden histories
            m = int(lane_valid[b].sum())
            assert m - int(mask.lane_visible[b].sum()) == math.floor(m * lane_ratio + 1e-9)


def test_each_agent_is_equally_likely_to_be_hidden():
    g = torch.Generator().manual_seed(5)
    rows, agents = 4000, 10
    valid = torch.ones(rows, agents, dtype=torch.bool)
    mask = sample_scene_mask(valid, valid, valid, 0.4, 0.5, g)
    share = mask.future_visible.float().mean(0)
    assert torch.allclose(share, torch.full((agents,), 0.4), atol=0.04)
    assert torch.allclose(mask.lane_visible.float().mean(0), torch.full((agents,), 0.5), atol=0.04)


def test_masks_are_reproducible_with_a_generator():
    valid = torch.ones(8, 10, dtype=torch.bool)
    a = sample_scene_mask(valid, valid, valid, 0.5, 0.5, torch.Generator().manual_seed(3))
    b = sample_scene_mask(valid, valid, valid, 0.5, 0.5, torch.Generator().manual_seed(3))
    assert torch.equal(a.token_visible(), b.token_visible())


def test_pack_and_unpack_round_trip():
    g = torch.Generator().manual_seed(0)
    tokens = torch.randn(3, 7, 4, generator=g)
    visible = torch.rand(3, 7, generator=g) < 0.5
    visible[:, 0] = True
    layout = pack_visible(tokens, visible)
    assert layout.tokens.shape[1] == int(visible.sum(1).max())
    for b in range(3):
        n = int(visible[b].sum())
        assert torch.equal(layout.tokens[b, :n], tokens[b][visible[b]])
        assert layout.key_padding_mask[b].tolist() == [False] * n + [True] * (layout.tokens.shape[1] - n)
    background = torch.zeros_like(tokens)
    restored = unpack_into(background, layout.tokens, layout)
    assert torch.equal(restored[visible], tokens[visible]) and (restored[~visible] == 0).all()


def test_model_masks_and_losses_ignore_padded_and_visible_agents():
    g = torch.Generator().manual_seed(9)
    batch = collate([random_sample(5, 6, g), random_sample(9, 12, g)])
    torch.manual_seed(0)
    model = PretrainModel(TINY_PRETRAIN).eval()
    with torch.no_grad():
        out = model(batch, generator=torch.Generator().manual_seed(1))
        real = ~batch["x_key_padding_mask"]
        assert not (out["history_visible"] | out["future_visible"])[~real].any()
        assert not out["lane_visible"][batch["lane_key_padding_mask"]].any()
        mask = model.sample_mask(batch, torch.Generator().manual_seed(1))
        assert torch.equal(mask.token_visible(), torch.cat([out["history_visible"], out["future_visible"], out["lane_visible"]], 1))
        # x_positions is only a target: changing it where history is visible or the agent is padded changes nothing
        shown_or_padded = out["history_visible"] | ~real
        changed = dict(batch, x_positions=batch["x_positions"] + 100.0 * shown_or_padded[..., None, None])
        again = model(changed, mask=mask)
        torch.testing.assert_close(again["history_loss"], out["history_loss"])
        hidden = dict(batch, x_positions=batch["x_positions"] + 100.0 * ~shown_or_padded[..., None, None])
        assert model(hidden, mask=mask)["history_loss"] > out["history_loss"] + 10.0


def test_a_given_mask_must_fit_the_batch():
    g = torch.Generator().manual_seed(2)
    batch = collate([random_sample(2, 3, g), random_sample(4, 5, g)])
    model = PretrainModel(TINY_PRETRAIN)
    mask = model.sample_mask(batch, g)
    shows_padding = SceneMask(mask.history_visible | batch["x_key_padding_mask"], mask.future_visible, mask.lane_visible)
    with pytest.raises(ValueError, match="padded"):
        model(batch, mask=shows_padding)
    with pytest.raises(ValueError, match="fit"):
        model(batch, mask=SceneMask(mask.history_visible[:, :1], mask.future_visible, mask.lane_visible))
