"""The one optimiser and learning-rate schedule every trainer uses.

Weight decay rule (short and explicit, as in nanoGPT): a parameter is decayed
when it is a weight of a Linear, Conv or MultiheadAttention module (the
attention input projection ``in_proj_weight`` included). Everything else is
not: biases, LayerNorm / BatchNorm scales, learned embeddings and mask tokens,
and the relative-position biases of neighbourhood attention.

Schedule (per epoch, as in the paper): linear warm-up to ``lr`` over
``warmup_epochs``, then cosine decay that reaches ``min_lr`` as training ends
(the rate of epoch e is the curve's value at the start of e).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from fmae_eval.models.fast import forget_derived
from trainers.config import Recipe

FUSED_DEVICES = ("cpu", "cuda")  # where torch has the fused AdamW kernel
DECAYED_MODULES = (nn.Linear, nn.Conv1d, nn.Conv2d, nn.Conv3d, nn.MultiheadAttention)


def decay_split(model: nn.Module) -> tuple[list[str], list[str]]:
    """(decayed, undecayed) parameter names of ``model``; every trainable parameter in exactly one."""
    decayed: list[str] = []
    undecayed: list[str] = []
    for module_name, module in model.named_modules():
        for param_name, param in module.named_parameters(recurse=False):
            if not param.requires_grad:
                continue
            name = f"{module_name}.{param_name}" if module_name else param_name
            is_weight = param_name == "weight" or param_name.endswith("_weight")
            (decayed if isinstance(module, DECAYED_MODULES) and is_weight else undecayed).append(name)
    trainable = {n for n, p in model.named_parameters() if p.requires_grad}
    if set(decayed) | set(undecayed) != trainable or set(decayed) & set(undecayed):
        raise RuntimeError("weight-decay groups do not cover every trainable parameter exactly once")
    return decayed, undecayed


def build_optimizer(model: nn.Module, recipe: Recipe) -> torch.optim.AdamW:
    """AdamW with `recipe`'s weight decay on the weights of DECAYED_MODULES only; fused where the devices allow."""
    decayed, undecayed = decay_split(model)
    params = dict(model.named_parameters())
    groups = [
        {"params": [params[n] for n in decayed], "weight_decay": recipe.weight_decay},
        {"params": [params[n] for n in undecayed], "weight_decay": 0.0},
    ]
    # the fused kernel: one op per parameter instead of about ten (on a busy CPU the optimiser step of
    # the per-op loop took a sixth of a training step); the same update, up to float rounding
    fused = all(p.is_floating_point() and p.device.type in FUSED_DEVICES for p in params.values())
    optimizer = torch.optim.AdamW(groups, lr=recipe.lr, betas=recipe.betas, fused=fused or None)
    # the fused step updates the parameters in place without bumping their version counters, which the fast
    # inference path's derived weights are keyed on (the validation runs it): those are dropped after each step
    optimizer.register_step_post_hook(lambda *_: forget_derived(model))
    return optimizer


def lr_at(epoch: int, recipe: Recipe) -> float:
    """Learning rate used during ``epoch`` (0-based)."""
    if epoch < recipe.warmup_epochs:
        return recipe.lr * (epoch + 1) / recipe.warmup_epochs
    # 0 at the first decay epoch; 1 (min_lr) would be the epoch after the last, where training ends
    progress = (epoch - recipe.warmup_epochs) / max(1, recipe.epochs - recipe.warmup_epochs)
    return recipe.min_lr + 0.5 * (recipe.lr - recipe.min_lr) * (1.0 + math.cos(math.pi * min(progress, 1.0)))


def build_scheduler(optimizer: torch.optim.Optimizer, recipe: Recipe) -> torch.optim.lr_scheduler.LambdaLR:
    """Stepped once per epoch; its state (the epoch count) is saved with the training state."""
    return torch.optim.lr_scheduler.LambdaLR(optimizer, lambda epoch: lr_at(epoch, recipe) / recipe.lr)


def clip_gradients(model: nn.Module, recipe: Recipe) -> torch.Tensor:
    """Clip the global gradient norm; returns the norm before clipping (a 0-dim tensor)."""
    return torch.nn.utils.clip_grad_norm_(model.parameters(), recipe.grad_clip_norm)
