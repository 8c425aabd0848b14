"""A checkpoint is untrusted: its config's sizes and its tensors' shapes are checked before any model is built."""

from __future__ import annotations

import time

import pytest
import torch
from typer.testing import CliRunner

from fmae_eval.cli import app
from fmae_eval.models import (
    CheckpointError,
    CheckpointMismatchError,
    ForecastModel,
    load_model,
)
from fmae_eval.models import checkpoint as checkpoint_module
from fmae_eval.models.config import config_to_dict

from .helpers import TINY_FORECAST


def _crafted(tmp_path, edit, state=None):
    """An fmae-format checkpoint whose stored config is the tiny preset's with ``edit`` applied."""
    config = config_to_dict(TINY_FORECAST)
    edit(config)
    path = tmp_path / "crafted.ckpt"
    torch.save({"format": "fmae", "format_version": 1, "model_kind": "forecast", "model_config": config,
                "feature_version": None, "train_run": None, "state_dict": state or {}}, path)
    return path


def _huge(config):
    config["encoder"]["embed_dim"] = 1 << 20
    config["encoder"]["num_heads"] = 1
    config["head_hidden_dim"] = 1 << 22


@pytest.mark.slow  # timed (under 0.5 s)
@pytest.mark.parametrize("edit,field", [
    (_huge, "encoder.embed_dim"),
    (lambda c: c.update(head_hidden_dim=1 << 30), "head_hidden_dim"),
    (lambda c: c["encoder"].update(depth=10_000), "encoder.depth"),
    (lambda c: c.update(num_modes=1000), "num_modes"),
    (lambda c: c["encoder"]["lane_embedding"].update(hidden_dims=[8, 1 << 24]), "encoder.lane_embedding.hidden_dims"),
    (lambda c: c["encoder"]["agent_embedding"].update(kernel_sizes=[3, 101]), "encoder.agent_embedding.kernel_sizes"),
    (lambda c: c["encoder"].update(mlp_ratio=float("inf")), "encoder.mlp_ratio"),
    (lambda c: c["encoder"].update(embed_dim=16.0), "encoder.embed_dim"),
])
def test_config_asking_for_huge_sizes_fails_fast_naming_the_field(tmp_path, monkeypatch, edit, field):
    path = _crafted(tmp_path, edit)
    assert path.stat().st_size < 4096
    built = []

    def recording(cls):
        def build(config):
            built.append(config)
            return cls(config)
        return build

    monkeypatch.setattr(checkpoint_module, "MODEL_CLASSES",
                        {kind: recording(cls) for kind, cls in checkpoint_module.MODEL_CLASSES.items()})
    start = time.perf_counter()
    with pytest.raises(CheckpointError) as err:
        load_model(path)
    assert time.perf_counter() - start < 0.5
    message = str(err.value)
    assert str(path) in message and f"model_config {field} " in message and "\n" not in message
    assert built == []  # no model was built, not even on the meta device


@pytest.mark.slow  # timed (under 1 s)
def test_sizes_within_bounds_but_too_many_parameters_together(tmp_path):
    def edit(config):
        config["encoder"].update(embed_dim=1024, depth=32, num_heads=8)
    start = time.perf_counter()
    with pytest.raises(CheckpointError, match=r"parameters, more than the 100,000,000 accepted"):
        load_model(_crafted(tmp_path, edit))
    assert time.perf_counter() - start < 1.0


def test_tensor_shapes_are_compared_before_the_model_is_built(tmp_path, monkeypatch):
    state = ForecastModel(TINY_FORECAST).state_dict()
    state["decoder.pi.4.bias"] = torch.zeros(7)
    state["dense_predictor.2.weight"] = torch.zeros(50 * 2, 16)  # trained for another number of future steps
    path = _crafted(tmp_path, lambda c: None, state)
    devices = []
    real = checkpoint_module.build_model

    def recording(kind, config=None):
        devices.append(torch.empty(()).device.type)  # the default device this model is built on
        return real(kind, config)

    monkeypatch.setattr(checkpoint_module, "build_model", recording)
    with pytest.raises(CheckpointMismatchError) as err:
        load_model(path)
    assert devices == ["meta"]
    assert {name for name, _, _ in err.value.mismatched} == {"decoder.pi.4.bias", "dense_predictor.2.weight"}


def test_predict_with_a_crafted_checkpoint_is_one_line(tmp_path, synth_dataset):
    path = _crafted(tmp_path, _huge)
    db = tmp_path / "p.duckdb"
    runner = CliRunner()
    assert runner.invoke(app, ["ingest", "av2", str(synth_dataset / "val"), "--db", str(db)]).exit_code == 0
    result = runner.invoke(app, ["predict", "--db", str(db), "--checkpoint", str(path), "--run", "x"])
    assert result.exit_code == 2, result.output
    assert "model_config encoder.embed_dim = 1048576" in result.output
    assert len(result.output.strip().splitlines()) == 1
