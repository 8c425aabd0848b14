"""fmae against the paper's own code, same weights, same process: `python bench/paper_bench.py --paper PATH
[--paper-deps PATH]`.

``--paper`` is a copy of the paper's code (jchengai/forecast-mae: the folder holding ``src/``), imported
from there at run time, never copied into this repository; ``--paper-deps`` a folder with the two
packages its model modules import, timm (``DropPath``) and natten (``NeighborhoodAttention1D``),
installed apart from the project's environment (docs/performance.md "Against the paper's code" has the
commands). Without ``--paper``, or when its modules do not import, the bench prints one line saying
why and exits 0.

The paper's ``ModelForecast`` and ``ModelMAE`` are built at their default sizes and loaded with the
state dict of fmae's models (docs/CONVENTIONS.md: the parameter layout is the paper's), and fed the
paper's batch: the dict its ``collate_fn`` builds, converted here from fmae's batch of the same features
(``paper_batch``; checked against the paper's own ``collate_fn`` on the same scenarios). First it checks
equal outputs, in this run:

- eval mode: the focal forecasts of ``fmae predict``'s path (``fast_forecaster(model).forecast_focal``)
  and of the paper's ``ModelForecast``, in metres, and the mode logits; the other agents' forecasts of
  the full fast path (real agents only);
- train mode, in float32 (a batch of the smallest size timed) and float64 (8 scenarios), drop path off in both (their drop path draws differ: the paper's timm ``DropPath`` one
  mask per sample of each call, fmae's one per scenario): one training step's loss and gradients, fmae's
  fast training path (what the trainers run) against the paper's modules; for MAE the paper draws its
  masks from the global RNG, and fmae is handed the same masks (``paper_mae_mask`` replays the paper's
  draws).

Then it times, interleaved pair by pair in this one process (each batch run by the paper's code, then by
fmae's, so a noisy machine hits both alike): forecasting inference (scenarios/s; the paper's
``ModelForecast`` in eval mode under ``torch.inference_mode``, fmae's ``forecast_focal``), and the
training step (forward + loss + backward + AdamW step, ms; the paper's modules with drop path 0.2 and
``torch.optim.AdamW`` as its Lightning module builds it, fmae's fast training path and the trainers'
optimiser) for forecasting and MAE, at each batch size and thread count, on the mixed-size batches
``bench/train_bench.py`` draws (the real AV2 scenario when FMAE_SHARED_DATA has it, and synthetic
scenarios of varied sizes; features extracted once beforehand, batches collated and converted before
timing). The paper's forecasting loss is written here from its trainer's ``cal_loss``; its MAE loss
is its model's own. Prints the table work | paper | fmae | ratio with the load average.

``--paper-attention dense`` runs the paper's modules with natten's ``NeighborhoodAttention1D`` computed
densely by torch's own operations (`dense_attention_class`: same parameters, every query against its
short sequence's keys, those outside its window masked), checked against natten's module first (outputs
and input gradients in float64); natten 0.17's CPU kernels dominate the paper's forward on these short
sequences, so this is the paper's model at its fastest on a CPU, the fairer comparison there.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any, Callable

import torch
from torch import Tensor
from torch.nn import functional as F

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "bench"))
sys.path.insert(0, str(REPO))

from paper_code import PaperUnavailable, load_paper  # noqa: E402
from train_bench import GRAD_RTOL, LOSS_RTOL, ZERO_GRAD, batches_of, load_samples  # noqa: E402

import fmae_eval.models.fast.fast_forecast as batch_parts  # noqa: E402
from fmae_eval.constants import AV2_HISTORY_NUM_TIMESTEPS  # noqa: E402
from fmae_eval.models import PretrainModel  # noqa: E402
from fmae_eval.models.checkpoint import build_model  # noqa: E402
from fmae_eval.models.config import EncoderConfig, ForecastConfig, PretrainConfig  # noqa: E402
from fmae_eval.models.fast import inference as products  # noqa: E402
from fmae_eval.models.fast import training_forward  # noqa: E402
from fmae_eval.models.fast.fast_forecast import fast_forecaster  # noqa: E402
from fmae_eval.models.fast.train_fast import zero_gradient_parameters  # noqa: E402
from fmae_eval.models.nets.masking import SceneMask  # noqa: E402
from fmae_eval.predict.model_runner import _map_batches  # noqa: E402
from trainers.config import Recipe  # noqa: E402
from trainers.losses import forecast_loss  # noqa: E402
from trainers.optim import build_optimizer, decay_split  # noqa: E402

KINDS = {"forecast": "ModelForecast", "pretrain": "ModelMAE"}
FLOAT64_RTOL = 1e-9  # losses and gradients of the float64 training-step check
F64_CHECK_SCENARIOS = 8  # scenarios of the float64 training-step checks
FORECAST_TOL_M = 1e-5  # eval-mode forecasts, metres (float32 sums in another order)
# the paper collate's keys that are per-agent / per-lane tensors, padded by its pad_sequence
PAPER_AGENT_KEYS = ("x", "x_attr", "x_positions", "x_centers", "x_angles", "x_velocity", "x_velocity_diff", "y")
PAPER_LANE_KEYS = ("lane_positions", "lane_centers", "lane_angles", "lane_attr")


# ---- fmae's batch in the paper's layout ----

def paper_batch(batch: dict[str, Any]) -> dict[str, Any]:
    """The dict the paper's ``collate_fn`` builds for the scenarios of fmae's ``batch``.

    Both pad agents and lanes with zeros and masks with True; the paper pads to the largest counts
    (fmae keeps at least one lane slot), keeps ``is_intersections`` (the lane attribute's third channel)
    beside ``lane_attr``, and its per-scenario ``origin`` (B, 2) and ``theta`` (B,)."""
    agents = int(batch["num_actors"].max())
    lanes = int(batch["num_lanes"].max())
    out: dict[str, Any] = {}
    for key in (*PAPER_AGENT_KEYS, "x_padding_mask"):
        out[key] = batch[key][:, :agents].clone()
    for key in (*PAPER_LANE_KEYS, "lane_padding_mask"):
        out[key] = batch[key][:, :lanes].clone()
    out["is_intersections"] = out["lane_attr"][..., 2].clone()
    out["x_key_padding_mask"] = out["x_padding_mask"].all(-1)
    out["lane_key_padding_mask"] = out["lane_padding_mask"].all(-1)
    out["num_actors"] = (~out["x_key_padding_mask"]).sum(-1)
    out["num_lanes"] = (~out["lane_key_padding_mask"]).sum(-1)
    out["scenario_id"] = list(batch["scenario_id"])
    out["track_id"] = focal_track_ids(batch)
    out["origin"] = batch["origin"].reshape(-1, 2).clone()
    out["theta"] = batch["theta"].reshape(-1).clone()
    return out


def focal_track_ids(batch: dict[str, Any]) -> list[str]:
    """The paper's ``track_id``: each scenario's focal track id (the first of fmae's ``track_ids``)."""
    ids = batch.get("track_ids")
    return [t[0] for t in ids] if ids else [str(s) for s in batch["scenario_id"]]


def paper_samples(batch: dict[str, Any]) -> list[dict[str, Any]]:
    """Per scenario, the sample dict of the paper's extractor, cut out of fmae's batch."""
    samples = []
    for b, (n, m) in enumerate(zip(batch["num_actors"].tolist(), batch["num_lanes"].tolist())):
        sample = {key: batch[key][b, :n] for key in (*PAPER_AGENT_KEYS, "x_padding_mask")}
        sample.update({key: batch[key][b, :m] for key in (*PAPER_LANE_KEYS, "lane_padding_mask")})
        sample["is_intersections"] = batch["lane_attr"][b, :m, 2]
        sample["origin"] = batch["origin"][b].view(-1, 2)
        sample["theta"] = batch["theta"][b].view(1)
        sample["scenario_id"], sample["track_id"] = batch["scenario_id"][b], focal_track_ids(batch)[b]
        samples.append(sample)
    return samples


def check_conversion(batch: dict[str, Any], collate_fn: Callable) -> str:
    """``paper_batch`` against the paper's own ``collate_fn`` over the same scenarios: every key equal."""
    ours, theirs = paper_batch(batch), collate_fn(paper_samples(batch))
    differ = [k for k in theirs if k not in ours or (
        not torch.equal(ours[k], theirs[k]) or ours[k].dtype != theirs[k].dtype
        if isinstance(theirs[k], Tensor) else ours[k] != theirs[k])]
    if differ:
        raise SystemExit(f"paper_bench: the batch conversion differs from the paper's collate_fn in {differ}")
    return f"the batch conversion equals the paper's collate_fn ({len(theirs)} keys)"


# ---- the paper's step ----

def paper_forecast_loss(out: dict[str, Tensor], data: dict[str, Any]) -> Tensor:
    """The paper trainer's forecasting loss (its ``cal_loss``): the mode with the smallest summed L2
    error is regressed (smooth L1) and classified (cross-entropy), plus smooth L1 of the other agents'
    forecasts over their observed future steps."""
    y_hat, pi, y_hat_others = out["y_hat"], out["pi"], out["y_hat_others"]
    y, y_others = data["y"][:, 0], data["y"][:, 1:]
    best = torch.norm(y_hat[..., :2] - y.unsqueeze(1), dim=-1).sum(dim=-1).argmin(dim=-1)
    reg = F.smooth_l1_loss(y_hat[torch.arange(y_hat.shape[0]), best][..., :2], y)
    cls = F.cross_entropy(pi, best.detach())
    others = ~data["x_padding_mask"][:, 1:, AV2_HISTORY_NUM_TIMESTEPS:]
    return reg + cls + F.smooth_l1_loss(y_hat_others[others], y_others[others])


def paper_loss(model: torch.nn.Module, data: dict[str, Any], kind: str) -> Tensor:
    """The loss of the paper's training step for ``kind``."""
    if kind == "pretrain":
        return model(data)["loss"]
    return paper_forecast_loss(model(data), data)


def paper_optimizer(model: torch.nn.Module, recipe: Recipe) -> torch.optim.Optimizer:
    """AdamW as the paper's Lightning modules build it: decay on the weights of Linear / Conv /
    attention modules (the same split as fmae's, ``trainers.optim.decay_split``), torch's default
    AdamW implementation (not fused)."""
    decayed, undecayed = decay_split(model)
    params = dict(model.named_parameters())
    groups = [{"params": [params[n] for n in decayed], "weight_decay": recipe.weight_decay},
              {"params": [params[n] for n in undecayed], "weight_decay": 0.0}]
    return torch.optim.AdamW(groups, lr=recipe.lr, betas=recipe.betas, weight_decay=recipe.weight_decay)


def fmae_loss(model: torch.nn.Module, batch: dict[str, Any], mask: SceneMask | None = None) -> Tensor:
    """The loss of the trainers' step (the fast training path)."""
    forward = training_forward(model)
    if isinstance(model, PretrainModel):
        if mask is not None:
            return forward(batch, mask=mask)["loss"]
        return forward(batch, generator=torch.Generator().manual_seed(len(batch["scenario_id"])))["loss"]
    return forecast_loss(forward(batch), batch)["loss"]


def train_step(loss: Tensor, optimizer: torch.optim.Optimizer) -> None:
    """The rest of a training step after the forward pass and loss: backward, optimiser step."""
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()


# ---- models ----

def fmae_model(kind: str, drop_path: float | None = None) -> torch.nn.Module:
    """fmae's model at the paper's default sizes (drop path 0.2 unless given), seeded."""
    torch.manual_seed(0)
    if drop_path is None:
        return build_model(kind)
    encoder = EncoderConfig(drop_path=drop_path)
    config = ForecastConfig(encoder=encoder) if kind == "forecast" else PretrainConfig(encoder=encoder)
    return build_model(kind, config)


def paper_model(classes: dict[str, type], kind: str, fmae: torch.nn.Module, drop_path: float = 0.2) -> torch.nn.Module:
    """The paper's model of ``kind`` at its default sizes, with the parameters and buffers of ``fmae``."""
    model = classes[kind](drop_path=drop_path)
    model.load_state_dict(fmae.state_dict(), strict=True)
    return model.train(fmae.training)


def paper_mae_mask(batch: dict[str, Any], data: dict[str, Any], seed: int, ratios: tuple[float, float]) -> SceneMask:
    """The masks ``ModelMAE.forward`` draws after ``torch.manual_seed(seed)``, as fmae's ``SceneMask``
    over fmae's ``batch``: per scenario, a permutation of its agents with a valid future (the first
    int(n * (1 - ratio)) show their future, the other real agents their history), then per scenario a
    permutation of its lanes (the first ceil(m * (1 - ratio)) are visible)."""
    agent_ratio, lane_ratio = ratios
    generator = torch.Generator().manual_seed(seed)  # the global RNG's stream from that seed
    has_future = ~data["x_padding_mask"][:, :, AV2_HISTORY_NUM_TIMESTEPS:].all(-1)
    shape = batch["x_key_padding_mask"].shape
    future_visible = torch.zeros(shape, dtype=torch.bool)
    history_visible = ~batch["x_key_padding_mask"]
    for b in range(shape[0]):
        ids = torch.nonzero(has_future[b]).flatten()
        keep = ids[torch.argsort(torch.rand(len(ids), generator=generator))[: int(len(ids) * (1 - agent_ratio))]]
        future_visible[b, keep] = True
        history_visible[b, keep] = False
    lane_visible = torch.zeros(batch["lane_key_padding_mask"].shape, dtype=torch.bool)
    for b, m in enumerate(data["num_lanes"].tolist()):
        keep = torch.argsort(torch.rand(m, generator=generator))[: int(torch.ceil(torch.tensor(m * (1 - lane_ratio))))]
        lane_visible[b, keep] = True
    return SceneMask(history_visible=history_visible, future_visible=future_visible, lane_visible=lane_visible)


# ---- equality checks ----

def check_inference(classes: dict[str, type], batch: dict[str, Any]) -> tuple[str, bool]:
    """Eval-mode forecasts of the paper's ModelForecast and fmae's predict path, same weights."""
    model = fmae_model("forecast").eval()
    paper = paper_model(classes, "forecast", model).eval()
    data = paper_batch(batch)
    with torch.inference_mode():
        theirs = paper(data)
        focal = fast_forecaster(model).forecast_focal(batch)
        full = fast_forecaster(model)(batch)
    real = ~data["x_key_padding_mask"][:, 1:]
    agents = real.shape[1]
    y_hat = float((focal["y_hat"] - theirs["y_hat"]).abs().max())
    pi = float((focal["pi"] - theirs["pi"]).abs().max())
    others = float((full["y_hat_others"][:, :agents] - theirs["y_hat_others"])[real].abs().max())
    ok = max(y_hat, others) <= FORECAST_TOL_M and pi <= FORECAST_TOL_M
    return (f"eval forecasts |fmae - paper|: y_hat {y_hat:.1e} m, pi {pi:.1e}, y_hat_others {others:.1e} m "
            f"(tolerance {FORECAST_TOL_M:.0e}): {'OK' if ok else 'FAILED'}"), ok


def in_dtype(batch: dict[str, Any], dtype: torch.dtype) -> dict[str, Any]:
    """``batch`` with its floating-point tensors in ``dtype``."""
    return {k: v.to(dtype) if isinstance(v, Tensor) and v.is_floating_point() else v for k, v in batch.items()}


def check_training(classes: dict[str, type], kind: str, batch: dict[str, Any],
                   dtype: torch.dtype = torch.float32) -> tuple[str, bool]:
    """One training step's loss and gradients, fmae's fast path against the paper's modules, drop path off,
    models and inputs in ``dtype``."""
    default = torch.get_default_dtype()
    torch.set_default_dtype(dtype)
    try:
        return _check_training(classes, kind, in_dtype(batch, dtype), dtype)
    finally:
        torch.set_default_dtype(default)


def _check_training(classes: dict[str, type], kind: str, batch: dict[str, Any], dtype: torch.dtype) -> tuple[str, bool]:
    model = fmae_model(kind, drop_path=0.0).train()
    paper = paper_model(classes, kind, model, drop_path=0.0)
    data = paper_batch(batch)
    seed = 123
    mask = None
    if kind == "pretrain":
        config = model.config
        mask = paper_mae_mask(batch, data, seed, (paper.actor_mask_ratio, paper.lane_mask_ratio))
        assert (config.history_mask_ratio, config.lane_mask_ratio) == (paper.actor_mask_ratio, paper.lane_mask_ratio)
    torch.manual_seed(seed)
    ref = paper_loss(paper, data, kind)
    ref.backward()
    ours = fmae_loss(model, batch, mask)
    ours.backward()
    loss_err = abs(float(ours.detach()) - float(ref.detach())) / max(abs(float(ref.detach())), 1e-12)
    ref_g = {n: p.grad for n, p in paper.named_parameters() if p.grad is not None}
    our_g = {n: p.grad for n, p in model.named_parameters() if p.grad is not None}
    zero = ZERO_GRAD * max(float(g.norm()) for g in ref_g.values())
    zeros = zero_gradient_parameters(model)
    names = set(ref_g) | set(our_g)
    missing = sorted(n for n in names if n not in zeros and (n not in ref_g or n not in our_g))
    zeros_ok = all(float(g[n].norm()) < zero for g in (ref_g, our_g) for n in zeros if n in g)
    grad_err, worst = max((float((our_g[n] - ref_g[n]).norm()) / float(ref_g[n].norm()), n)
                          for n in names if n not in zeros and n not in missing)
    stats = {n: b for n, b in model.named_buffers() if "running" in n}
    paper_stats = dict(paper.named_buffers())
    stat_err = max((float((b.float() - paper_stats[n].float()).abs().max()) for n, b in stats.items()), default=0.0)
    loss_tol, grad_tol = (FLOAT64_RTOL, FLOAT64_RTOL) if dtype == torch.float64 else (LOSS_RTOL, GRAD_RTOL)
    # a float32 step's rounding can exceed its tolerance on one tensor; the float64 step decides
    verdict_beyond = "FAILED" if dtype == torch.float64 else "beyond the float32 tolerance (the float64 check decides)"
    ok = not missing and zeros_ok and loss_err <= loss_tol and grad_err <= grad_tol and stat_err <= 1e-4
    return (f"{kind} training step, {str(dtype).removeprefix('torch.')} |fmae - paper|: loss {loss_err:.1e} rel, gradients {grad_err:.1e} rel "
            f"(worst {worst}; {len(zeros)} zero up to rounding in both: {'yes' if zeros_ok else 'NO'}"
            f"{'; missing ' + ', '.join(missing) if missing else ''}), running stats {stat_err:.1e} abs: "
            f"{'OK' if ok else verdict_beyond}"), ok


# ---- timing ----

def load() -> str:
    """The load average, 1 / 5 / 15 minutes."""
    return " ".join(f"{v:.1f}" for v in os.getloadavg())


def time_inference(classes: dict[str, type], batches: list[dict[str, Any]]) -> tuple[float, float]:
    """Scenarios/s of (paper, fmae) over ``batches`` (the first a warm-up), interleaved batch by batch."""
    model = fmae_model("forecast").eval()
    paper = paper_model(classes, "forecast", model).eval()
    fast = fast_forecaster(model)
    pairs = [(paper_batch(b), b) for b in batches]
    total, count = [0.0, 0.0], 0
    with torch.inference_mode():
        paper(pairs[0][0])
        fast.forecast_focal(pairs[0][1])
        for data, batch in pairs[1:]:
            count += len(batch["scenario_id"])
            start = time.perf_counter()
            paper(data)
            middle = time.perf_counter()
            fast.forecast_focal(batch)
            total[0] += middle - start
            total[1] += time.perf_counter() - middle
    return count / total[0], count / total[1]


def time_predict_map(classes: dict[str, type], batches: list[dict[str, Any]]) -> tuple[float, float]:
    """Scenarios/s of (paper, fmae) over ``batches`` (the first a warm-up) as a group: the paper's model one
    batch after another (as its code runs them), fmae's as ``fmae predict`` runs a chunk's batches
    (``_map_batches``: S batches at a time, T // S torch threads each); the two groups alternated twice."""
    model = fmae_model("forecast").eval()
    paper = paper_model(classes, "forecast", model).eval()
    fast = fast_forecaster(model)
    timed = batches[1:]
    pairs = [paper_batch(b) for b in timed]
    total, count = [0.0, 0.0], 0
    with torch.inference_mode():
        paper(paper_batch(batches[0]))
        fast.forecast_focal(batches[0])
    for _ in range(2):
        count += sum(len(b["scenario_id"]) for b in timed)
        start = time.perf_counter()
        with torch.inference_mode():
            for data in pairs:
                paper(data)
        middle = time.perf_counter()
        list(_map_batches(lambda b: _focal(fast, b), timed, torch.device("cpu")))
        total[0] += middle - start
        total[1] += time.perf_counter() - middle
    return count / total[0], count / total[1]


def _focal(fast: Any, batch: dict[str, Any]) -> Any:
    with torch.inference_mode():  # per thread, as predict's batches set it
        return fast.forecast_focal(batch)


def forward_flops(classes: dict[str, type], batch: dict[str, Any]) -> tuple[float, float]:
    """Floating-point operations per scenario of one eval forecast of ``batch``, (paper, fmae), as torch's
    FlopCounterMode counts them (matrix products, convolutions, attention; a multiply-add is 2). The
    paper's count is of its whole padded batch, fmae's of its packed real agents and lanes. natten's
    kernels are not counted (custom operations; their share is small: 3 or 5 keys a query). fmae's
    products are counted as torch's own (FlopCounterMode does not see oneDNN's, the same products), the
    batch whole (FlopCounterMode counts its own thread only: a batch split over threads would count a part)."""
    from torch.utils.flop_counter import FlopCounterMode  # lazy: only for the bound lines

    model = fmae_model("forecast").eval()
    paper = paper_model(classes, "forecast", model).eval()
    fast = fast_forecaster(model)
    scenarios = len(batch["scenario_id"])
    counts = []
    onednn, split = products.ONEDNN, batch_parts.SPLIT_MIN_SCENARIOS
    try:
        products.ONEDNN = False
        batch_parts.SPLIT_MIN_SCENARIOS = sys.maxsize
        with torch.inference_mode():
            for run in (lambda: paper(paper_batch(batch)), lambda: fast.forecast_focal(batch)):
                counter = FlopCounterMode(display=False)
                with counter:
                    run()
                counts.append(counter.get_total_flops() / scenarios)
    finally:
        products.ONEDNN, batch_parts.SPLIT_MIN_SCENARIOS = onednn, split
    return counts[0], counts[1]


def sgemm_peak(size: int = 1024, repeats: int = 5, fmae_products: bool = False) -> float:
    """float32 matrix-product rate (FLOP/s) of a size x size product at torch's current thread count,
    best of ``repeats``: the rate a forward made only of large products could reach here; torch's
    product (``torch.mm``: MKL's, what the paper's modules run), or with ``fmae_products`` the one
    fmae's fast path runs (``fmae_eval.models.fast.inference.linear``: oneDNN's where torch has it)."""
    a, b = torch.randn(size, size), torch.randn(size, size)

    def product() -> Tensor:
        if fmae_products:
            with torch.inference_mode():
                return products.linear(a, b)
        return torch.mm(a, b)

    product()
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        product()
        best = min(best, time.perf_counter() - start)
    return 2 * size ** 3 / best


def time_training(classes: dict[str, type], kind: str, batches: list[dict[str, Any]]) -> tuple[float, float]:
    """Mean ms per training step of (paper, fmae) over ``batches`` (the first a warm-up), interleaved
    step by step; both at drop path 0.2, each with its own optimiser, from the same weights."""
    model = fmae_model(kind).train()
    paper = paper_model(classes, kind, model)
    steps = (
        (paper_optimizer(paper, Recipe()), lambda data, batch: paper_loss(paper, data, kind)),
        (build_optimizer(model, Recipe()), lambda data, batch: fmae_loss(model, batch)),
    )
    pairs = [(paper_batch(b), b) for b in batches]
    total = [0.0, 0.0]
    for n, (data, batch) in enumerate(pairs):
        for i, (optimizer, loss_of) in enumerate(steps):
            start = time.perf_counter()
            train_step(loss_of(data, batch), optimizer)
            if n:  # the first pair is the warm-up
                total[i] += time.perf_counter() - start
    return 1000 * total[0] / (len(pairs) - 1), 1000 * total[1] / (len(pairs) - 1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--paper", type=Path, help="a copy of the paper's code (the folder holding src/)")
    parser.add_argument("--paper-deps", type=Path, help="a folder with timm and natten installed (pip --target)")
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[32, 64])
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--models", nargs="+", choices=tuple(KINDS), default=list(KINDS))
    parser.add_argument("--steps", type=int, default=3, help="timed training steps per path and setting")
    parser.add_argument("--batches", type=int, default=4, help="timed inference batches per path and setting")
    parser.add_argument("--synthetic", type=int, default=128, help="number of synthetic scenarios")
    parser.add_argument("--no-timing", action="store_true", help="only the equality checks")
    parser.add_argument("--paper-attention", choices=("natten", "dense"), default="natten",
                        help="the paper's neighbourhood attention on natten's kernels, or the same computed "
                             "densely with torch's operations (checked equal to natten's first)")
    parser.add_argument("--shared", type=Path,
                        default=Path(os.environ.get("FMAE_SHARED_DATA", REPO.parent / "shared" / "data")))
    args = parser.parse_args()
    if args.paper is None:
        print("paper_bench: skipped: no --paper PATH (a copy of the paper's code, jchengai/forecast-mae)")
        return
    try:
        classes, collate_fn, notes = load_paper(args.paper.resolve(), args.paper_deps.resolve() if args.paper_deps else None,
                                                args.paper_attention)
    except PaperUnavailable as exc:
        print(f"paper_bench: skipped: {exc}")
        return
    torch.set_num_threads(max(args.threads))
    print(f"machine: {platform.machine()}, {os.cpu_count()} CPUs, torch {torch.__version__}; paper's code "
          f"from {args.paper} ({notes}); load average {load()}")
    real, synth = load_samples(args.shared, args.synthetic)
    print(f"inputs: {'the real scenario + ' if real else ''}synthetic scenarios ({len(synth)}), mixed in each "
          "batch as bench/train_bench.py draws them", flush=True)
    check_batch = batches_of(real, synth, min(args.batch_sizes), 1)[0]
    print(check_conversion(check_batch, collate_fn))
    # float64 on the first scenarios of the batch only: the paper's float64 MAE step on a whole batch
    # takes minutes and gigabytes on a busy 2-core machine
    small = batches_of(real, synth, min(*args.batch_sizes, F64_CHECK_SCENARIOS), 1)[0]
    checks = [lambda: check_inference(classes, check_batch)]
    checks += [lambda kind=kind: check_training(classes, kind, check_batch) for kind in args.models]
    checks += [lambda kind=kind: check_training(classes, kind, small, torch.float64) for kind in args.models]
    results = []
    for check in checks:
        results.append(check())
        print(results[-1][0], flush=True)
    # what decides: inference (float32, as predict runs) and the float64 training steps, where only a real
    # difference of computation exceeds the tolerance; the float32 training steps are reported
    deciding = [results[0]] + results[1 + len(args.models):]
    if not all(ok for _, ok in deciding):
        raise SystemExit("paper_bench: fmae's outputs differ from the paper's (above); no timing")
    if args.no_timing:
        return
    rows = []
    bounds: list[tuple[str, float, float, tuple[float, float], float, float]] = []
    for threads in args.threads:
        torch.set_num_threads(threads)
        for batch_size in args.batch_sizes:
            batches = batches_of(real, synth, batch_size, max(args.batches, args.steps) + 1)
            paper, fmae = time_inference(classes, batches[: args.batches + 1])
            rows.append((f"forecast inference, B={batch_size}, {threads} thread{'s' * (threads > 1)} (scenarios/s)",
                         paper, fmae, fmae / paper, load()))
            paper_flops, fmae_flops = forward_flops(classes, batches[1])
            peaks = (sgemm_peak(), sgemm_peak(fmae_products=True))
            bounds.append((rows[-1][0].removesuffix(" (scenarios/s)"), paper_flops, fmae_flops, peaks, paper, fmae))
            print(f"  {rows[-1][0]}: paper {paper:.1f}, fmae {fmae:.1f} (load {rows[-1][4]})", file=sys.stderr, flush=True)
            if threads > 1:  # fmae predict's batch map (one batch at a time at one thread: the row above)
                group = 1 + threads * max(1, args.batches // threads)
                paper_g, fmae_g = time_predict_map(classes, batches_of(real, synth, batch_size, group))
                rows.append((f"forecast inference, B={batch_size}, {threads} threads, as fmae predict runs a "
                             f"chunk's batches, {threads} at a time (scenarios/s)", paper_g, fmae_g, fmae_g / paper_g,
                             load()))
                print(f"  {rows[-1][0]}: paper {paper_g:.1f}, fmae {fmae_g:.1f} (load {rows[-1][4]})",
                      file=sys.stderr, flush=True)
            for kind in args.models:
                paper, fmae = time_training(classes, kind, batches[: args.steps + 1])
                name = "forecast" if kind == "forecast" else "MAE"
                rows.append((f"{name} train step, B={batch_size}, {threads} thread{'s' * (threads > 1)}, mixed (ms)",
                             paper, fmae, paper / fmae, load()))
                print(f"  {rows[-1][0]}: paper {paper:.0f}, fmae {fmae:.0f} (load {rows[-1][4]})",
                      file=sys.stderr, flush=True)
    print("\n| work | paper | fmae | ratio | load average after |\n|---|---|---|---|---|")
    for work, paper, fmae, ratio, after in rows:
        digits = 1 if "inference" in work else 0
        print(f"| {work} | {paper:.{digits}f} | {fmae:.{digits}f} | {ratio:.2f}x | {after} |")
    print("\nInference against its bound at this machine's float32 matrix-product peak (1024 x 1024 products, "
          "measured beside each row, each side with the products it runs: torch's for the paper, fmae's fast "
          "path's for fmae): the rate if every counted operation ran at that peak\n")
    print("| work | GFLOP/scenario paper / fmae | sgemm peak GFLOP/s paper / fmae | bound paper / fmae (scenarios/s) "
          "| measured paper / fmae | of its bound paper / fmae |\n|---|---|---|---|---|---|")
    for work, paper_flops, fmae_flops, (paper_peak, fmae_peak), paper, fmae in bounds:
        paper_bound, fmae_bound = paper_peak / paper_flops, fmae_peak / fmae_flops
        print(f"| {work} | {paper_flops / 1e9:.2f} / {fmae_flops / 1e9:.2f} | "
              f"{paper_peak / 1e9:.0f} / {fmae_peak / 1e9:.0f} | "
              f"{paper_bound:.0f} / {fmae_bound:.0f} | {paper:.1f} / {fmae:.1f} | "
              f"{paper / paper_bound:.0%} / {fmae / fmae_bound:.0%} |")
    print(f"\nload average at the end {load()}")


if __name__ == "__main__":
    main()
