"""fmae_eval/models/kinds/ is the one description of each model kind: every field of a ModelKind is
what the checkpoints, the predictor, the trainers and the API use, and it agrees with the network."""

from __future__ import annotations

import dataclasses
import importlib
from pathlib import Path

import pytest
import torch

import fmae_eval.models.kinds as kinds_package
from fmae_eval.models.batch import collate
from fmae_eval.models.checkpoint import (
    MODEL_CLASSES,
    CheckpointError,
    build_model,
    detect_kind,
    load_model,
    save_checkpoint,
)
from fmae_eval.models.config import MultiAgentConfig
from fmae_eval.models.constants import FOCAL_AGENT
from fmae_eval.models.kinds import MODEL_KINDS, config_class, forecasting_kinds, kind_of_config, model_kind
from fmae_eval.models.nets.multiagent import scored_agents
from fmae_eval.tasks import TASKS
from tests.multiagent.model_helpers import scored_batch

from .helpers import TINY_ENCODER, random_sample


@pytest.mark.parametrize("name", list(MODEL_KINDS))
def test_every_kind_builds_its_network_from_its_sizes_and_is_told_by_its_markers(name: str) -> None:
    kind = model_kind(name)
    config = kind.sized("tiny", 0.1)
    assert type(config) is kind.config_class is config_class(name) and kind_of_config(config) is kind
    assert config.encoder.drop_path == 0.1
    model = build_model(name, config)
    assert type(model) is kind.model_class is MODEL_CLASSES[name]
    assert detect_kind(model.state_dict(), "tiny") == name  # a Lightning file of the kind is told by its markers
    if kind.for_encoder is not None:
        fitted = kind.for_encoder(TINY_ENCODER, 0.0)
        assert type(fitted) is kind.config_class and fitted.encoder == dataclasses.replace(TINY_ENCODER, drop_path=0.0)


def test_the_kinds_that_forecast_are_the_tasks_kinds_and_one_kind_pretrains() -> None:
    # every task with a model (Task.has_model; a task without one names none) has its kind
    assert {k.name for k in forecasting_kinds()} == {t.model_kind for t in TASKS.values() if t.has_model}
    assert all(not t.model_kind for t in TASKS.values() if not t.has_model)
    assert all(k.forecaster is not None and k.for_encoder is not None for k in forecasting_kinds())
    pretraining = [k for k in MODEL_KINDS.values() if k.pretraining]
    assert len(pretraining) == 1 and pretraining[0].task is None and pretraining[0].forecaster is None
    with pytest.raises(ValueError, match="unknown model kind 'nope'; expected one of"):
        model_kind("nope")
    with pytest.raises(TypeError, match="not a model config: dict"):
        kind_of_config({})


def test_the_focal_forecaster_is_the_models_focal_forecast_in_one_slot() -> None:
    kind = MODEL_KINDS["forecast"]
    assert kind.forecaster is not None
    model = build_model("forecast", kind.sized("tiny", 0.0)).eval()
    generator = torch.Generator().manual_seed(4)
    batch = collate([random_sample(5, 4, generator, "a"), random_sample(3, 6, generator, "b")])
    with torch.inference_mode():
        forecast = kind.forecaster(model)(batch)
        reference = model(batch)
    assert forecast.agents.tolist() == [[FOCAL_AGENT], [FOCAL_AGENT]]
    assert forecast.y_hat.dtype == torch.float64 and forecast.y_hat.shape == (2, 6, 1, 60, 2)
    torch.testing.assert_close(forecast.y_hat[:, :, 0].float(), reference["y_hat"], rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(forecast.pi, reference["pi"], rtol=1e-4, atol=1e-4)


def test_the_joint_forecaster_places_every_scored_agents_trajectory_in_the_scene() -> None:
    kind = MODEL_KINDS["multiagent"]
    assert kind.forecaster is not None
    model = build_model("multiagent", kind.sized("tiny", 0.0)).eval()
    batch = scored_batch(2)
    with torch.inference_mode():
        forecast = kind.forecaster(model)(batch)
        reference = model(batch)
    scored = scored_agents(batch)
    assert forecast.agents.tolist() == [[n if s else -1 for n, s in enumerate(row)] for row in scored.tolist()]
    centres = batch["x_centers"].double()[:, None, :, None, :]
    expected = (reference["y_hat"].double() + centres)[scored.nonzero(as_tuple=True)[0], :,
                                                       scored.nonzero(as_tuple=True)[1]]
    got = forecast.y_hat[scored.nonzero(as_tuple=True)[0], :, scored.nonzero(as_tuple=True)[1]]
    torch.testing.assert_close(got, expected, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(forecast.pi, reference["pi"], rtol=1e-4, atol=1e-4)


def test_every_module_of_the_kinds_folder_is_a_kind_that_a_task_or_pretraining_names() -> None:
    # each kind is the KIND of its own module, read because a Task.model_kind (or pre-training) names it:
    # a module no task names would be a kind nothing reads
    folder = Path(kinds_package.__file__).parent
    modules = {p.stem for p in folder.glob("*.py")} - {"__init__", "base"}
    assert modules == set(MODEL_KINDS)
    for name in modules:
        assert importlib.import_module(f"fmae_eval.models.kinds.{name}").KIND is MODEL_KINDS[name]
    assert set(MODEL_KINDS) == {t.model_kind for t in TASKS.values() if t.has_model} | {
        k.name for k in MODEL_KINDS.values() if k.pretraining}


def test_the_joint_head_config_is_the_kind_of_its_tasks_steps_and_older_checkpoints_load(tmp_path: Path) -> None:
    # one joint-head config (MultiAgentConfig) for the multi-agent and WOMD kinds, told by its steps
    womd, multiagent = MODEL_KINDS["womd"], MODEL_KINDS["multiagent"]
    assert womd.config_class is multiagent.config_class is MultiAgentConfig
    assert kind_of_config(MultiAgentConfig()) is multiagent
    assert kind_of_config(MultiAgentConfig(history_steps=11, future_steps=80)) is womd
    assert (womd.default_config().history_steps, womd.default_config().future_steps) == (11, 80)
    with pytest.raises(TypeError, match=r"a MultiAgentConfig of 20 \+ 30 steps is no model kind's \(steps: "
                                        r"multiagent's 50 \+ 60, womd's 11 \+ 80\)"):
        kind_of_config(MultiAgentConfig(history_steps=20, future_steps=30))
    # a multi-agent checkpoint of an fmae before the joint head's steps: its model_config has none of them
    path = save_checkpoint(tmp_path / "ma.ckpt", build_model("multiagent", multiagent.sized("tiny", 0.0)), "multiagent",
                           multiagent.sized("tiny", 0.0), "v1")
    payload = torch.load(path, weights_only=True)
    for key in ("history_steps", "future_steps"):
        del payload["model_config"][key]
    torch.save(payload, path)
    model, info = load_model(path)
    assert info.model_kind == "multiagent" and info.model_config == multiagent.sized("tiny", 0.0)
    # a WOMD checkpoint stored its steps (WomdConfig's fields, the same names): it loads as the WOMD kind's
    womd_config = womd.sized("tiny", 0.0)
    path = save_checkpoint(tmp_path / "womd.ckpt", build_model("womd", womd_config), "womd", womd_config, "v1")
    assert load_model(path)[1].model_config == womd_config
    # a file saying "multiagent" over a config of WOMD's steps is refused in one line
    payload = torch.load(path, weights_only=True)
    payload["model_kind"] = "multiagent"
    torch.save(payload, tmp_path / "wrong.ckpt")
    with pytest.raises(CheckpointError, match=r"wrong.ckpt: stored model_config is a womd model's, not a multiagent "
                                              r"one's; the checkpoint is damaged or was not written by fmae$"):
        load_model(tmp_path / "wrong.ckpt")
    with pytest.raises(TypeError, match="a womd checkpoint needs a WomdModel and a MultiAgentConfig of its kind"):
        save_checkpoint(tmp_path / "x.ckpt", build_model("womd", womd_config), "womd", MultiAgentConfig(), "v1")
