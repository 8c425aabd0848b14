"""How torch's CPU attention kernel scales from 1 to 2 threads on the fast path's shapes, beside a matrix product
and an elementwise op: `python bench/attention_threads_bench.py [--rounds 2]`.

The fast encoder runs ``F.scaled_dot_product_attention`` on (batch, heads, tokens, head_dim), here
(32, 8, 140, 16), with a key mask (fmae_eval.models.fast.encoder_inference.block_fast). Each round times, at 1 thread
then at 2: the attention, the attention on two halves of the batch run side by side (one half on a second
Python thread), a 1024 x 1024 float32 product and ``exp`` of 5M floats. Prints the mean milliseconds and the
1-to-2-thread speed-up of each; the split's outputs are checked equal to the whole batch's.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import torch
import torch.nn.functional as F


def mean_ms(work: Callable[[], object], repeats: int) -> float:
    work()
    start = time.perf_counter()
    for _ in range(repeats):
        work()
    return (time.perf_counter() - start) / repeats * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--shape", type=int, nargs=4, default=(32, 8, 140, 16), metavar=("B", "HEADS", "TOKENS", "DIM"))
    args = parser.parse_args()
    batch, heads, tokens, dim = args.shape
    torch.manual_seed(0)
    qkv = torch.randn(batch, tokens, 3, heads, dim)
    q, k, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)  # the fast path's strided views
    mask = torch.rand(batch, 1, 1, tokens) > 0.2
    mask[..., 0] = True
    a, b = torch.randn(1024, 1024), torch.randn(1024, 1024)
    x = torch.randn(5_000_000)
    half = batch // 2
    pool = ThreadPoolExecutor(1)

    def attention() -> torch.Tensor:
        return F.scaled_dot_product_attention(q, k, v, attn_mask=mask)

    def split() -> torch.Tensor:
        second = pool.submit(F.scaled_dot_product_attention, q[half:], k[half:], v[half:], attn_mask=mask[half:])
        first = F.scaled_dot_product_attention(q[:half], k[:half], v[:half], attn_mask=mask[:half])
        return torch.cat([first, second.result()])

    works: dict[str, Callable[[], object]] = {
        f"attention {tuple(args.shape)}, key mask": attention,
        "attention, two halves side by side": split,
        "1024 x 1024 float32 product": lambda: a @ b,
        "exp of 5M floats": lambda: torch.exp(x),
    }
    print(f"machine: {platform.machine()}, {os.cpu_count()} CPUs, torch {torch.__version__}, "
          f"load average {' '.join(f'{v:.1f}' for v in os.getloadavg())}")
    torch.set_num_threads(2)
    difference = (split() - attention()).abs().max().item()
    print(f"split against whole batch: max |difference| {difference:.1e}")
    times: dict[str, dict[int, list[float]]] = {name: {1: [], 2: []} for name in works}
    for _ in range(args.rounds):
        for name, work in works.items():
            for threads in (1, 2):
                torch.set_num_threads(threads)
                times[name][threads].append(mean_ms(work, args.repeats))
    print("| work | 1 thread (ms) | 2 threads (ms) | speed-up |")
    print("|---|---|---|---|")
    for name, by_threads in times.items():
        one, two = (sum(by_threads[t]) / len(by_threads[t]) for t in (1, 2))
        print(f"| {name} | {one:.2f} | {two:.2f} | {one / two:.2f}x |")
    print(f"load average at the end {' '.join(f'{v:.1f}' for v in os.getloadavg())}")


if __name__ == "__main__":
    main()
