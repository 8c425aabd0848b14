"""Work on CPU threads side by side: S parts at a time, each on a thread of its own with a share of torch's threads.

One batch's forward scales poorly over the threads of its parallel regions (many short operations, each
region waiting for its slowest thread); separate parts need no waiting between them. `fmae predict` runs a
chunk's batches this way and the fast forecaster the parts of one batch (docs/performance.md, "`fmae
predict`'s own time" and "One batch on several threads").
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

import torch

T = TypeVar("T")
R = TypeVar("R")


def map_side_by_side(work: Callable[[T], R], parts: list[T]) -> list[R]:
    """`work` over `parts`, results in order: with T torch threads and more than one part, S = min(T,
    len(parts)) at a time, each on a thread of its own with T // S torch threads and the caller's grad and
    inference modes (both are per thread); otherwise one after the other here. Torch's thread count is
    given back, and every part has finished when this returns or raises."""
    threads = torch.get_num_threads()
    streams = min(threads, len(parts))
    if streams < 2:
        return [work(part) for part in parts]
    share = max(1, threads // streams)
    grad, inference = torch.is_grad_enabled(), torch.is_inference_mode_enabled()

    def run(part: T) -> R:
        torch.set_num_threads(share)
        modes = torch.inference_mode() if inference else contextlib.nullcontext()
        with modes, torch.set_grad_enabled(grad):
            return work(part)

    torch.set_num_threads(share)
    try:
        with ThreadPoolExecutor(max_workers=streams, thread_name_prefix="fmae-part") as pool:
            return list(pool.map(run, parts))
    finally:
        torch.set_num_threads(threads)
