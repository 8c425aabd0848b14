"""Where the fast training step's time goes: `python bench/train_profile.py [--batch-size 32] [--threads 1 2]`.

The full-size models (paper sizes, drop path 0.2), the fast training path
(``fmae_eval.models.fast.training_forward``, what the trainers step), on ``bench/train_bench.py``'s
mixed batches (the real scenario when FMAE_SHARED_DATA has it, and synthetic ones). After two
warm-up steps, ``--steps`` steps (forward + backward + AdamW) run under ``torch.profiler``; the
table of the ``--top`` operations by self CPU time is printed per model and thread count, with
the mean step time outside the profiler (timed just before, same batches) and the load average,
with the allocator settings `fmae train` uses.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import torch
from torch.profiler import ProfilerActivity, profile

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "bench"))
sys.path.insert(0, str(REPO))

from train_bench import batches_of, load_samples, step  # noqa: E402

from fmae_eval.allocator import tune_for_training  # noqa: E402
from fmae_eval.models.checkpoint import build_model  # noqa: E402
from trainers.config import Recipe  # noqa: E402
from trainers.optim import build_optimizer  # noqa: E402


def main() -> None:
    """Time, then profile, the fast step per model and thread count."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--models", nargs="+", choices=("forecast", "pretrain"), default=["forecast", "pretrain"])
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--top", type=int, default=25)
    parser.add_argument("--path", choices=("fast", "reference"), default="fast")
    parser.add_argument("--shared", type=Path,
                        default=Path(os.environ.get("FMAE_SHARED_DATA", REPO.parent / "shared" / "data")))
    args = parser.parse_args()
    tune_for_training()  # what `fmae train` runs with
    real, synth = load_samples(args.shared, 128)
    batches = batches_of(real, synth, args.batch_size, args.steps + 2)
    for kind in args.models:
        for threads in args.threads:
            torch.set_num_threads(threads)
            torch.manual_seed(0)
            model = build_model(kind).train()
            optimizer = build_optimizer(model, Recipe())
            for batch in batches[:2]:
                step(model, optimizer, batch, args.path)
            start = time.perf_counter()
            for batch in batches[2:]:
                step(model, optimizer, batch, args.path)
            mean = 1000 * (time.perf_counter() - start) / args.steps
            with profile(activities=[ProfilerActivity.CPU]) as prof:
                for batch in batches[2:]:
                    step(model, optimizer, batch, args.path)
            load = " ".join(f"{x:.1f}" for x in os.getloadavg())
            print(f"\n== {kind} {args.path} batch {args.batch_size}, {threads} thread(s): {mean:.0f} ms/step "
                  f"unprofiled, load {load}; self CPU per step:")
            rows = sorted(prof.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)
            total = sum(e.self_cpu_time_total for e in rows)
            print(f"{'operation':40s} {'ms/step':>8s} {'share':>6s} {'calls/step':>10s}")
            for e in rows[: args.top]:
                print(f"{e.key[:40]:40s} {e.self_cpu_time_total / 1000 / args.steps:8.1f} "
                      f"{e.self_cpu_time_total / total:6.1%} {e.count / args.steps:10.0f}")
            print(f"{'(all)':40s} {total / 1000 / args.steps:8.1f}  "
                  f"{sum(e.count for e in rows) / args.steps:.0f} op calls/step")


if __name__ == "__main__":
    main()
