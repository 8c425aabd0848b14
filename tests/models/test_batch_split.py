"""One batch on several CPU threads: the fast forecaster runs parts of it side by side (``_split_forward``),
with the outputs of the whole batch, up to float rounding."""

from __future__ import annotations

import threading

import pytest
import torch

from fmae_eval.models import ForecastModel, collate, fast_forecaster
from fmae_eval.models.fast import fast_forecast
from fmae_eval.models.sizes import forecast_config
from tests.trainers.helpers import sample_for


@pytest.fixture
def two_threads():
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(before)


def _model() -> ForecastModel:
    torch.manual_seed(5)
    return ForecastModel(forecast_config("tiny", 0.0)).eval()


def _batch(size: int) -> dict:
    return collate([sample_for(f"p{i:03d}") for i in range(size)])  # 1-6 agents each: padded agents


def _threads_of(monkeypatch: pytest.MonkeyPatch) -> list[tuple[str, int, int]]:
    """Records (thread name, scenarios, torch threads) of every ``_forward`` call."""
    calls: list[tuple[str, int, int]] = []
    original = fast_forecast.FastForecaster._forward

    def recording(self, batch, focal_only):
        calls.append((threading.current_thread().name, len(batch["scenario_id"]), torch.get_num_threads()))
        return original(self, batch, focal_only)

    monkeypatch.setattr(fast_forecast.FastForecaster, "_forward", recording)
    return calls


@pytest.mark.parametrize("focal_only", [True, False])
def test_a_batch_split_over_two_threads_gives_the_whole_batchs_outputs(
        two_threads, monkeypatch: pytest.MonkeyPatch, focal_only: bool) -> None:
    model, batch = _model(), _batch(19)
    fast = fast_forecaster(model)
    call = fast.forecast_focal if focal_only else fast.forward
    monkeypatch.setattr(fast_forecast, "SPLIT_MIN_SCENARIOS", 10**6)
    with torch.inference_mode():
        whole = call(batch)
    monkeypatch.setattr(fast_forecast, "SPLIT_MIN_SCENARIOS", 8)
    calls = _threads_of(monkeypatch)
    with torch.inference_mode():
        split = call(batch)
    assert sorted(n for _, n, _ in calls) == [9, 10] and {t for _, _, t in calls} == {1}
    assert len({name for name, _, _ in calls}) == 2  # side by side, each part on a thread of its own
    assert torch.get_num_threads() == 2  # the caller's threads given back
    assert split.keys() == whole.keys()
    for key in whole:
        assert split[key].shape == whole[key].shape
        torch.testing.assert_close(split[key], whole[key], rtol=1e-5, atol=1e-5)
    reference = model(batch)  # and both are the reference's
    torch.testing.assert_close(split["y_hat"], reference["y_hat"], rtol=1e-4, atol=1e-4)


def test_a_batch_runs_whole_on_one_thread_under_autocast_or_when_small(two_threads,
                                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    model = _model()
    fast = fast_forecaster(model)
    calls = _threads_of(monkeypatch)
    fast.forecast_focal(_batch(15))  # fewer than two parts of SPLIT_MIN_SCENARIOS
    with torch.autocast("cpu", dtype=torch.bfloat16):
        fast.forecast_focal(_batch(19))
    torch.set_num_threads(1)
    fast.forecast_focal(_batch(19))
    assert [n for _, n, _ in calls] == [15, 19, 19]
