"""Training-step speed and memory: `python bench/train_bench.py [--batch-sizes 32 64] [--models forecast pretrain]`.

Full-size models (the paper's sizes, drop path 0.2), train mode, one step = forward + backward +
AdamW step (the trainers' optimiser and parameter groups), on the CPU threads torch is given
(`--threads`, default 2). Batches mix scenario sizes as real batches do: the real AV2 scenario
(when FMAE_SHARED_DATA has it) and synthetic scenarios of varied sizes, features extracted once
beforehand.

Two paths of the same model (same initial weights, each with its own optimiser):
``reference`` (the models' modules: the paper code's computation) and ``fast``
(``fmae_eval.models.fast.training_forward(model)``, ``fmae_eval/models/fast/train_fast.py``, what the
trainers run). They are
timed interleaved, step by step, so a noisy machine hits them alike; ``mean`` is the mean step time,
``best`` the fastest step and ``CPU`` the process's mean CPU time per step (all threads; with one
thread the figure a loaded machine moves least). Before timing, one step of each from the same state and RNG is
compared: losses (relative difference), gradients (per tensor, |fast - ref| / |ref|; the few whose
gradient is zero in exact arithmetic, ``train_fast.zero_gradient_parameters``, such as the biases of
convolutions followed by a train-mode BatchNorm, must be below 1e-5 of the largest gradient norm in
both paths) and BatchNorm running
statistics.

``--before REV`` times a third path, ``before``: the fast path of revision REV (its
``fmae_eval/models/fast`` package, read with ``git show`` into a temporary package; everything else
is this tree's), interleaved with the other two, so a change to the fast path is measured against
its predecessor in one process at the same load; with ``--before-default-allocator`` its steps
run with glibc's default mmap of large blocks (how REV's trainers ran before
``allocator.tune_for_training``), the others with the training setting. ``--paths`` picks the timed paths (the equality
check of fast against reference runs either way).

Peak memory per step is measured afterwards, one step per path in a fresh process, as the largest
rise of its resident memory over the step after a warm-up step (sampled every millisecond, with
glibc's malloc told to map and unmap large blocks directly so that freed memory leaves the
resident set): activations, gradients and temporaries, not the weights or optimiser state. The
timed steps run with the allocator settings `fmae train` uses (``allocator.tune_for_training``:
blocks reused from step to step).
"""

from __future__ import annotations

import argparse
import copy
import ctypes
import ctypes.util
import importlib
import os
import platform
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "bench"))
sys.path.insert(0, str(REPO))

from fmae_eval.allocator import tune_for_training  # noqa: E402
from fmae_eval.models import PretrainModel, collate  # noqa: E402
from fmae_eval.models.checkpoint import build_model  # noqa: E402
from fmae_eval.models.fast import training_forward  # noqa: E402
from fmae_eval.models.fast.train_fast import zero_gradient_parameters  # noqa: E402
from trainers.config import Recipe  # noqa: E402
from trainers.losses import forecast_loss  # noqa: E402
from trainers.optim import build_optimizer  # noqa: E402

PATHS = ("reference", "fast")
FORWARDS = {"fast": training_forward}  # path -> what a step calls for a model; "before" added by --before
LOSS_RTOL = 1e-5
GRAD_RTOL = 1e-3
ZERO_GRAD = 1e-5  # of the largest gradient norm: below it a gradient that is zero is zero up to rounding
PAGE = os.sysconf("SC_PAGE_SIZE")
BEFORE: list[str] = []  # the --before revision, for the memory probes


def load_samples(shared: Path, synthetic: int) -> tuple[list[dict], list[dict]]:
    from inference_bench import samples_from

    from fmae_eval.synth import write_synthetic_dataset

    with tempfile.TemporaryDirectory(prefix="fmae-train-bench-") as tmp:
        tmp = Path(tmp)
        real = []
        if (shared / "av2").is_dir():
            from ingest_bench import copies_of_real

            copies_of_real(shared, tmp / "real", 1)
            real = samples_from(tmp / "real", tmp / "r")
        write_synthetic_dataset(tmp / "synth", synthetic, seed=5)
        return real, samples_from(tmp / "synth", tmp / "s")


def batches_of(real: list[dict], synth: list[dict], batch_size: int, count: int) -> list[dict]:
    """``count`` batches, each the real scenario (if any) and synthetic ones, rotating through them."""
    out, start = [], 0
    for _ in range(count):
        picked = list(real[:1])
        while len(picked) < batch_size:
            picked.append(synth[start % len(synth)])
            start += 1
        out.append(collate(picked))
    return out


def before_revision(rev: str) -> None:
    """Adds the path ``before``: the fast training path of git revision ``rev`` (its
    ``fmae_eval/models/fast`` package as a temporary package ``fmae_before_fast``; the models and the
    rest are this tree's)."""
    package = "fmae_before_fast"
    root = Path(tempfile.mkdtemp(prefix="fmae-train-bench-before-"))
    (root / package).mkdir()
    names = subprocess.run(["git", "-C", str(REPO), "ls-tree", "--name-only", rev, "fmae_eval/models/fast/"],
                           capture_output=True, text=True, check=True).stdout.split()
    for name in names:
        if name.endswith(".py"):
            text = subprocess.run(["git", "-C", str(REPO), "show", f"{rev}:{name}"],
                                  capture_output=True, text=True, check=True).stdout
            (root / package / Path(name).name).write_text(text.replace("fmae_eval.models.fast", package))
    sys.path.insert(0, str(root))
    FORWARDS["before"] = importlib.import_module(f"{package}.train_fast").training_forward


def glibc_mmap(on: bool) -> None:
    """glibc's mmap for large blocks on (its defaults once warm: blocks of 32 MiB or more mapped and
    unmapped each time, as before ``tune_for_training``) or off (``tune_for_training``'s setting)."""
    if not sys.platform.startswith("linux"):
        return
    if not on:
        tune_for_training()
        return
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    libc.mallopt(-4, 65536)  # M_MMAP_MAX: glibc's default
    libc.mallopt(-3, 32 * 2**20)  # M_MMAP_THRESHOLD: where glibc's dynamic threshold ends up
    libc.mallopt(-1, 64 * 2**20)  # M_TRIM_THRESHOLD: twice that, as glibc keeps it


def loss_of(model: torch.nn.Module, batch: dict, path: str) -> dict[str, torch.Tensor]:
    forward = FORWARDS[path](model) if path in FORWARDS else model
    if isinstance(model, PretrainModel):
        return forward(batch, generator=torch.Generator().manual_seed(len(batch["scenario_id"])))
    return forecast_loss(forward(batch), batch)


def step(model: torch.nn.Module, optimizer: torch.optim.Optimizer, batch: dict, path: str) -> dict[str, torch.Tensor]:
    losses = loss_of(model, batch, path)
    optimizer.zero_grad(set_to_none=True)
    losses["loss"].backward()
    optimizer.step()
    return losses


def equality(models: dict[str, torch.nn.Module], batch: dict) -> str:
    """One forward + backward of each path from the same state and RNG; the largest differences."""
    results = {}
    for path, model in models.items():
        probe = copy.deepcopy(model)
        torch.manual_seed(123)
        losses = loss_of(probe, batch, path)
        losses["loss"].backward()
        results[path] = (
            {k: float(v) for k, v in losses.items() if k.endswith("loss")},
            {n: p.grad for n, p in probe.named_parameters() if p.grad is not None},
            {n: b.float() for n, b in probe.named_buffers() if "running" in n},
        )
    (ref_l, ref_g, ref_s), (fast_l, fast_g, fast_s) = results["reference"], results["fast"]
    loss_err = max(abs(fast_l[k] - ref_l[k]) / max(abs(ref_l[k]), 1e-12) for k in ref_l)
    zero = ZERO_GRAD * max(float(g.norm()) for g in ref_g.values())
    same_names = ref_g.keys() == fast_g.keys()
    zeros = zero_gradient_parameters(models["reference"])
    zeros_ok = all(float(fast_g[n].norm()) < zero and float(ref_g[n].norm()) < zero for n in zeros)
    grad_err, worst = max((float((fast_g[n] - ref_g[n]).norm()) / float(ref_g[n].norm()), n)
                          for n in ref_g if n not in zeros)
    stat_err = max(float((fast_s[n] - ref_s[n]).abs().max()) for n in ref_s) if ref_s else 0.0
    ok = same_names and zeros_ok and loss_err <= LOSS_RTOL and grad_err <= GRAD_RTOL and stat_err <= 1e-4
    return (f"losses {loss_err:.1e} rel, gradients {grad_err:.1e} rel (worst {worst}; {len(zeros)} zero "
            f"up to rounding in both: {'yes' if zeros_ok else 'NO'}), running stats "
            f"{stat_err:.1e} abs: {'OK' if ok else 'FAILED'}")


class PeakRss:
    """Largest resident set size seen while the context is open, sampled every millisecond."""

    def __enter__(self) -> "PeakRss":
        self.start = self.peak = self._rss()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._sample, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, self._rss())

    def _sample(self) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, self._rss())
            time.sleep(0.001)

    @staticmethod
    def _rss() -> int:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * PAGE

    @property
    def rise_mib(self) -> float:
        return (self.peak - self.start) / 2**20


def map_large_blocks_directly() -> None:
    if not sys.platform.startswith("linux"):
        return
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    libc.mallopt(-3, 128 * 1024)  # M_MMAP_THRESHOLD: fixed, so freed large blocks are unmapped
    libc.mallopt(-1, 128 * 1024)  # M_TRIM_THRESHOLD


def peak_memory(kind: str, batch: dict, path: str) -> float:
    """MiB: the largest rise of resident memory over one step (after a warm-up step), measured in a
    fresh process whose malloc maps and unmaps large blocks directly."""
    with tempfile.TemporaryDirectory(prefix="fmae-train-bench-mem-") as tmp:
        probe = Path(tmp) / "probe.pt"
        torch.save({"kind": kind, "batch": batch, "path": path}, probe)
        before = ["--before", BEFORE[0]] if BEFORE else []
        out = subprocess.run([sys.executable, __file__, "--memory-probe", str(probe),
                              "--threads", str(torch.get_num_threads()), *before],
                             capture_output=True, text=True, check=True)
        return float(out.stdout.strip().splitlines()[-1])


def memory_probe(probe: Path) -> None:
    map_large_blocks_directly()
    saved = torch.load(probe, weights_only=False)
    torch.manual_seed(0)
    model, batch = build_model(saved["kind"]).train(), saved["batch"]
    path = saved["path"]
    optimizer = build_optimizer(model, Recipe())
    step(model, optimizer, batch, path)
    with PeakRss() as peak:
        step(model, optimizer, batch, path)
    print(peak.rise_mib)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[32, 64])
    parser.add_argument("--models", nargs="+", choices=("forecast", "pretrain"), default=["forecast", "pretrain"])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--synthetic", type=int, default=128, help="number of synthetic scenarios")
    parser.add_argument("--steps", type=int, default=4, help="timed steps per path, batch size and model")
    parser.add_argument("--before", metavar="REV", help="also time the fast path of git revision REV ('before')")
    parser.add_argument("--paths", nargs="+", choices=("reference", "before", "fast"),
                        help="the paths timed (default: reference, fast, and before with --before)")
    parser.add_argument("--no-memory", action="store_true", help="skip the peak-memory probes")
    parser.add_argument("--before-default-allocator", action="store_true",
                        help="time 'before' with glibc's default mmap of large blocks (as REV's trainers ran)")
    parser.add_argument("--memory-probe", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--shared", type=Path,
                        default=Path(os.environ.get("FMAE_SHARED_DATA", REPO.parent / "shared" / "data")))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.before:
        before_revision(args.before)
        BEFORE.append(args.before)
    paths = args.paths or [*PATHS, *(["before"] if args.before else [])]
    if "before" in paths and not args.before:
        parser.error("the path 'before' needs --before REV")
    if args.memory_probe:
        memory_probe(args.memory_probe)
        return
    tune_for_training()  # what `fmae train` runs with (fmae_eval/allocator.py)
    load = os.getloadavg()
    print(f"machine: {platform.machine()}, {os.cpu_count()} CPUs, torch {torch.__version__}, {args.threads} "
          f"threads, load average {load[0]:.1f} {load[1]:.1f} {load[2]:.1f}")
    real, synth = load_samples(args.shared, args.synthetic)
    print(f"inputs: {'the real scenario + ' if real else ''}synthetic scenarios ({len(synth)}), mixed in each batch")
    timings = []
    for kind in args.models:
        for batch_size in args.batch_sizes:
            batches = batches_of(real, synth, batch_size, args.steps + 1)
            agents = float(batches[0]["num_actors"].float().mean())
            lanes = float(batches[0]["num_lanes"].float().mean())
            padded = (tuple(batches[0]["x_key_padding_mask"].shape), tuple(batches[0]["lane_key_padding_mask"].shape))
            torch.manual_seed(0)
            base = build_model(kind).train()
            models = {path: copy.deepcopy(base) for path in dict.fromkeys([*PATHS, *paths])}
            print(f"{kind} batch {batch_size} (mean {agents:.0f} agents, {lanes:.0f} lanes; padded to {padded}): "
                  f"{equality({p: models[p] for p in PATHS}, batches[0])}")
            models = {p: models[p] for p in paths}
            optimizers = {p: build_optimizer(m, Recipe()) for p, m in models.items()}
            for path in paths:
                glibc_mmap(path == "before" and args.before_default_allocator)
                step(models[path], optimizers[path], batches[0], path)  # warm-up
            times: dict[str, list[float]] = {p: [] for p in paths}
            cpu: dict[str, list[float]] = {p: [] for p in paths}
            for batch in batches[1:]:
                for path in paths:
                    glibc_mmap(path == "before" and args.before_default_allocator)
                    start, start_cpu = time.perf_counter(), time.process_time()
                    step(models[path], optimizers[path], batch, path)
                    times[path].append(time.perf_counter() - start)
                    cpu[path].append(time.process_time() - start_cpu)
            timings.append((kind, batch_size, batches[0], times, cpu))
    for kind, batch_size, batch, times, cpu in timings:
        memory = {path: None if args.no_memory else peak_memory(kind, batch, path) for path in times}
        mean = {p: 1000 * sum(t) / len(t) for p, t in times.items()}
        best = {p: 1000 * min(t) for p, t in times.items()}
        for path in times:
            peak = "" if memory[path] is None else f", peak memory +{memory[path]:6.0f} MiB"
            print(f"{kind:8s} batch {batch_size:3d} {path:9s}: {mean[path]:7.0f} ms/step (best {best[path]:6.0f}; "
                  f"CPU {1000 * sum(cpu[path]) / len(cpu[path]):6.0f} ms){peak}")
        for slower in ("reference", "before"):
            if slower in times and "fast" in times:
                print(f"{kind:8s} batch {batch_size:3d} fast vs {slower}: {mean[slower] / mean['fast']:.2f}x mean, "
                      f"{best[slower] / best['fast']:.2f}x best")
    load = os.getloadavg()
    print(f"load average at the end {load[0]:.1f} {load[1]:.1f} {load[2]:.1f}")


if __name__ == "__main__":
    main()
