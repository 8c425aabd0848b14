"""Validation runs the forecasting model's fast eval path (``evaluation_forward``): the same metrics as its
reference modules, up to float rounding; the other models validate with their modules."""

from __future__ import annotations

import pytest
import torch

from fmae_eval.distributed import Dist
from fmae_eval.models import ForecastModel, PretrainModel
from fmae_eval.models.fast import FastForecaster, evaluation_forward
from fmae_eval.models.sizes import forecast_config, pretrain_config
from tests.trainers.helpers import sample_for
from trainers.data import ScenarioSamples, eval_loader
from trainers.engine import evaluate
from trainers.phases import phase_for

ONE_PROCESS = Dist(0, 1, 0, torch.device("cpu"), False)


def _model(dtype: torch.dtype) -> ForecastModel:
    torch.manual_seed(3)
    model = ForecastModel(forecast_config("tiny", 0.2)).to(dtype)
    for norm in model.modules():  # running statistics away from their initial values
        if isinstance(norm, torch.nn.BatchNorm1d) and norm.running_mean is not None and norm.running_var is not None:
            norm.running_mean.uniform_(-0.5, 0.5)
            norm.running_var.uniform_(0.5, 1.5)
    return model


def _batches(dtype: torch.dtype) -> list[dict]:
    """Batches of 4 (the last of 3) of scenes of 1-6 agents, so with padded agents, as the loader collates
    them (`eval_loader`), their float tensors in `dtype`."""
    loader = eval_loader(ScenarioSamples([sample_for(f"v{i:03d}") for i in range(11)]), 4, ONE_PROCESS, workers=0)
    return [{k: v.to(dtype) if isinstance(v, torch.Tensor) and v.is_floating_point() else v for k, v in b.items()}
            for b in loader]


@pytest.mark.parametrize("dtype, rtol", [(torch.float64, 1e-9), (torch.float32, 1e-4)])
def test_validation_through_the_fast_path_equals_the_reference(dtype: torch.dtype, rtol: float) -> None:
    model = _model(dtype)
    phase = phase_for("forecast")
    batches = _batches(dtype)
    reference = evaluate(model, phase, batches, ONE_PROCESS)  # type: ignore[arg-type]  # any iterable of batches
    fast = evaluate(model, phase, batches, ONE_PROCESS, forward=evaluation_forward(model))  # type: ignore[arg-type]
    assert set(fast) == set(reference) and len(reference) == len(phase.metric_names())
    for name, value in reference.items():
        assert fast[name] == pytest.approx(value, rel=rtol, abs=1e-12), name
    assert model.training  # evaluate gives the model back in the mode it had


def test_only_the_forecasting_model_has_a_fast_eval_path() -> None:
    forecast = ForecastModel(forecast_config("tiny", 0.0))
    assert isinstance(evaluation_forward(forecast), FastForecaster)
    pretrain = PretrainModel(pretrain_config("tiny", 0.0))
    assert evaluation_forward(pretrain) is pretrain


def test_validation_after_a_fused_optimizer_step_reads_the_new_weights() -> None:
    """The trainers' AdamW is fused, whose step leaves the parameters' version counters as they were (the key
    of the fast path's derived weights): its step drops them (`forget_derived`), so the fast path validates
    the stepped weights."""
    from trainers.config import Recipe
    from trainers.losses import forecast_loss
    from trainers.optim import build_optimizer

    model = _model(torch.float32)
    phase = phase_for("forecast")
    batches = _batches(torch.float32)
    forward = evaluation_forward(model)
    evaluate(model, phase, batches, ONE_PROCESS, forward=forward)  # type: ignore[arg-type]  # derived weights built
    optimizer = build_optimizer(model, Recipe(lr=1e-2))
    forecast_loss(model(batches[0]), batches[0])["loss"].backward()
    optimizer.step()
    reference = evaluate(model, phase, batches, ONE_PROCESS)  # type: ignore[arg-type]
    fast = evaluate(model, phase, batches, ONE_PROCESS, forward=forward)  # type: ignore[arg-type]
    for name, value in reference.items():
        assert fast[name] == pytest.approx(value, rel=1e-4, abs=1e-12), name
