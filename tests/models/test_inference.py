"""The fast inference path (``fast_forecaster``, eval mode, no autograd) against the reference.

The reference is the models' own modules, the training-time code; both see the
same batches, collated from scenarios of varied sizes so that agents and lanes
are padded.
"""

from __future__ import annotations

import dataclasses

import pytest
import torch
from torch import nn

from fmae_eval.models import ForecastModel, collate, fast_forecaster
from fmae_eval.models.config import AgentEmbeddingConfig, ForecastConfig
from fmae_eval.models.fast import inference
from fmae_eval.models.fast.agent_inference import (
    agent_embedding_fast,
    compose_head,
    level_lengths,
    plan,
)
from fmae_eval.models.fast.lane_inference import lane_embedding_fast
from fmae_eval.models.nets.agent_embedding import AgentEmbedding
from fmae_eval.models.nets.layers import LaneEmbedding
from fmae_eval.models.nets.neighborhood_attention import NeighborhoodAttention1D

from .helpers import (
    TINY_ENCODER,
    TINY_FORECAST,
    official_shapes,
    random_sample,
    random_state_dict,
)

TOLERANCE = 1e-5
SIZES = [(1, 1), (3, 4), (8, 11), (2, 0), (13, 7), (5, 20)]  # (agents, lanes) per scenario


@pytest.fixture(params=[True, False], ids=["onednn", "torch-linear"])
def products(request, monkeypatch):
    """The fast path's products through oneDNN (where torch has it) and through torch's own."""
    if request.param and not inference._onednn_available():
        pytest.skip("this torch build has no oneDNN linear (torch.ops.mkldnn._linear_pointwise)")
    monkeypatch.setattr(inference, "ONEDNN", request.param)
    return request.param


def _close(fast, reference, tolerance=TOLERANCE):
    torch.testing.assert_close(fast, reference, atol=tolerance, rtol=tolerance)


def _scenes(sizes=SIZES, seed=3):
    g = torch.Generator().manual_seed(seed)
    return [random_sample(n, m, g, f"s{i}") for i, (n, m) in enumerate(sizes)]


def _perturb(model: torch.nn.Module, seed: int = 0) -> torch.nn.Module:
    """Give BatchNorm statistics and affines and the relative position biases values that matter."""
    g = torch.Generator().manual_seed(seed)

    def randn(t):
        return torch.randn(t.shape, generator=g, dtype=t.dtype)

    with torch.no_grad():
        for module in model.modules():
            if isinstance(module, nn.BatchNorm1d):
                module.running_mean.copy_(randn(module.running_mean) * 0.5)
                module.running_var.copy_(torch.rand(module.running_var.shape, generator=g) + 0.5)
                module.weight.copy_(1.0 + randn(module.weight) * 0.2)
                module.bias.copy_(randn(module.bias) * 0.2)
            elif isinstance(module, NeighborhoodAttention1D):
                module.rpb.copy_(randn(module.rpb) * 0.5)
    return model.eval()


def _random_biases(model: torch.nn.Module, seed: int = 0) -> torch.nn.Module:
    """Nonzero values for every bias (the paper's init zeroes Linear and attention biases), so that
    rewrites moving biases (past a softmax, a max, into a product) are exercised."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, parameter in model.named_parameters():
            if name.endswith("bias") and parameter.ndim == 1:
                parameter.copy_(torch.randn(parameter.shape, generator=g, dtype=parameter.dtype) * 0.5)
    return model


def _both(model, batch, method="forward"):
    with torch.inference_mode():
        fast = getattr(fast_forecaster(model), method)(batch)
        reference = model(batch)
    if method == "forecast_focal":
        reference = {"y_hat": reference["y_hat"], "pi": reference["pi"]}
    return fast, reference


def _check_forecast(fast, reference, batch, tolerance=TOLERANCE):
    _close(fast["y_hat"], reference["y_hat"], tolerance)
    _close(fast["pi"], reference["pi"], tolerance)
    real_others = ~batch["x_key_padding_mask"][:, 1:]
    assert fast["y_hat_others"].shape == reference["y_hat_others"].shape
    _close(fast["y_hat_others"][real_others], reference["y_hat_others"][real_others], tolerance)
    assert torch.all(fast["y_hat_others"][~real_others] == 0)


@pytest.mark.parametrize("config", [TINY_FORECAST, pytest.param(ForecastConfig(), marks=pytest.mark.slow)],
                         ids=["tiny", "paper"])
@pytest.mark.parametrize("batch_size", [1, 2, 6])
def test_forecast_fast_path_matches_reference(config, batch_size, products):
    torch.manual_seed(0)
    model = _perturb(ForecastModel(config))
    scenes = _scenes()
    for start in range(0, len(scenes), batch_size):
        batch = collate(scenes[start : start + batch_size])
        fast, reference = _both(model, batch)
        _check_forecast(fast, reference, batch)


def test_forecast_focal_matches_reference(products):
    torch.manual_seed(1)
    model = _perturb(ForecastModel())
    batch = collate(_scenes())
    fast, reference = _both(model, batch, "forecast_focal")
    assert fast.keys() == {"y_hat", "pi"}
    _close(fast["y_hat"], reference["y_hat"])
    _close(fast["pi"], reference["pi"])


def test_paper_checkpoint_fast_path_matches_reference():
    """The paper's parameter set (random values, loaded strictly), with relative tolerance."""
    model = ForecastModel()
    model.load_state_dict(random_state_dict("forecast", seed=2), strict=True)
    model.eval()
    batch = collate(_scenes(seed=5))
    fast, reference = _both(model, batch)
    scale = max(float(reference["y_hat"].abs().max()), float(reference["y_hat_others"].abs().max()), 1.0)
    for key in ("y_hat", "pi"):
        torch.testing.assert_close(fast[key], reference[key], rtol=1e-4, atol=1e-4 * scale)
    real_others = ~batch["x_key_padding_mask"][:, 1:]
    torch.testing.assert_close(fast["y_hat_others"][real_others], reference["y_hat_others"][real_others],
                               rtol=1e-4, atol=1e-4 * scale)
    # the derived weights live outside the state dict: names and shapes are still the paper's
    assert {k: list(v.shape) for k, v in model.state_dict().items()} == official_shapes("forecast")


def test_batch_without_padding():
    """Scenarios of equal sizes: the packed layout has no padded slot (and no key mask)."""
    torch.manual_seed(0)
    model = _perturb(ForecastModel(TINY_FORECAST))
    batch = collate(_scenes([(4, 6), (4, 6), (4, 6)]))
    fast, reference = _both(model, batch)
    _check_forecast(fast, reference, batch)


def test_fast_path_ignores_padded_garbage():
    torch.manual_seed(0)
    model = _perturb(ForecastModel(TINY_FORECAST))
    small, large = _scenes([(3, 4), (9, 12)])
    fast = fast_forecaster(model)
    with torch.inference_mode():
        alone = fast(collate([small]))
        batch = collate([small, large])
        garbage = dict(batch)
        for key in ("x", "x_centers", "x_angles", "x_velocity_diff"):
            value = batch[key].clone()
            value[batch["x_key_padding_mask"]] = 1e3
            garbage[key] = value
        for key in ("lane_positions", "lane_centers", "lane_angles"):
            value = batch[key].clone()
            value[batch["lane_key_padding_mask"]] = -1e3
            garbage[key] = value
        together = fast(garbage)
    _close(together["y_hat"][0], alone["y_hat"][0])
    _close(together["y_hat_others"][0, :2], alone["y_hat_others"][0])


@pytest.mark.parametrize("length", [50, 60, 13, 7, 4, 2, 1])
@pytest.mark.parametrize("config", [AgentEmbeddingConfig(), TINY_ENCODER.agent_embedding], ids=["paper", "tiny"])
def test_agent_embedding_fast_path(length, config, products):
    torch.manual_seed(length)
    module = _perturb(AgentEmbedding(4, 32, config, drop_path=0.2))
    x = torch.randn(37, length, 4)
    with torch.no_grad():
        fast = agent_embedding_fast(module, x)
        reference = module(x)
    _close(fast, reference)


@pytest.mark.parametrize("length", [50, 13])
def test_agent_embedding_fast_path_with_biases(length):
    torch.manual_seed(length)
    module = _random_biases(_perturb(AgentEmbedding(4, 32, AgentEmbeddingConfig(), drop_path=0.2)))
    x = torch.randn(29, length, 4)
    with torch.no_grad():
        fast = agent_embedding_fast(module, x)
        reference = module(x)
    _close(fast, reference)


@pytest.mark.parametrize("config", [TINY_FORECAST, pytest.param(ForecastConfig(), marks=pytest.mark.slow)],
                         ids=["tiny", "paper"])  # the paper's agent embedding with biases: the test above, fast
@pytest.mark.parametrize("method", ["forward", "forecast_focal"])
def test_forecast_fast_path_with_biases(method, config, products):
    """Every bias nonzero, scenarios padded (and one batch without padding)."""
    torch.manual_seed(2)
    model = _random_biases(_perturb(ForecastModel(config)), seed=1)
    for batch in (collate(_scenes()), collate(_scenes([(4, 6), (4, 6)]))):
        fast, reference = _both(model, batch, method)
        _close(fast["y_hat"], reference["y_hat"])
        _close(fast["pi"], reference["pi"])
        if method == "forward":
            _check_forecast(fast, reference, batch)


def test_agent_embedding_reads_only_the_last_positions():
    """For a 50-step history the composed head reads three positions per level, at the end."""
    module = AgentEmbedding(4, 128, AgentEmbeddingConfig(), drop_path=0.0)
    lengths = level_lengths(50, 3)
    assert lengths == [50, 25, 13]
    head, _ = compose_head(module, lengths)
    assert [h.positions for h in head] == [(47, 48, 49), (22, 23, 24), (10, 11, 12)]
    levels = plan(module, 50, head)
    assert [lv.starts for lv in levels] == [(15, 16, 17), (9, 10, 11), (6, 8, 10)]


def test_agent_embedding_head_depends_on_nothing_earlier():
    """Changing the inputs before the planned start leaves the reference output unchanged."""
    torch.manual_seed(0)
    module = _perturb(AgentEmbedding(4, 16, AgentEmbeddingConfig(), drop_path=0.0))
    x = torch.randn(5, 50, 4)
    y = x.clone()
    y[:, :14] = torch.randn(5, 14, 4) * 10  # the tokenizer reads steps 14.. for level 0 from step 15
    with torch.no_grad():
        _close(module(x), module(y), 1e-6)


def test_lane_embedding_fast_path(products):
    torch.manual_seed(0)
    module = _perturb(LaneEmbedding(3, 32, (16, 24)))
    points = torch.randn(41, 20, 3)
    with torch.no_grad():
        fast = lane_embedding_fast(module, points)
        reference = module(points)
    _close(fast, reference)


def test_fast_forecaster_needs_eval_mode():
    model = ForecastModel(TINY_FORECAST)  # training mode: drop path and BatchNorm batch statistics
    batch = collate(_scenes())
    with pytest.raises(ValueError, match="model.eval"):
        fast_forecaster(model)(batch)


def test_under_autocast_the_fast_forecaster_runs_its_own_path():
    """Under autocast the fast path runs too (its matrix products in autocast's dtype, as the reference's);
    how close it is to the exact result is checked in test_precision.py."""
    torch.manual_seed(0)
    model = _perturb(ForecastModel(TINY_FORECAST))
    batch = collate(_scenes())
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        out = fast_forecaster(model)(batch)
        reference = model(batch)
    for key in out:
        assert out[key].dtype == reference[key].dtype == torch.bfloat16, key
        assert not torch.equal(out[key], reference[key]), f"{key}: the reference ran"


def test_a_padded_focal_agent_runs_the_reference():
    torch.manual_seed(0)
    model = _perturb(ForecastModel(TINY_FORECAST))
    batch = collate(_scenes())
    batch["x_key_padding_mask"][1, 0] = True  # no focal agent in scenario 1
    fast, reference = _both(model, batch)
    for key in fast:
        assert torch.equal(fast[key], reference[key]), key


def test_cache_follows_parameter_changes():
    torch.manual_seed(0)
    model = _perturb(ForecastModel(TINY_FORECAST))
    batch = collate(_scenes())
    fast = fast_forecaster(model)
    with torch.inference_mode():
        before = fast(batch)["y_hat"]
    model.load_state_dict(_perturb(ForecastModel(TINY_FORECAST), seed=7).state_dict())
    with torch.no_grad():
        model.lane_embed.first_conv[1].running_var.mul_(2.0)  # an in-place change of one buffer
    with torch.inference_mode():
        after = fast(batch)  # the same forecaster: its derived weights follow the parameters
        reference = model(batch)
    assert not torch.allclose(before, after["y_hat"])
    _check_forecast(after, reference, batch)


def test_double_precision_fast_path():
    """Every rewrite is exact: float64 agrees to 1e-10. Two encoder blocks, so that both the
    all-token and the query-only block rewrites run."""
    torch.manual_seed(0)
    config = dataclasses.replace(TINY_FORECAST, encoder=dataclasses.replace(TINY_ENCODER, depth=2))
    model = _perturb(ForecastModel(config)).double()
    batch = collate(_scenes())
    for key, value in list(batch.items()):
        if isinstance(value, torch.Tensor) and value.dtype == torch.float32:
            batch[key] = value.double()
    fast, reference = _both(model, batch)
    _check_forecast(fast, reference, batch, 1e-10)
