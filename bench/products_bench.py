"""float32 matrix products, torch's (MKL) against fmae's fast path's (oneDNN): `python bench/products_bench.py`.

Times ``torch.addmm`` and ``fmae_eval.models.fast.inference.linear`` (no autograd: oneDNN's product
where torch has it) on the fast path's own shapes, interleaved, at each thread count given
(``--threads``, default 1 2), and prints GFLOP/s for both, the ratio and the largest difference of
their outputs. With ``FMAE_ONEDNN=0`` both columns are torch's.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import torch

from fmae_eval.models.fast import inference

SHAPES = {  # (rows, in, out) and where the fast path has it
    "lane per-point product, a chunk": (1020, 128, 512),
    "lane last product": (5120, 256, 128),
    "block qkv": (4672, 128, 384),
    "block fc2": (682, 512, 128),
    "agent embedding qkv": (5460, 32, 96),
    "square 1024": (1024, 1024, 1024),
}


def best_seconds(product, operands: tuple[torch.Tensor, ...], repeats: int) -> float:
    product(*operands)
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        product(*operands)
        best = min(best, time.perf_counter() - start)
    return best


def torch_product(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return torch.addmm(b, x, w.t())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--repeats", type=int, default=20)
    args = parser.parse_args()
    load = " ".join(f"{v:.1f}" for v in os.getloadavg())
    print(f"machine: {platform.machine()}, {os.cpu_count()} CPUs, torch {torch.__version__}, "
          f"oneDNN products: {inference.ONEDNN}; load average {load}")
    print("| product (rows x in -> out) | threads | torch addmm GFLOP/s | fmae linear GFLOP/s | ratio | max |diff| |")
    print("|---|---|---|---|---|---|")
    g = torch.Generator().manual_seed(0)
    for threads in args.threads:
        torch.set_num_threads(threads)
        for name, (rows, k, n) in SHAPES.items():
            x = torch.randn(rows, k, generator=g)
            w = torch.randn(n, k, generator=g) / k ** 0.5
            b = torch.randn(n, generator=g)
            flops = 2 * rows * k * n
            with torch.inference_mode():
                torch_s = fmae_s = float("inf")
                for _ in range(2):  # interleaved rounds: a noisy moment hits both
                    torch_s = min(torch_s, best_seconds(torch_product, (x, w, b), args.repeats // 2))
                    fmae_s = min(fmae_s, best_seconds(inference.linear, (x, w, b), args.repeats // 2))
                diff = float((inference.linear(x, w, b) - torch_product(x, w, b)).abs().max())
            print(f"| {name}: {rows} x {k} -> {n} | {threads} | {flops / torch_s / 1e9:.1f} | "
                  f"{flops / fmae_s / 1e9:.1f} | {torch_s / fmae_s:.2f}x | {diff:.1e} |")
    print(f"load average at the end {' '.join(f'{v:.1f}' for v in os.getloadavg())}")


if __name__ == "__main__":
    main()
