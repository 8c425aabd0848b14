"""The fast inference path of a ``MultiAgentModel``, asked for explicitly: ``fast_multiagent(model)``.

The same rewrites as ``fast_forecast`` (exact agent and lane embeddings, the encoder over the
real tokens only, packed), then the joint head for the agents asked for only (``fmae predict``:
the scored ones), its first layer split: ``W [token, e_k] + b = W_token token + (W_onehot[:, k] + b)``,
so the token's part is computed once for all K worlds. Outputs agree with the reference up to
float rounding; the trajectories of agents not asked for are 0.

Under autocast it runs too, with the reference's precisions (as ``fast_forecast``, through the same
encoder and embedding rewrites): bfloat16 matrix products and attention; LayerNorm, softmax and the
residual stream in float32 (docs/gpu.md). The outputs have the reference's dtypes.
"""

from __future__ import annotations

import torch
from torch import Tensor

from fmae_eval.constants import XY
from fmae_eval.models.fast import encoder_inference
from fmae_eval.models.fast.fast_forecast import embed_packed
from fmae_eval.models.fast.submodules import linear_layer, transformer_blocks
from fmae_eval.models.nets import scene
from fmae_eval.models.nets.multiagent import MultiAgentModel


class FastMultiAgent:
    """``forecast(batch, agents)`` of an eval-mode ``MultiAgentModel``, without autograd.

    With an attention layer the rewrite does not cover, the reference runs. Under autocast the fast
    path runs, with the reference's precisions (see the module docstring).
    """

    def __init__(self, model: MultiAgentModel) -> None:
        self.model = model

    def _applies(self) -> bool:
        model = self.model
        if any(m.training for m in model.modules()):
            raise ValueError("the fast path computes the eval-mode model; call model.eval() first")
        return all(encoder_inference.supports_fast_path(block) for block in transformer_blocks(model.blocks))

    @torch.no_grad()
    def forecast(self, batch: scene.Batch, agents: Tensor | None = None) -> dict[str, Tensor]:
        """{"y_hat": (B, K, N, 60, 2), "pi": (B, K)} as ``MultiAgentModel.forward``, for the (B, N) ``agents``
        asked for (default: every real agent; others 0)."""
        real = scene.agent_valid(batch)
        wanted = real if agents is None else agents & real
        if not self._applies():
            out = self.model(batch)
            return {"y_hat": out["y_hat"] * wanted[:, None, :, None, None], "pi": out["pi"]}
        model = self.model
        dim, modes, steps = model.config.encoder.embed_dim, model.config.num_modes, model.config.future_steps
        batch_size, num_agents = real.shape
        packed = embed_packed(model, batch, real)
        tokens, layout, packed_index, valid = packed.tokens, packed.layout, packed.packed_index, packed.valid
        for block in transformer_blocks(model.blocks):  # every token: the world logits read the mean of all of them
            tokens = encoder_inference.block_fast(block, tokens, layout)
        tokens = model.norm(tokens)

        counts = valid.sum(dim=1).clamp_min(1).to(tokens.dtype)
        pooled = tokens.new_zeros(batch_size, dim).index_add_(0, layout.scenario, tokens) / counts[:, None]
        one_hot = model.one_hot_mask.to(tokens.dtype)
        worlds = torch.cat([pooled[:, None].expand(-1, modes, -1), one_hot[None].expand(batch_size, -1, -1)], dim=-1)
        pi = model.prob_decoder(worlds).squeeze(-1)

        mlp = model.traj_decoder.mlp
        first, rest = linear_layer(mlp, 0), mlp[1:]
        rows = packed_index[:, :num_agents][wanted]  # (A,) packed rows of the agents asked for
        token_part = tokens[rows] @ first.weight[:, :dim].t()  # (A, hidden), once for all worlds
        world_part = one_hot @ first.weight[:, dim:].t() + first.bias  # (K, hidden)
        # out of place: under autocast token_part is bfloat16 and world_part float32 (its bias), the sum float32
        trajectories = rest(token_part[:, None, :] + world_part[None]).view(-1, modes, steps, XY)
        # the head's output dtype (bfloat16 under autocast, as the reference's), not the encoder's float32:
        # an indexed assignment does not cast
        y_hat = trajectories.new_zeros(batch_size, num_agents, modes, steps, XY)
        y_hat[wanted] = trajectories
        return {"y_hat": y_hat.transpose(1, 2), "pi": pi}


def fast_multiagent(model: MultiAgentModel) -> FastMultiAgent:
    """The fast inference path of ``model`` (in eval mode); see ``FastMultiAgent``."""
    return FastMultiAgent(model)
