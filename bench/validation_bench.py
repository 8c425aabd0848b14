"""Validation speed: `python bench/validation_bench.py [--batch-size 32] [--threads 2] [--rounds 3]`.

What `fmae train` runs after each epoch of the forecasting model (``trainers.engine.evaluate``: the
validation loss and displacement metrics over the validation batches), through the model's reference
modules (what the trainers ran before, and with ``--reference-step``) and through its fast eval path
(``fmae_eval.models.fast.evaluation_forward``, what they run now). Full-size model (the paper's sizes),
eval mode, on ``bench/train_bench.py``'s mixed batches (the real AV2 scenario when FMAE_SHARED_DATA has
it, and synthetic scenarios of varied sizes), collated once beforehand. The two are timed interleaved,
round by round, so a noisy machine hits them alike; each round validates every batch once. Before
timing, both validate the same batches and their metrics are compared (relative difference; the
fast path computes the same function up to float rounding).
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "bench"))
sys.path.insert(0, str(REPO))

from train_bench import batches_of, load_samples  # noqa: E402

from fmae_eval.allocator import tune_for_training  # noqa: E402
from fmae_eval.distributed import Dist  # noqa: E402
from fmae_eval.models.checkpoint import build_model  # noqa: E402
from fmae_eval.models.fast import evaluation_forward  # noqa: E402
from trainers.engine import evaluate  # noqa: E402
from trainers.phases import phase_for  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--batches", type=int, default=4, help="validation batches per round")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--synthetic", type=int, default=128, help="number of synthetic scenarios")
    parser.add_argument("--shared", type=Path,
                        default=Path(os.environ.get("FMAE_SHARED_DATA", REPO.parent / "shared" / "data")))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    tune_for_training()  # the allocator setting of `fmae train`, whose process validates
    load = os.getloadavg()
    print(f"machine: {platform.machine()}, {os.cpu_count()} CPUs, torch {torch.__version__}, {args.threads} threads, "
          f"load average {load[0]:.1f} {load[1]:.1f} {load[2]:.1f}")
    real, synth = load_samples(args.shared, args.synthetic)
    batches = batches_of(real, synth, args.batch_size, args.batches)
    scenarios = sum(len(b["scenario_id"]) for b in batches)
    print(f"inputs: {args.batches} batches of {args.batch_size} ({'the real scenario + ' if real else ''}synthetic "
          f"scenarios, mean {float(batches[0]['num_actors'].float().mean()):.0f} agents and "
          f"{float(batches[0]['num_lanes'].float().mean()):.0f} lanes in the first)")
    torch.manual_seed(0)
    model = build_model("forecast")
    phase = phase_for("forecast")
    one = Dist(0, 1, 0, torch.device("cpu"), False)
    forwards = {"reference": model, "fast": evaluation_forward(model)}
    results = {path: evaluate(model, phase, batches, one, forward=forward)  # type: ignore[arg-type]
               for path, forward in forwards.items()}
    worst = max(abs(results["fast"][k] - v) / max(abs(v), 1e-12) for k, v in results["reference"].items())
    print(f"metrics, fast against reference: largest relative difference {worst:.1e} over "
          f"{len(results['reference'])} values ({', '.join(results['reference'])})")
    times: dict[str, list[float]] = {path: [] for path in forwards}
    for _ in range(args.rounds):
        for path, forward in forwards.items():
            start = time.perf_counter()
            evaluate(model, phase, batches, one, forward=forward)  # type: ignore[arg-type]
            times[path].append(time.perf_counter() - start)
    for path, seconds in times.items():
        print(f"validation {path:9s}: {scenarios / statistics.median(seconds):7.1f} scenarios/s (median of "
              f"{args.rounds}; rounds {', '.join(f'{scenarios / s:.1f}' for s in seconds)})")
    ratio = statistics.median(times["reference"]) / statistics.median(times["fast"])
    print(f"fast against reference: {ratio:.2f}x")
    load = os.getloadavg()
    print(f"load average at the end {load[0]:.1f} {load[1]:.1f} {load[2]:.1f}")


if __name__ == "__main__":
    main()
