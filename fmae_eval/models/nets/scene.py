"""Token inputs built from a collated batch (see ``batch.py``), shared by both models.

Everything here follows docs/CONVENTIONS.md "Batching and model inputs"; none of it
has parameters.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from fmae_eval.models.constants import AGENT_ATTR_COMBINED_TYPE

Batch = dict[str, object]


def tensor(batch: Batch, key: str) -> Tensor:
    """`batch[key]`; raises TypeError unless it is a tensor."""
    value = batch[key]
    if not isinstance(value, Tensor):
        raise TypeError(f"batch[{key!r}] must be a tensor, got {type(value).__name__}")
    return value


def type_rows(table: Tensor, types: Tensor) -> Tensor:
    """``table[types]``: (..., D) rows of the (T, D) type embedding ``table`` for the long ``types``.

    The same values as indexing, with a backward whose sums are the same from run to run: indexing's
    backward (``index_put_`` with accumulate) adds each token's gradient into its type's row with
    atomic adds spread over the CPU threads once a batch has enough tokens, so the order of the adds,
    and the gradient's last bits, followed the threads' timing (the machine's load);
    ``F.embedding``'s backward gives each thread its own rows and adds the tokens in order."""
    return F.embedding(types, table)


def agent_valid(batch: Batch) -> Tensor:
    """(B, N) True for real agents."""
    return ~tensor(batch, "x_key_padding_mask")


def lane_valid(batch: Batch) -> Tensor:
    """(B, M) True for real lane segments."""
    return ~tensor(batch, "lane_key_padding_mask")


def history_steps(batch: Batch) -> int:
    """The batch's history steps (50 for Argoverse 2, 11 for WOMD): the length of its ``x``; the
    current step is the last of them, the steps after it the future."""
    return int(tensor(batch, "x").shape[-2])


def future_step_valid(batch: Batch) -> Tensor:
    """(B, N, 60) True where the agent is observed at that future step."""
    return ~tensor(batch, "x_padding_mask")[..., history_steps(batch):]


def has_future(batch: Batch) -> Tensor:
    """(B, N) True for real agents with at least one observed future step."""
    return future_step_valid(batch).any(dim=-1) & agent_valid(batch)


def history_features(batch: Batch) -> Tensor:
    """(B, N, 50, 4): [dx, dy, speed diff, not-padded]."""
    x = tensor(batch, "x")
    observed = ~tensor(batch, "x_padding_mask")[..., :history_steps(batch)]
    speed_diff = tensor(batch, "x_velocity_diff").to(x.dtype)
    return torch.cat([x, speed_diff.unsqueeze(-1), observed.unsqueeze(-1).to(x.dtype)], dim=-1)


def future_features(batch: Batch) -> Tensor:
    """(B, N, 60, 3): [y_x, y_y, not-padded]."""
    y = tensor(batch, "y")
    return torch.cat([y, future_step_valid(batch).unsqueeze(-1).to(y.dtype)], dim=-1)


def lane_offsets(batch: Batch) -> Tensor:
    """(B, M, 20, 2): lane points relative to their lane center (padded points included)."""
    return tensor(batch, "lane_positions") - tensor(batch, "lane_centers").unsqueeze(-2)


def lane_features(batch: Batch) -> Tensor:
    """(B, M, 20, 3): [point - lane center (x, y), not-padded]."""
    offsets = lane_offsets(batch)
    observed = ~tensor(batch, "lane_padding_mask")
    return torch.cat([offsets, observed.unsqueeze(-1).to(offsets.dtype)], dim=-1)


def _position(centers: Tensor, angles: Tensor) -> Tensor:
    return torch.cat([centers, torch.cos(angles).unsqueeze(-1), torch.sin(angles).unsqueeze(-1)], dim=-1)


def agent_position_features(batch: Batch) -> Tensor:
    """(B, N, 4): [center x, center y, cos, sin] of the heading at the current step."""
    return _position(tensor(batch, "x_centers"), tensor(batch, "x_angles")[..., history_steps(batch) - 1])


def lane_position_features(batch: Batch) -> Tensor:
    """(B, M, 4): [center x, center y, cos, sin] of the lane angle."""
    return _position(tensor(batch, "lane_centers"), tensor(batch, "lane_angles"))


def agent_types(batch: Batch) -> Tensor:
    """(B, N) long combined agent type."""
    return tensor(batch, "x_attr")[..., AGENT_ATTR_COMBINED_TYPE].long()


def embed_rows(module: nn.Module, features: Tensor, valid: Tensor, out_dim: int) -> Tensor:
    """Run ``module`` on the valid rows of (B, K, ...) ``features`` only; zeros elsewhere.

    Returns (B, K, out_dim). The module sees (rows, ...) inputs.
    """
    batch, count = valid.shape
    flat_valid = valid.reshape(batch * count)
    if not bool(flat_valid.any()):
        return features.new_zeros(batch, count, out_dim)
    rows = features.reshape(batch * count, *features.shape[2:])[flat_valid]
    embedded = module(rows)
    # the buffer takes the module's output dtype, which differs from the input's under autocast
    out = embedded.new_zeros(batch * count, out_dim)
    out = out.index_put((flat_valid.nonzero(as_tuple=True)[0],), embedded)
    return out.view(batch, count, out_dim)


def embed_all_slots(module: nn.Module, features: Tensor, valid: Tensor) -> Tensor:
    """Run ``module`` on every slot of (B, K, ...) ``features``, padded ones as zero inputs.

    What the paper's code does with the lane embedding: its BatchNorm, in training, then takes its
    statistics over every slot of the padded batch. A collated batch's padded lane slots are zeros
    already; zeroing them here makes whatever a padded slot holds irrelevant. Returns (B, K, out).
    """
    batch, count = valid.shape
    zeroed = features.masked_fill(~valid.view(batch, count, *(1,) * (features.ndim - 2)), 0.0)
    embedded = module(zeroed.reshape(batch * count, *features.shape[2:]))
    return embedded.view(batch, count, -1)


def embed_lanes(module: nn.Module, batch: Batch, out_dim: int, all_slots: bool) -> Tensor:
    """(B, M, out_dim) lane tokens: over every lane slot (``all_slots``, see ``embed_all_slots``) or
    the real lanes only (padded slots zero)."""
    features, lanes = lane_features(batch), lane_valid(batch)
    if all_slots:
        return embed_all_slots(module, features, lanes)
    return embed_rows(module, features, lanes, out_dim)
