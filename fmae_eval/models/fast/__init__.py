"""The fast paths: exact rewrites of the networks' computation (``fmae_eval.models.nets``), asked for explicitly.

- inference: ``fast_forecaster(model)`` (``fast_forecast``; ``evaluation_forward(model)``, what validation
  calls; ``forget_derived(model)`` after a fused optimizer step, see ``inference.forget_derived``),
  ``fast_multiagent(model)`` (``fast_multiagent``), over the rewrites in ``agent_inference``,
  ``lane_inference``, ``encoder_inference`` and ``inference`` (eval mode, no autograd), parts side by side
  on the CPU's threads (``side_by_side``);
- training: ``training_forward(model)`` (``train_fast``), over ``train_embeddings``: the train-mode
  forward with autograd, the same losses and RNG draws as the model's own ``forward``;
- ``submodules``: typed views of the networks' module containers, for the type checker.

Each computes the same function of the same parameters as the reference, up to float rounding, and
falls back to the reference where its rewrite does not apply.
"""

from fmae_eval.models.fast.fast_forecast import FastForecaster, evaluation_forward, fast_forecaster
from fmae_eval.models.fast.fast_multiagent import FastMultiAgent, fast_multiagent
from fmae_eval.models.fast.inference import forget_derived
from fmae_eval.models.fast.train_fast import FastTraining, training_forward

__all__ = ["FastForecaster", "FastMultiAgent", "FastTraining", "evaluation_forward", "fast_forecaster",
           "fast_multiagent", "forget_derived", "training_forward"]
