"""The multi-agent model: shapes, its joint head, padding invariance, loss, metrics, checkpoints."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from av2.datasets.motion_forecasting.eval.metrics import (
    compute_world_ade,
    compute_world_fde,
    compute_world_misses,
)
from torch.nn import functional as F

from fmae_eval.models import (
    CheckpointMismatchError,
    MultiAgentConfig,
    MultiAgentModel,
    PretrainModel,
    collate,
    load_model,
    load_pretrained_encoder,
    save_checkpoint,
)
from fmae_eval.models.checkpoint import is_encoder_tensor
from fmae_eval.models.nets.multiagent import scored_agents
from tests.models.helpers import TINY_PRETRAIN, lightning_checkpoint
from trainers.multiagent import MultiAgentMetricSums, best_world, multiagent_loss

from .model_helpers import (
    PAPER_HEAD_SHAPES,
    TINY_MULTIAGENT,
    paper_multiagent_shapes,
    paper_multiagent_state_dict,
    scored_batch,
    scored_sample,
)

T = 60


def tiny_model(seed: int = 0) -> MultiAgentModel:
    torch.manual_seed(seed)
    return MultiAgentModel(TINY_MULTIAGENT).eval()


def test_outputs_every_agents_joint_modes_and_one_logit_per_world() -> None:
    batch = scored_batch()
    out = tiny_model()(batch)
    assert out["y_hat"].shape == (3, 6, 7, T, 2) and out["pi"].shape == (3, 6)
    assert torch.isfinite(out["y_hat"]).all() and torch.isfinite(out["pi"]).all()
    assert scored_agents(batch).tolist() == [[True, False, True, False, False, False, False],
                                             [False, True, False, False, False, False, False],
                                             [True, False, False, True, False, False, True]]


def test_world_k_decodes_each_agent_token_with_the_one_hot_of_k_and_the_mean_of_real_tokens() -> None:
    model = tiny_model()
    batch = scored_batch()
    with torch.no_grad():
        tokens, padding = model.encode(batch)
        out = model.decode(tokens, padding, 7)
        for b in range(3):
            real = tokens[b][~padding[b]]
            scene = real.mean(dim=0)
            for k in range(6):
                e_k = F.one_hot(torch.tensor(k), 6).float()
                logit = model.prob_decoder(torch.cat([scene, e_k]))
                torch.testing.assert_close(out["pi"][b, k], logit[0])
                for n in range(7):
                    traj = model.traj_decoder(torch.cat([tokens[b, n], e_k])).view(T, 2)
                    torch.testing.assert_close(out["y_hat"][b, k, n], traj)


def test_padding_never_changes_a_scenes_forecast() -> None:
    model = tiny_model()
    alone = collate([scored_sample(3, 2, 5, (0, 1))])
    padded = collate([scored_sample(3, 2, 5, (0, 1)), scored_sample(9, 8, 6, (2,))])
    with torch.no_grad():
        a, b = model(alone), model(padded)
    torch.testing.assert_close(b["y_hat"][0, :, :3], a["y_hat"][0], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(b["pi"][0], a["pi"][0], atol=1e-5, rtol=1e-5)


def _hand_batch() -> dict:
    """One scene, 3 agents: 0 and 1 scored, 2 not; agent 1 unobserved after step 30."""
    batch = collate([scored_sample(3, 2, 9, (0, 1))])
    batch["y"] = torch.zeros(1, 3, T, 2)
    batch["x_padding_mask"][0, :, 50:] = False
    batch["x_padding_mask"][0, 1, 50 + 30:] = True
    return batch


def test_joint_winner_takes_all_picks_the_world_best_for_the_scored_agents() -> None:
    batch = _hand_batch()
    y_hat = torch.zeros(1, 2, 3, T, 2)
    y_hat[0, 0, :2] = 1.0  # world 0: the scored agents 1 m (x) + 1 m (y) off, the unscored one exact
    y_hat[0, 1, :2] = 2.0  # world 1: the scored agents farther off, the unscored one exact too ...
    y_hat[0, 1, 1, 30:] = -50.0  # ... and wrong where agent 1 is not observed (must not count)
    y_hat[0, 0, 2] = 100.0  # world 0 is bad for the unscored agent: it must not matter
    y_hat.requires_grad_(True)
    pi = torch.tensor([[0.3, -0.2]], requires_grad=True)
    assert best_world(y_hat.detach(), batch["y"], torch.tensor([[[True] * T, [True] * 30 + [False] * 30,
                                                                 [False] * T]])).tolist() == [0]
    out = multiagent_loss({"y_hat": y_hat, "pi": pi}, batch)
    chosen = y_hat[0, 0]
    observed = ~batch["x_padding_mask"][0, :, 50:]
    expected_reg = F.smooth_l1_loss(chosen[observed], torch.zeros_like(chosen[observed]))
    torch.testing.assert_close(out["reg_loss"], expected_reg.detach())
    torch.testing.assert_close(out["cls_loss"], F.cross_entropy(pi.detach(), torch.tensor([0])))
    out["loss"].backward()
    assert y_hat.grad[0, 1].abs().sum() == 0 and y_hat.grad[0, 0, 2].abs().sum() > 0  # the unscored agent learns too
    assert pi.grad.abs().sum() > 0


def test_validation_metrics_agree_with_av2_world_metrics() -> None:
    rng = np.random.default_rng(4)
    batch = scored_batch(3)
    batch["x_padding_mask"][..., 50:] = batch["x_key_padding_mask"].unsqueeze(-1)  # real agents: full futures
    y = torch.from_numpy(rng.normal(size=(3, 7, T, 2)).cumsum(axis=2)).float()
    y_hat = y.unsqueeze(1) + torch.from_numpy(rng.normal(scale=1.5, size=(3, 6, 7, T, 2)).cumsum(axis=3)).float()
    batch["y"] = y
    sums = MultiAgentMetricSums.zeros()
    sums.add_forecast({"y_hat": y_hat, "pi": torch.zeros(3, 6)}, batch)
    scored = scored_agents(batch).numpy()
    ade, fde, misses, actors = [], [], 0, 0
    for b in range(3):
        forecast = y_hat[b].permute(1, 0, 2, 3).numpy()[scored[b]].astype(np.float64)  # (M, K, T, 2)
        truth = y[b].numpy()[scored[b]].astype(np.float64)
        world_fde = compute_world_fde(forecast, truth)
        best = int(np.argmin(world_fde))
        fde.append(world_fde[best])
        ade.append(compute_world_ade(forecast, truth)[best])
        misses += int(compute_world_misses(forecast, truth, 2.0)[:, best].sum())
        actors += forecast.shape[0]
    np.testing.assert_allclose(sums.means(), [np.mean(ade), np.mean(fde), misses / actors], rtol=1e-5)


def test_own_checkpoint_round_trip_records_the_task(tmp_path) -> None:
    model = tiny_model(3)
    path = save_checkpoint(tmp_path / "ma.ckpt", model, "multiagent", model.config, "1")
    loaded, info = load_model(path)
    assert isinstance(loaded, MultiAgentModel) and info.model_kind == "multiagent"
    assert info.model_config == TINY_MULTIAGENT and info.feature_version == "1"
    batch = scored_batch(1)
    with torch.no_grad():
        a, b = model(batch), loaded(batch)
    assert torch.equal(a["y_hat"], b["y_hat"]) and torch.equal(a["pi"], b["pi"])


def test_paper_key_layout_is_the_models() -> None:
    names = {k: tuple(v.shape) for k, v in MultiAgentModel().state_dict().items()}
    assert names == paper_multiagent_shapes()


@pytest.mark.parametrize("layout", ["lightning", "state_dict"])
def test_paper_multiagent_checkpoint_loads_strictly(tmp_path, layout) -> None:
    state = paper_multiagent_state_dict(seed=2)
    path = tmp_path / "ma.ckpt"
    torch.save(lightning_checkpoint(state) if layout == "lightning" else state, path)
    model, info = load_model(path)
    assert isinstance(model, MultiAgentModel) and info.model_kind == "multiagent"
    assert info.source_format == layout and info.model_config == MultiAgentConfig()
    for name, tensor in state.items():
        assert torch.equal(model.state_dict()[name], tensor), name


def test_paper_multiagent_checkpoint_missing_a_head_tensor_is_named(tmp_path) -> None:
    state = paper_multiagent_state_dict()
    del state["prob_decoder.mlp.4.bias"]
    path = tmp_path / "ma.ckpt"
    torch.save(lightning_checkpoint(state), path)
    with pytest.raises(CheckpointMismatchError, match="prob_decoder.mlp.4.bias"):
        load_model(path)


def test_pretrained_encoder_transfer_leaves_exactly_the_joint_head_at_init(tmp_path) -> None:
    torch.manual_seed(0)
    pretrain = PretrainModel(TINY_PRETRAIN)
    path = save_checkpoint(tmp_path / "mae.ckpt", pretrain, "pretrain", TINY_PRETRAIN, "1")
    model = MultiAgentModel(TINY_MULTIAGENT)
    transfer = load_pretrained_encoder(model, path)
    assert set(transfer.left_at_init) == {n for n in model.state_dict() if n.startswith(tuple(
        {k.split(".")[0] + "." for k in PAPER_HEAD_SHAPES}))} | {"one_hot_mask"}
    assert set(transfer.loaded) == {n for n in model.state_dict() if is_encoder_tensor(n)}
    for name in transfer.loaded:
        assert torch.equal(model.state_dict()[name], pretrain.state_dict()[name]), name


@pytest.mark.parametrize("size", ["tiny", "paper"])
def test_fast_path_agrees_with_the_reference(size: str) -> None:
    from fmae_eval.models.fast.fast_multiagent import fast_multiagent
    from fmae_eval.models.sizes import multiagent_config

    torch.manual_seed(1)
    model = MultiAgentModel(multiagent_config(size)).eval()
    batch = scored_batch(7)
    with torch.no_grad():
        reference = model(batch)
    fast = fast_multiagent(model).forecast(batch, scored_agents(batch))
    mask = scored_agents(batch)[:, None, :, None, None]
    torch.testing.assert_close(fast["pi"], reference["pi"], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(fast["y_hat"], reference["y_hat"] * mask, atol=1e-4, rtol=1e-4)
    everyone = fast_multiagent(model).forecast(batch)["y_hat"]
    real = batch["x_key_padding_mask"].logical_not()[:, None, :, None, None]
    torch.testing.assert_close(everyone, reference["y_hat"] * real, atol=1e-4, rtol=1e-4)


def test_world_probabilities_depend_on_the_scene() -> None:
    """The world logits read the scene through a non-linear head: with a linear one the scene's
    term would be the same for every world and cancel in the softmax."""
    model = tiny_model()
    with torch.no_grad():
        probabilities = model(scored_batch())["pi"].softmax(dim=-1)
    assert (probabilities - probabilities[:1]).abs().max() > 1e-4
