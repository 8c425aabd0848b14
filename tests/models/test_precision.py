"""The fast paths (``fast_forecaster``, ``fast_multiagent``, ``training_forward``) in other precisions and on
other devices.

- float32 against the reference in float64: the fast path's rewrites are exact, so in float32 it is as
  close to the exact (float64) reference as float32 rounding allows, on mixed-size batches (inference:
  the model's own modules in float64; training: the paper code's computation of
  ``test_paper_semantics``, in float64).
- bfloat16 autocast on the CPU: the fast path runs (it no longer hands over to the reference) and its
  error against the exact float64 result is of the size of the reference's own error under the same
  autocast. Why that tolerance: bfloat16 keeps 8 significant bits (unit roundoff 2**-8 = 0.4%), so
  two bfloat16 computations of the same function that round in different places (the fast path folds
  BatchNorm into convolutions, composes linear maps, skips padding) differ by the order of that
  rounding, not by a fixed small number. Each is within its own error e of the exact result, so the
  fast path must be within ``BF16_FACTOR * e_reference`` of it, with e measured in the same test. A
  fast path that computed something else (a wrong mask, a dropped term) would be off by O(1), far
  beyond that.
- CUDA: one inference batch (single-agent and multi-agent) and one training step on the GPU, fast
  against reference; skipped without a GPU.

Drop path is off here (``drop_path=0``): its random draws depend on the dtype of the tensor they are
drawn for; ``test_paper_semantics`` checks that both paths draw alike.
"""

from __future__ import annotations

import dataclasses

import pytest
import torch
from torch import Tensor

from fmae_eval.models import ForecastModel, MultiAgentModel, PretrainModel, collate, fast_forecaster
from fmae_eval.models.fast import fast_multiagent, training_forward
from fmae_eval.models.fast.train_fast import zero_gradient_parameters
from fmae_eval.models.nets.multiagent import scored_agents
from fmae_eval.models.sizes import multiagent_config
from trainers.losses import forecast_loss

from .helpers import TINY_FORECAST, TINY_PRETRAIN, random_sample
from .test_inference import _perturb
from .test_paper_semantics import paper_forecast, paper_pretrain

SIZES = [(1, 1), (3, 4), (8, 11), (2, 0), (13, 7), (5, 20)]  # (agents, lanes): mixed sizes, padding
FLOAT32_TOLERANCE = 1e-5  # as tests/models/test_inference.py, now against the exact result
FLOAT32_GRAD_RTOL = 1e-3  # as tests/models/test_paper_semantics.py
BF16_FACTOR = 2.0  # the fast path's bfloat16 error may be at most this times the reference's
BF16_FLOOR = 2.0**-8  # unit roundoff of bfloat16: below this (relative) any two results are equal enough
FORECAST = dataclasses.replace(TINY_FORECAST, encoder=dataclasses.replace(TINY_FORECAST.encoder, drop_path=0.0))
PRETRAIN = dataclasses.replace(TINY_PRETRAIN, encoder=dataclasses.replace(TINY_PRETRAIN.encoder, drop_path=0.0))
MULTIAGENT = multiagent_config("tiny", drop_path=0.0)


def _batch(device: str = "cpu", dtype: torch.dtype = torch.float32, seed: int = 3):
    g = torch.Generator().manual_seed(seed)
    batch = collate([random_sample(n, m, g, f"s{i}") for i, (n, m) in enumerate(SIZES)])
    return {k: (v.to(device, dtype) if v.is_floating_point() else v.to(device)) if isinstance(v, Tensor) else v
            for k, v in batch.items()}


def _real(out: dict[str, Tensor], batch) -> dict[str, Tensor]:
    """The outputs the reference and the fast path share (real other agents only), in float64."""
    others = ~batch["x_key_padding_mask"][:, 1:]
    return {"y_hat": out["y_hat"].double(), "pi": out["pi"].double(),
            "y_hat_others": out["y_hat_others"][others].double()}


def _error(a: Tensor, exact: Tensor) -> float:
    return float((a.double() - exact).abs().max())


def _assert_within_bf16_bound(fast: dict[str, Tensor], reference: dict[str, Tensor],
                              exact: dict[str, Tensor], fast_ran: bool = True) -> None:
    """Each output of the fast path is within ``BF16_FACTOR`` times the reference's own error from the
    exact outputs (plus the floor); with ``fast_ran`` the two must differ, so the fast path ran."""
    for key in exact:
        if fast_ran:
            assert not torch.equal(fast[key], reference[key]), f"{key}: the reference ran, not the fast path"
        reference_error = _error(reference[key], exact[key])
        allowed = BF16_FACTOR * reference_error + BF16_FLOOR**2 * float(exact[key].abs().max())
        error = _error(fast[key], exact[key])
        assert error <= allowed, f"{key}: fast {error:.3g} from exact, reference {reference_error:.3g}"


def _forecast_model(seed: int = 0) -> ForecastModel:
    torch.manual_seed(seed)
    return _perturb(ForecastModel(FORECAST))


def _exact_forecast(model: ForecastModel) -> dict[str, Tensor]:
    exact = ForecastModel(FORECAST).double().eval()
    exact.load_state_dict(model.state_dict())
    batch = _batch(dtype=torch.float64)
    with torch.no_grad():
        return _real(exact(batch), batch)


def test_inference_float32_against_float64_reference():
    model = _forecast_model()
    batch = _batch()
    with torch.inference_mode():
        fast = _real(fast_forecaster(model)(batch), batch)
    exact = _exact_forecast(model)
    for key in exact:
        torch.testing.assert_close(fast[key], exact[key], atol=FLOAT32_TOLERANCE, rtol=FLOAT32_TOLERANCE)


def test_inference_under_cpu_bf16_autocast():
    model = _forecast_model()
    batch = _batch()
    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16):
        fast = _real(fast_forecaster(model)(batch), batch)
        reference = _real(model(batch), batch)
    exact = _exact_forecast(model)
    _assert_within_bf16_bound(fast, reference, exact)


# ---- multi-agent inference ----

def _multiagent_model(seed: int = 0) -> MultiAgentModel:
    torch.manual_seed(seed)
    return _perturb(MultiAgentModel(MULTIAGENT))


def _asked(batch) -> Tensor:
    """The agents the fast path forecasts: the scored ones (``fmae predict``'s), so that the head's
    subset of rows is exercised; the test batch must have some and some real ones not scored."""
    asked = scored_agents(batch)
    real = ~batch["x_key_padding_mask"]
    assert asked.any() and (real & ~asked).any()
    return asked


def _multiagent_real(out: dict[str, Tensor], asked: Tensor) -> dict[str, Tensor]:
    """The outputs the reference and the fast path share (the asked-for agents' trajectories), in float64."""
    return {"y_hat": out["y_hat"].transpose(1, 2)[asked].double(), "pi": out["pi"].double()}


def _exact_multiagent(model: MultiAgentModel) -> dict[str, Tensor]:
    exact = MultiAgentModel(MULTIAGENT).double().eval()
    exact.load_state_dict(model.state_dict())
    batch = _batch(dtype=torch.float64)
    with torch.no_grad():
        return _multiagent_real(exact(batch), _asked(batch))


def test_multiagent_inference_float32_against_float64_reference():
    model = _multiagent_model()
    batch = _batch()
    asked = _asked(batch)
    with torch.inference_mode():
        out = fast_multiagent(model).forecast(batch, asked)
    assert not out["y_hat"].transpose(1, 2)[~asked].any(), "agents not asked for are 0"
    fast, exact = _multiagent_real(out, asked), _exact_multiagent(model)
    for key in exact:
        torch.testing.assert_close(fast[key], exact[key], atol=FLOAT32_TOLERANCE, rtol=FLOAT32_TOLERANCE)


def test_multiagent_inference_under_cpu_bf16_autocast():
    model = _multiagent_model()
    batch = _batch()
    asked = _asked(batch)
    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16):
        fast = _multiagent_real(fast_multiagent(model).forecast(batch, asked), asked)
        reference = _multiagent_real(model(batch), asked)
    exact = _exact_multiagent(model)
    _assert_within_bf16_bound(fast, reference, exact)


# ---- training ----

def _flat_gradients(model) -> Tensor:
    zeros = zero_gradient_parameters(model)
    return torch.cat([p.grad.double().flatten() for name, p in sorted(model.named_parameters())
                      if p.grad is not None and name not in zeros])


def _train_step(model, batch, loss_of, autocast: bool = False) -> tuple[Tensor, Tensor]:
    """(loss, all gradients) in float64 after one train-mode forward and backward."""
    model.train()
    model.zero_grad(set_to_none=True)
    device = batch["x"].device.type
    with torch.autocast(device, dtype=torch.bfloat16, enabled=autocast):
        loss = loss_of(model, batch)
    loss.backward()
    return loss.detach().double(), _flat_gradients(model)


def _forecast_fast(model, batch) -> Tensor:
    return forecast_loss(training_forward(model)(batch), batch)["loss"]


def _forecast_reference(model, batch) -> Tensor:
    return forecast_loss(model(batch), batch)["loss"]


def _forecast_paper(model, batch) -> Tensor:
    return forecast_loss(paper_forecast(model, batch), batch)["loss"]


def _mask_for(model: PretrainModel, batch):
    return model.sample_mask(batch, torch.Generator(device=batch["x"].device).manual_seed(11))


def _pretrain_fast(model, batch) -> Tensor:
    return training_forward(model)(batch, mask=_mask_for(model, batch))["loss"]


def _pretrain_reference(model, batch) -> Tensor:
    return model(batch, mask=_mask_for(model, batch))["loss"]


def _pretrain_paper(model, batch) -> Tensor:
    return paper_pretrain(model, batch, _mask_for(model, batch))["loss"]


CASES = {
    "forecast": (ForecastModel, FORECAST, _forecast_fast, _forecast_reference, _forecast_paper),
    "pretrain": (PretrainModel, PRETRAIN, _pretrain_fast, _pretrain_reference, _pretrain_paper),
}


def _models(cls, config, device: str = "cpu"):
    """The same freshly initialised model in float32 and (a copy) in float64."""
    torch.manual_seed(0)
    model = cls(config).to(device)
    exact = cls(config).to(device).double()
    exact.load_state_dict(model.state_dict())
    return model, exact


def _relative(a: Tensor, exact: Tensor) -> float:
    return float((a - exact).norm() / exact.norm())


@pytest.mark.parametrize("case", CASES)
def test_training_float32_against_float64_paper_code(case):
    cls, config, fast, _, paper = CASES[case]
    model, exact = _models(cls, config)
    loss, grads = _train_step(model, _batch(), fast)
    exact_loss, exact_grads = _train_step(exact, _batch(dtype=torch.float64), paper)
    torch.testing.assert_close(loss, exact_loss, rtol=FLOAT32_TOLERANCE, atol=1e-7)
    assert _relative(grads, exact_grads) <= FLOAT32_GRAD_RTOL


@pytest.mark.parametrize("case", CASES)
def test_training_under_cpu_bf16_autocast(case):
    cls, config, fast, reference, paper = CASES[case]
    model, exact = _models(cls, config)
    state = {k: v.clone() for k, v in model.state_dict().items()}
    fast_loss, fast_grads = _train_step(model, _batch(), fast, autocast=True)
    model.load_state_dict(state)  # the BatchNorm running statistics as before
    ref_loss, ref_grads = _train_step(model, _batch(), reference, autocast=True)
    exact_loss, exact_grads = _train_step(exact, _batch(dtype=torch.float64), paper)
    assert not torch.equal(fast_grads, ref_grads), "the reference ran, not the fast path"
    loss_error, ref_loss_error = abs(float(fast_loss - exact_loss)), abs(float(ref_loss - exact_loss))
    assert loss_error <= BF16_FACTOR * ref_loss_error + BF16_FLOOR**2 * abs(float(exact_loss)), \
        f"loss: fast {loss_error:.3g} from exact, reference {ref_loss_error:.3g}"
    grad_error, ref_grad_error = _relative(fast_grads, exact_grads), _relative(ref_grads, exact_grads)
    assert grad_error <= BF16_FACTOR * ref_grad_error + BF16_FLOOR**2, \
        f"gradients: fast {grad_error:.3g} (relative) from exact, reference {ref_grad_error:.3g}"


# ---- on a GPU ----

cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device here: the fast paths' GPU smoke "
                          "test runs only where torch.cuda.is_available()")


@cuda
@pytest.mark.parametrize("bf16", [False, True], ids=["float32", "bf16"])
def test_cuda_inference_batch(bf16):
    model = _forecast_model().cuda()
    batch = _batch("cuda")
    with torch.inference_mode(), torch.autocast("cuda", dtype=torch.bfloat16, enabled=bf16):
        fast = _real(fast_forecaster(model)(batch), batch)
        reference = _real(model(batch), batch)
    exact = {k: v.cuda() for k, v in _exact_forecast(model.cpu()).items()}
    assert all(fast[key].device.type == "cuda" for key in exact)
    if bf16:
        _assert_within_bf16_bound(fast, reference, exact, fast_ran=False)
    else:  # TF32 may be on for matrix products: 10 bits, as bfloat16's 8 are checked above
        for key in exact:
            torch.testing.assert_close(fast[key], reference[key], atol=1e-2, rtol=1e-2)


@cuda
@pytest.mark.parametrize("bf16", [False, True], ids=["float32", "bf16"])
def test_cuda_multiagent_inference_batch(bf16):
    model = _multiagent_model().cuda()
    batch = _batch("cuda")
    asked = _asked(batch)
    with torch.inference_mode(), torch.autocast("cuda", dtype=torch.bfloat16, enabled=bf16):
        fast = _multiagent_real(fast_multiagent(model).forecast(batch, asked), asked)
        reference = _multiagent_real(model(batch), asked)
    exact = {k: v.cuda() for k, v in _exact_multiagent(model.cpu()).items()}
    assert all(fast[key].device.type == "cuda" for key in exact)
    if bf16:
        _assert_within_bf16_bound(fast, reference, exact, fast_ran=False)
    else:  # TF32 may be on for matrix products, as in test_cuda_inference_batch
        for key in exact:
            torch.testing.assert_close(fast[key], reference[key], atol=1e-2, rtol=1e-2)


@cuda
@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("bf16", [False, True], ids=["float32", "bf16"])
def test_cuda_training_step(case, bf16):
    cls, config, fast, reference, _ = CASES[case]
    model, exact = _models(cls, config, "cuda")
    state = {k: v.clone() for k, v in model.state_dict().items()}
    fast_loss, fast_grads = _train_step(model, _batch("cuda"), fast, autocast=bf16)
    model.load_state_dict(state)
    ref_loss, ref_grads = _train_step(model, _batch("cuda"), reference, autocast=bf16)
    exact_loss, exact_grads = _train_step(exact, _batch("cuda", torch.float64), reference)
    assert fast_grads.device.type == "cuda"
    grad_error, ref_grad_error = _relative(fast_grads, exact_grads), _relative(ref_grads, exact_grads)
    assert grad_error <= BF16_FACTOR * ref_grad_error + 1e-3, \
        f"gradients: fast {grad_error:.3g} (relative) from exact, reference {ref_grad_error:.3g}"
    assert abs(float(fast_loss - exact_loss)) <= BF16_FACTOR * abs(float(ref_loss - exact_loss)) + 1e-3 * abs(
        float(exact_loss))
