"""Training on mixed-size batches computes what the paper's code computes (docs/training.md "Where the paper's
code departs from its text"), and the two options change it; for both training paths, the models'
reference modules and their fast rewrite (``training_forward``, what the trainers run).

The references below are written from the description of the paper's code, with the models'
modules (whose parameters are the paper's): the lane embedding runs over every lane slot of the
padded batch, so in train mode its BatchNorm statistics include the zero-filled padded slots; the
MAE encoder packs the visible histories, futures and lanes group by group, each zero-padded to its
largest count in the batch, and passes a float key-padding mask (1.0 on padded slots) that
``nn.MultiheadAttention`` adds to the attention scores.
"""

from __future__ import annotations

import dataclasses

import pytest
import torch
from torch import Tensor

from fmae_eval.constants import AV2_CURRENT_TIMESTEP_INDEX, AV2_HISTORY_NUM_TIMESTEPS
from fmae_eval.models import ForecastModel, PretrainModel, collate
from fmae_eval.models.fast import FastTraining, inference, training_forward
from fmae_eval.models.fast.train_fast import zero_gradient_parameters
from trainers.losses import forecast_loss

from .helpers import TINY_FORECAST, TINY_PRETRAIN, random_sample

LOSS_RTOL = 1e-5
GRAD_RTOL = 1e-3
# Gradients that are zero in exact arithmetic (train_fast.zero_gradient_parameters: biases before a
# train-mode BatchNorm, the mode-logit bias) must be below this share of the largest gradient norm.
ZERO_GRAD = 1e-5
SEED = 7  # drop path (and nothing else) draws from the global RNG


_TRAINING = {"path": "reference"}  # the path every model the tests train steps on (``_forward``)


@pytest.fixture(params=["reference", "fast", "fast-torch-products"], autouse=True)
def training_path(request, monkeypatch):
    """Every model the tests build trains on this path; the fast one with its float32 products through
    oneDNN (where torch has it: ``fmae_eval.models.fast.inference.linear``) and through torch's own."""
    if request.param == "fast-torch-products":
        monkeypatch.setattr(inference, "ONEDNN", False)
    elif request.param == "fast" and not inference.ONEDNN:
        pytest.skip("this torch build has no oneDNN linear: the fast path's products are torch's own")
    monkeypatch.setitem(_TRAINING, "path", request.param)
    return request.param


def _forward(model):
    """What a training step calls for ``model`` on the path under test: the model itself (its reference
    modules) or its fast training path."""
    return model if _TRAINING["path"] == "reference" else training_forward(model)


@pytest.fixture(scope="module")
def batch():
    g = torch.Generator().manual_seed(3)
    sizes = [(3, 4), (8, 11), (5, 2), (1, 7)]  # agents and lanes differ between scenarios
    return collate([random_sample(n, m, g, f"s{i}") for i, (n, m) in enumerate(sizes)])


# ---- the paper code's computation, written from its description ----

def _history_features(batch) -> Tensor:
    observed = ~batch["x_padding_mask"][..., :AV2_HISTORY_NUM_TIMESTEPS]
    return torch.cat([batch["x"], batch["x_velocity_diff"].unsqueeze(-1), observed.unsqueeze(-1).float()], dim=-1)


def _future_features(batch) -> Tensor:
    observed = ~batch["x_padding_mask"][..., AV2_HISTORY_NUM_TIMESTEPS:]
    return torch.cat([batch["y"], observed.unsqueeze(-1).float()], dim=-1)


def _lane_features(batch) -> Tensor:
    offsets = batch["lane_positions"] - batch["lane_centers"].unsqueeze(-2)
    return torch.cat([offsets, (~batch["lane_padding_mask"]).unsqueeze(-1).float()], dim=-1)


def _embed_real(module, features: Tensor, real: Tensor, dim: int) -> Tensor:
    b, n = real.shape
    out = features.new_zeros(b * n, dim)
    out[real.reshape(-1)] = module(features.reshape(b * n, *features.shape[2:])[real.reshape(-1)])
    return out.view(b, n, dim)


def _embed_lanes(model, batch, dim: int, every_slot: bool) -> Tensor:
    features = _lane_features(batch)
    if every_slot:  # the paper: all B * M slots, padded ones zero-filled
        b, m = features.shape[:2]
        return model.lane_embed(features.reshape(b * m, *features.shape[2:])).view(b, m, dim)
    return _embed_real(model.lane_embed, features, ~batch["lane_key_padding_mask"], dim)


def _positions(batch) -> tuple[Tensor, Tensor]:
    def pos(centers, angles):
        return torch.cat([centers, angles.cos().unsqueeze(-1), angles.sin().unsqueeze(-1)], dim=-1)

    return (pos(batch["x_centers"], batch["x_angles"][..., AV2_CURRENT_TIMESTEP_INDEX]),
            pos(batch["lane_centers"], batch["lane_angles"]))


def paper_forecast(model: ForecastModel, batch, every_lane_slot: bool = True) -> dict[str, Tensor]:
    dim = model.config.encoder.embed_dim
    agents = ~batch["x_key_padding_mask"]
    n = agents.shape[1]
    actors = _embed_real(model.hist_embed, _history_features(batch), agents, dim)
    actors = actors + model.actor_type_embed[batch["x_attr"][..., 2].long()]
    lanes = _embed_lanes(model, batch, dim, every_lane_slot) + model.lane_type_embed
    agent_pos, lane_pos = _positions(batch)
    x = torch.cat([actors, lanes], dim=1) + model.pos_embed(torch.cat([agent_pos, lane_pos], dim=1))
    key_padding_mask = torch.cat([batch["x_key_padding_mask"], batch["lane_key_padding_mask"]], dim=1)
    for block in model.blocks:
        x = block(x, key_padding_mask)
    x = model.norm(x)
    y_hat, pi = model.decoder(x[:, 0])
    others = model.dense_predictor(x[:, 1:n]).view(x.shape[0], n - 1, -1, 2)
    return {"y_hat": y_hat, "pi": pi, "y_hat_others": others}


def _pad_groups(groups: list[list[Tensor]], dim: int) -> tuple[Tensor, Tensor]:
    """Per scenario, each group's rows packed and zero-padded to the group's largest count."""
    tokens, padding = [], []
    for rows_per_scenario in groups:
        width = max(r.shape[0] for r in rows_per_scenario)
        t = torch.stack([torch.cat([r, r.new_zeros(width - r.shape[0], dim)]) for r in rows_per_scenario])
        p = torch.stack([torch.arange(width) >= r.shape[0] for r in rows_per_scenario])
        tokens.append(t)
        padding.append(p)
    return torch.cat(tokens, dim=1), torch.cat(padding, dim=1)


def paper_pretrain(model: PretrainModel, batch, mask, every_lane_slot: bool = True,
                   float_mask: bool = True) -> dict[str, Tensor]:
    dim = model.config.encoder.embed_dim
    agents = ~batch["x_key_padding_mask"]
    lanes_real = ~batch["lane_key_padding_mask"]
    with_future = (~batch["x_padding_mask"][..., AV2_HISTORY_NUM_TIMESTEPS:]).any(-1) & agents
    b, n = agents.shape
    m = lanes_real.shape[1]
    types = model.actor_type_embed[batch["x_attr"][..., 2].long()]
    agent_pos, lane_pos = _positions(batch)
    hist = _embed_real(model.hist_embed, _history_features(batch), agents, dim) + types
    fut = _embed_real(model.future_embed, _future_features(batch), with_future, dim) + types
    lanes = _embed_lanes(model, batch, dim, every_lane_slot) + model.lane_type_embed
    positions = torch.cat([agent_pos, agent_pos, lane_pos], dim=1)
    tokens = torch.cat([hist, fut, lanes], dim=1) + model.pos_embed(positions)
    visible = torch.cat([mask.history_visible, mask.future_visible, mask.lane_visible], dim=1)
    bounds = [(0, n), (n, 2 * n), (2 * n, 2 * n + m)]
    if float_mask:  # the paper: groups packed apart, padding attended with +1
        groups = [[tokens[i, lo:hi][visible[i, lo:hi]] for i in range(b)] for lo, hi in bounds]
        x, padding = _pad_groups(groups, dim)
        key_padding_mask = padding.to(x.dtype)  # a float mask in the tokens' dtype (float64 too)
        sources = [torch.cat([torch.arange(lo, hi)[visible[i, lo:hi]] for lo, hi in bounds]) for i in range(b)]
        group_widths = [max(int(visible[i, lo:hi].sum()) for i in range(b)) for lo, hi in bounds]
        slots = [torch.cat([torch.arange(int(visible[i, lo:hi].sum())) + sum(group_widths[:g])
                            for g, (lo, hi) in enumerate(bounds)]) for i in range(b)]
    else:  # excluded: all visible tokens of a scenario packed together, padding ignored
        rows = [tokens[i][visible[i]] for i in range(b)]
        x, padding = _pad_groups([rows], dim)
        key_padding_mask = padding
        sources = [torch.arange(2 * n + m)[visible[i]] for i in range(b)]
        slots = [torch.arange(int(visible[i].sum())) for i in range(b)]
    for block in model.blocks:
        x = block(x, key_padding_mask)
    x = model.decoder_embed(model.norm(x))
    decoded = torch.cat([model.history_mask_token.expand(b, n, dim), model.future_mask_token.expand(b, n, dim),
                         model.lane_mask_token.expand(b, m, dim)], dim=1)
    decoded = torch.stack([decoded[i].index_put((sources[i],), x[i, slots[i]]) for i in range(b)])
    decoded = decoded + model.decoder_pos_embed(positions)
    decoder_padding = torch.cat([~agents, ~with_future, ~lanes_real], dim=1)
    for block in model.decoder_blocks:
        decoded = block(decoded, decoder_padding)
    decoded = model.decoder_norm(decoded)
    x_hat = model.history_pred(decoded[:, :n]).view(b, n, -1, 2)
    y_hat = model.future_pred(decoded[:, n : 2 * n]).view(b, n, -1, 2)
    lane_hat = model.lane_pred(decoded[:, 2 * n :]).view(b, m, -1, 2)
    return model._losses(batch, mask, x_hat, y_hat, lane_hat)


# ---- comparisons ----

def _step(model, loss_of) -> tuple[dict[str, Tensor], dict[str, Tensor], dict[str, Tensor], set[str]]:
    """Losses, gradients and BatchNorm running statistics after one train-mode forward + backward."""
    model.train()
    model.zero_grad(set_to_none=True)
    torch.manual_seed(SEED)
    losses = loss_of(model)
    losses["loss"].backward()
    grads = {name: p.grad.clone() for name, p in model.named_parameters() if p.grad is not None}
    stats = {name: b.clone() for name, b in model.named_buffers() if "running" in name}
    return ({k: v.detach() for k, v in losses.items() if k.endswith("loss")}, grads, stats,
            zero_gradient_parameters(model))


def _copies(cls, config, *more_configs):
    torch.manual_seed(0)
    first = cls(config)
    models = [first]
    for other in more_configs:
        model = cls(other)
        model.load_state_dict(first.state_dict())
        models.append(model)
    return models


def _assert_same(a, b) -> None:
    losses_a, grads_a, stats_a, _ = a
    losses_b, grads_b, stats_b, zeros = b
    for key in losses_b:
        torch.testing.assert_close(losses_a[key], losses_b[key], rtol=LOSS_RTOL, atol=1e-7)
    assert grads_a.keys() == grads_b.keys()
    zero = ZERO_GRAD * max(float(g.norm()) for g in grads_b.values())
    for name in grads_b:
        if name in zeros:
            assert max(float(grads_a[name].norm()), float(grads_b[name].norm())) < zero, f"{name}: not zero"
            continue
        err = float((grads_a[name] - grads_b[name]).norm())
        assert err <= GRAD_RTOL * float(grads_b[name].norm()), f"{name}: gradient differs by {err:.3g}"
    for name in stats_b:
        torch.testing.assert_close(stats_a[name], stats_b[name], rtol=1e-5, atol=1e-6)


def _assert_differ(a, b, grad_prefix: str) -> None:
    losses_a, grads_a, _, _ = a
    losses_b, grads_b, _, zeros = b
    assert not torch.allclose(losses_a["loss"], losses_b["loss"], rtol=LOSS_RTOL, atol=0.0)
    changed = [n for n in grads_b if n.startswith(grad_prefix) and n not in zeros
               and float((grads_a[n] - grads_b[n]).norm()) > GRAD_RTOL * float(grads_b[n].norm())]
    assert changed, f"no gradient of {grad_prefix}* changed"


def _forecast_loss(batch, paper: bool = False, every_lane_slot: bool = True):
    def run(model):
        out = paper_forecast(model, batch, every_lane_slot) if paper else _forward(model)(batch)
        return forecast_loss(out, batch)
    return run


def _pretrain_loss(batch, mask, paper: bool = False, **options):
    def run(model):
        return paper_pretrain(model, batch, mask, **options) if paper else _forward(model)(batch, mask=mask)
    return run


def test_the_batch_mixes_sizes(batch):
    assert batch["x_key_padding_mask"].any() and batch["lane_key_padding_mask"].any()
    assert TINY_FORECAST.encoder.drop_path > 0.0  # train mode with the paper's drop path


def test_forecast_training_is_the_paper_codes(batch):
    model, = _copies(ForecastModel, TINY_FORECAST)
    reference = _step(model, _forecast_loss(batch, paper=True))
    model.load_state_dict(_copies(ForecastModel, TINY_FORECAST)[0].state_dict())  # running stats as before
    _assert_same(_step(model, _forecast_loss(batch)), reference)


def test_bn_real_lanes_only_changes_forecast_training(batch):
    option = dataclasses.replace(TINY_FORECAST, encoder=dataclasses.replace(TINY_FORECAST.encoder,
                                                                            bn_real_lanes_only=True))
    default, corrected = _copies(ForecastModel, TINY_FORECAST, option)
    paper = _step(default, _forecast_loss(batch))
    real_only = _step(corrected, _forecast_loss(batch))
    _assert_differ(real_only, paper, "lane_embed.")
    fresh, = _copies(ForecastModel, option)
    _assert_same(real_only, _step(fresh, _forecast_loss(batch, paper=True, every_lane_slot=False)))


def _mask(model: PretrainModel, batch):
    return model.sample_mask(batch, torch.Generator().manual_seed(11))


def test_pretrain_training_is_the_paper_codes(batch):
    model, = _copies(PretrainModel, TINY_PRETRAIN)
    mask = _mask(model, batch)
    reference = _step(model, _pretrain_loss(batch, mask, paper=True))
    model, = _copies(PretrainModel, TINY_PRETRAIN)
    _assert_same(_step(model, _pretrain_loss(batch, mask)), reference)


def test_pretrain_options_change_training(batch):
    bn_option = dataclasses.replace(TINY_PRETRAIN, encoder=dataclasses.replace(TINY_PRETRAIN.encoder,
                                                                               bn_real_lanes_only=True))
    mask_option = dataclasses.replace(TINY_PRETRAIN, mae_exclude_padding=True)
    default, bn_model, mask_model = _copies(PretrainModel, TINY_PRETRAIN, bn_option, mask_option)
    mask = _mask(default, batch)
    paper = _step(default, _pretrain_loss(batch, mask))

    real_only = _step(bn_model, _pretrain_loss(batch, mask))
    _assert_differ(real_only, paper, "lane_embed.")
    fresh, = _copies(PretrainModel, bn_option)
    _assert_same(real_only, _step(fresh, _pretrain_loss(batch, mask, paper=True, every_lane_slot=False)))

    excluded = _step(mask_model, _pretrain_loss(batch, mask))
    _assert_differ(excluded, paper, "blocks.")
    fresh, = _copies(PretrainModel, mask_option)
    _assert_same(excluded, _step(fresh, _pretrain_loss(batch, mask, paper=True, float_mask=False)))


def test_eval_mode_is_the_same_whatever_the_options(batch):
    option = dataclasses.replace(TINY_FORECAST, encoder=dataclasses.replace(TINY_FORECAST.encoder,
                                                                            bn_real_lanes_only=True))
    default, corrected = _copies(ForecastModel, TINY_FORECAST, option)
    with torch.no_grad():
        a, b = default.eval()(batch), corrected.eval()(batch)
    torch.testing.assert_close(a["y_hat"], b["y_hat"])
    torch.testing.assert_close(a["pi"], b["pi"])


def test_the_fast_path_is_the_one_taken(batch, training_path):
    from fmae_eval.models.fast import train_fast

    for cls, config in ((ForecastModel, TINY_FORECAST), (PretrainModel, TINY_PRETRAIN)):
        model = cls(config).train()
        assert isinstance(_forward(model), FastTraining) == (training_path != "reference")
        assert train_fast.applies(model, batch)
