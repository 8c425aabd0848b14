"""The shared optimiser and schedule: who is decayed, and the learning rate per epoch."""

from __future__ import annotations

import math

import pytest

from fmae_eval.models import ForecastModel, PretrainModel
from fmae_eval.models.sizes import forecast_config, pretrain_config
from trainers.config import Recipe
from trainers.optim import build_optimizer, decay_split, lr_at


def test_weight_decay_only_on_linear_conv_and_attention_weights() -> None:
    model = ForecastModel(forecast_config("tiny"))
    decayed, undecayed = decay_split(model)
    decayed, undecayed = set(decayed), set(undecayed)
    for name in ("blocks.0.attn.in_proj_weight", "blocks.0.attn.out_proj.weight", "blocks.0.mlp.fc1.weight",
                 "hist_embed.levels.0.blocks.0.attn.qkv.weight", "hist_embed.embed.proj.weight",
                 "lane_embed.first_conv.0.weight", "pos_embed.0.weight", "decoder.multimodal_proj.weight"):
        assert name in decayed, name
    for name in ("blocks.0.attn.in_proj_bias", "blocks.0.norm1.weight", "norm.weight", "actor_type_embed",
                 "lane_type_embed", "hist_embed.levels.0.blocks.0.attn.rpb", "lane_embed.first_conv.1.weight",
                 "lane_embed.first_conv.1.bias", "pos_embed.0.bias", "hist_embed.norm0.weight"):
        assert name in undecayed, name
    assert all(n.endswith("weight") for n in decayed)


def test_mask_tokens_are_not_decayed_and_groups_carry_the_rate() -> None:
    model = PretrainModel(pretrain_config("tiny"))
    _, undecayed = decay_split(model)
    assert {"history_mask_token", "future_mask_token", "lane_mask_token"} <= set(undecayed)
    optimizer = build_optimizer(model, Recipe())
    assert [g["weight_decay"] for g in optimizer.param_groups] == [1e-4, 0.0]
    assert sum(len(g["params"]) for g in optimizer.param_groups) == len(list(model.parameters()))


def test_warmup_then_cosine_to_min_lr() -> None:
    recipe = Recipe()  # 60 epochs, 10 warm-up, 1e-3 -> 1e-6
    assert lr_at(0, recipe) == pytest.approx(1e-4)
    assert lr_at(9, recipe) == pytest.approx(1e-3)
    assert lr_at(10, recipe) == pytest.approx(1e-3)
    assert lr_at(35, recipe) == pytest.approx(1e-6 + 0.5 * (1e-3 - 1e-6))  # half way down the cosine
    assert lr_at(59, recipe) == pytest.approx(1e-6 + 0.5 * (1e-3 - 1e-6) * (1 + math.cos(math.pi * 49 / 50)))
    assert lr_at(59, recipe) < 3e-6
    values = [lr_at(e, recipe) for e in range(10, 60)]
    assert all(a > b for a, b in zip(values, values[1:]))


def test_all_warm_up_and_a_single_epoch() -> None:
    only_warmup = Recipe(epochs=2, warmup_epochs=2)
    assert [lr_at(e, only_warmup) for e in range(3)] == pytest.approx([5e-4, 1e-3, 1e-3])
    single = Recipe(epochs=1, warmup_epochs=0)
    assert lr_at(0, single) == pytest.approx(1e-3)
