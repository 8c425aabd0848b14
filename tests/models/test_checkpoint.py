"""Checkpoint reading (own, Lightning, bare), strict matching, refusal, round trip, encoder transfer."""

from __future__ import annotations

import os
import pathlib
import stat

import pytest
import torch

from fmae_eval.models import (
    CheckpointError,
    CheckpointMismatchError,
    ForecastModel,
    PretrainModel,
    UnsafeCheckpointError,
    collate,
    load_model,
    load_pretrained_encoder,
    read_checkpoint,
    save_checkpoint,
)
from fmae_eval.models import checkpoint as checkpoint_module
from fmae_eval.models.checkpoint import is_encoder_tensor
from fmae_eval.models.config import ForecastConfig, PretrainConfig

from .helpers import (
    TINY_FORECAST,
    TINY_PRETRAIN,
    lightning_checkpoint,
    random_sample,
    random_state_dict,
)

KINDS = [("forecast", ForecastModel, ForecastConfig), ("pretrain", PretrainModel, PretrainConfig)]


@pytest.mark.parametrize("kind,cls,config_cls", KINDS)
@pytest.mark.parametrize("layout", ["lightning", "state_dict"])
def test_paper_checkpoint_loads_strictly(tmp_path, kind, cls, config_cls, layout):
    state = random_state_dict(kind)
    path = tmp_path / f"{kind}.ckpt"
    torch.save(lightning_checkpoint(state) if layout == "lightning" else state, path)
    model, info = load_model(path)
    assert type(model) is cls and not model.training
    assert info.model_kind == kind and info.source_format == layout and info.path == path
    assert info.model_config == config_cls()
    loaded = model.state_dict()
    assert loaded.keys() == state.keys()
    for name, tensor in state.items():
        assert torch.equal(loaded[name], tensor), name


def _mismatch(tmp_path, edit):
    state = random_state_dict("forecast")
    edit(state)
    path = tmp_path / "edited.ckpt"
    torch.save(lightning_checkpoint(state), path)
    with pytest.raises(CheckpointMismatchError) as err:
        load_model(path)
    assert str(path) in str(err.value)
    return err.value


def test_missing_tensor_is_listed(tmp_path):
    err = _mismatch(tmp_path, lambda s: s.pop("decoder.pi.4.bias"))
    assert [n for n, _ in err.missing] == ["decoder.pi.4.bias"] and not err.unexpected
    assert "1 missing: decoder.pi.4.bias [1]" in str(err)


def test_renamed_tensor_is_listed_as_missing_and_unexpected(tmp_path):
    err = _mismatch(tmp_path, lambda s: s.update({"blocks.0.attn.qkv.weight": s.pop("blocks.0.attn.in_proj_weight")}))
    assert "blocks.0.attn.in_proj_weight" in str(err) and "blocks.0.attn.qkv.weight" in str(err)
    assert [n for n, _ in err.unexpected] == ["blocks.0.attn.qkv.weight"]


def test_wrong_shape_is_listed(tmp_path):
    err = _mismatch(tmp_path, lambda s: s.update({"hist_embed.levels.2.blocks.0.attn.rpb": torch.zeros(8, 5)}))
    assert err.mismatched == (("hist_embed.levels.2.blocks.0.attn.rpb", (8, 5), (8, 9)),)
    assert "[8, 5] vs model [8, 9]" in str(err)


def test_missing_batchnorm_buffer_is_an_error(tmp_path):
    err = _mismatch(tmp_path, lambda s: s.pop("lane_embed.first_conv.1.running_var"))
    assert "lane_embed.first_conv.1.running_var" in str(err)


def test_unknown_layout_is_an_error(tmp_path):
    path = tmp_path / "other.ckpt"
    torch.save({"encoder.weight": torch.zeros(2)}, path)
    with pytest.raises(CheckpointError, match="cannot tell"):
        load_model(path)


class _RunsCodeWhenUnpickled:
    def __init__(self, marker: pathlib.Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (pathlib.Path.touch, (self.marker,))


def test_checkpoint_needing_unpickling_is_refused_not_executed(tmp_path):
    marker = tmp_path / "executed"
    path = tmp_path / "pickled.ckpt"
    payload = lightning_checkpoint(random_state_dict("forecast"))
    payload["hyper_parameters"] = {"model": _RunsCodeWhenUnpickled(marker)}
    torch.save(payload, path)
    with pytest.raises(UnsafeCheckpointError) as err:
        load_model(path)
    message = str(err.value)
    assert str(path) in message and "\n" not in message and "unpickling" in message
    assert not marker.exists()


def test_unreadable_and_absent_files(tmp_path):
    garbage = tmp_path / "garbage.ckpt"
    garbage.write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError, match="garbage.ckpt"):
        load_model(garbage)
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_model(tmp_path / "absent.ckpt")


@pytest.mark.parametrize("kind,cls,config", [("forecast", ForecastModel, TINY_FORECAST), ("pretrain", PretrainModel, TINY_PRETRAIN)])
def test_own_format_round_trip(tmp_path, kind, cls, config):
    torch.manual_seed(0)
    model = cls(config)
    path = tmp_path / "runs" / "model.pt"
    save_checkpoint(path, model, kind, config, "features-v3", {"name": "run-1", "epoch": 4})
    assert sorted(p.name for p in path.parent.iterdir()) == ["model.pt"]  # no temp file left
    loaded, info = load_model(path)
    assert type(loaded) is cls and loaded.config == config
    assert (info.source_format, info.model_kind, info.feature_version) == ("fmae", kind, "features-v3")
    assert info.train_run == {"name": "run-1", "epoch": 4}
    g = torch.Generator().manual_seed(0)
    batch = collate([random_sample(4, 5, g)])
    model.eval()
    with torch.no_grad():
        mask = model.sample_mask(batch, g) if kind == "pretrain" else None
        a = model(batch, mask=mask) if mask is not None else model(batch)
        b = loaded(batch, mask=mask) if mask is not None else loaded(batch)
    for key in a:
        assert torch.equal(a[key], b[key]), key


def test_save_is_atomic_on_failure(tmp_path, monkeypatch):
    model = ForecastModel(TINY_FORECAST)
    path = tmp_path / "model.pt"
    save_checkpoint(path, model, "forecast", TINY_FORECAST, "v1", "first")
    before = path.read_bytes()

    def broken_save(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(checkpoint_module.torch, "save", broken_save)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint(path, model, "forecast", TINY_FORECAST, "v1", "second")
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.pt"]


def test_a_checkpoint_follows_the_umask_like_other_files(tmp_path):
    """Issue 22 #20: checkpoints were created 0600 (mkstemp's mode), unlike every other output file."""
    model = ForecastModel(TINY_FORECAST)
    path = save_checkpoint(tmp_path / "model.ckpt", model, "forecast", TINY_FORECAST, "v1")
    reference = tmp_path / "plain.txt"
    reference.write_text("x")  # open()'s mode: 0o666 less the umask
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(path.stat().st_mode) == stat.S_IMODE(reference.stat().st_mode) == 0o666 & ~umask


def test_save_rejects_inconsistent_arguments(tmp_path):
    model = ForecastModel(TINY_FORECAST)
    with pytest.raises(ValueError, match="config"):
        save_checkpoint(tmp_path / "a.pt", model, "forecast", ForecastConfig(), "v1")
    with pytest.raises(TypeError):
        save_checkpoint(tmp_path / "a.pt", model, "pretrain", TINY_PRETRAIN, "v1")
    with pytest.raises(TypeError, match="train_run"):
        save_checkpoint(tmp_path / "a.pt", model, "forecast", TINY_FORECAST, "v1", object())
    assert not list(tmp_path.iterdir())


def test_own_format_with_edited_tensors_is_an_error(tmp_path):
    model = ForecastModel(TINY_FORECAST)
    path = tmp_path / "model.pt"
    save_checkpoint(path, model, "forecast", TINY_FORECAST, "v1")
    payload = torch.load(path, weights_only=True)
    payload["state_dict"]["extra.weight"] = torch.zeros(1)
    torch.save(payload, path)
    with pytest.raises(CheckpointMismatchError, match="extra.weight"):
        load_model(path)


def test_pretrained_encoder_transfer_reports_exactly_what_it_took(tmp_path):
    torch.manual_seed(0)
    pretrain = PretrainModel(TINY_PRETRAIN)
    path = tmp_path / "pretrain.pt"
    save_checkpoint(path, pretrain, "pretrain", TINY_PRETRAIN, "v1")
    model = ForecastModel(TINY_FORECAST)
    heads_before = {k: v.clone() for k, v in model.state_dict().items() if not is_encoder_tensor(k)}
    transfer = load_pretrained_encoder(model, path)
    names = list(model.state_dict())
    assert set(transfer.loaded) == {n for n in names if is_encoder_tensor(n)}
    assert set(transfer.left_at_init) == {n for n in names if n.startswith(("decoder.", "dense_predictor."))}
    assert set(transfer.loaded) | set(transfer.left_at_init) == set(names)
    assert "future_embed.embed.proj.weight" in transfer.ignored and "history_mask_token" in transfer.ignored
    source = pretrain.state_dict()
    for name in transfer.loaded:
        assert torch.equal(model.state_dict()[name], source[name]), name
    for name, value in heads_before.items():
        assert torch.equal(model.state_dict()[name], value), name


def test_paper_pretrain_checkpoint_into_default_forecast_model(tmp_path):
    path = tmp_path / "mae.ckpt"
    torch.save(lightning_checkpoint(random_state_dict("pretrain")), path)
    model = ForecastModel()
    transfer = load_pretrained_encoder(model, path)
    assert len(transfer.loaded) + len(transfer.left_at_init) == len(model.state_dict())
    assert all(n.startswith(("decoder.", "dense_predictor.")) for n in transfer.left_at_init)


def test_encoder_transfer_errors(tmp_path):
    model = ForecastModel(TINY_FORECAST)
    with pytest.raises(CheckpointMismatchError, match="no encoder tensor matched"):
        load_pretrained_encoder(model, {"something.else": torch.zeros(1)})
    forecast_path = tmp_path / "forecast.pt"
    save_checkpoint(forecast_path, model, "forecast", TINY_FORECAST, "v1")
    with pytest.raises(CheckpointError, match="pretrain"):
        load_pretrained_encoder(model, forecast_path)
    state = PretrainModel(TINY_PRETRAIN).state_dict()
    del state["pos_embed.0.weight"]
    with pytest.raises(CheckpointMismatchError, match="pos_embed.0.weight"):
        load_pretrained_encoder(model, state)
    partial = load_pretrained_encoder(model, state, allow_partial=True)
    assert "pos_embed.0.weight" in partial.left_at_init
    with pytest.raises(CheckpointMismatchError, match="another shape"):
        load_pretrained_encoder(ForecastModel(), PretrainModel(TINY_PRETRAIN).state_dict())


def test_read_checkpoint_does_not_build_a_model(tmp_path):
    path = tmp_path / "bare.pt"
    torch.save({f"net.{k}": v for k, v in random_state_dict("pretrain").items()}, path)
    loaded = read_checkpoint(path)
    assert loaded.info.model_kind == "pretrain" and loaded.info.source_format == "state_dict"
    assert "lane_mask_token" in loaded.state_dict


def test_own_format_without_config_is_an_error(tmp_path):
    model = ForecastModel(TINY_FORECAST)
    path = tmp_path / "model.pt"
    save_checkpoint(path, model, "forecast", TINY_FORECAST, "v1")
    payload = torch.load(path, weights_only=True)
    del payload["model_config"]
    torch.save(payload, path)
    with pytest.raises(CheckpointError, match="model_config"):
        load_model(path)
