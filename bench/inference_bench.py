"""Forecasting-model inference throughput: `python bench/inference_bench.py [--batch-sizes 32 64]`.

Full-size ForecastModel (paper defaults), eval mode, torch.inference_mode, on the CPU threads
torch is given (`--threads`, default 2). Two inputs: the real AV2 scenario repeated (as the
paper's number, ~57 scenarios/s here with its code at batch 32 on 2 threads, was measured) and
synthetic scenarios of varied sizes. Features are extracted once beforehand; only the model
forward is timed. Prints scenarios/s and the machine.

Three paths, timed interleaved batch by batch so that a noisy machine hits them alike:
``reference`` (``model(batch)``: the models' training-time computation, in eval mode),
``fast`` (``fast_forecaster(model)(batch)``: the exact inference rewrite, all outputs) and
``focal`` (``fast_forecaster(model).forecast_focal(batch)``: y_hat and pi only, what
``fmae predict`` runs).
For each, ``mean`` is scenarios over total time and ``best`` the fastest batch. Before timing,
the largest difference of the fast outputs from the reference is printed; ``--flops`` adds the
multiply-adds counted per scenario in the agent and lane embeddings, ``--profile`` the top ops
of the focal path.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "bench"))

from fmae_eval.allocator import tune_for_batch_work  # noqa: E402
from fmae_eval.database.db import connect  # noqa: E402
from fmae_eval.features import extract_features  # noqa: E402
from fmae_eval.ingest.loop import IngestConfig  # noqa: E402
from fmae_eval.models.batch import collate  # noqa: E402
from fmae_eval.models.checkpoint import build_model  # noqa: E402
from fmae_eval.models.fast.agent_inference import agent_embedding_fast  # noqa: E402
from fmae_eval.models.fast.fast_forecast import fast_forecaster  # noqa: E402
from fmae_eval.models.fast.lane_inference import lane_embedding_fast  # noqa: E402
from fmae_eval.models.nets import scene  # noqa: E402
from fmae_eval.sources.av2.discover import discover_av2  # noqa: E402
from fmae_eval.sources.av2.ingest import ingest_av2  # noqa: E402

PATHS = ("reference", "fast", "focal")


def samples_from(data: Path, tmp: Path) -> list[dict]:
    tmp.mkdir(parents=True, exist_ok=True)
    con = connect(tmp / "bench.duckdb")
    ingest_av2(con, discover_av2([data]), IngestConfig(workers=1))
    ids = [r[0] for r in con.execute("select scenario_id from scenarios order by 1").fetchall()]
    samples = extract_features(con, ids)
    con.close()
    return samples


def run_path(model: torch.nn.Module, path: str, batch: dict) -> dict:
    if path == "focal":
        return fast_forecaster(model).forecast_focal(batch)
    if path == "fast":
        return fast_forecaster(model)(batch)
    return model(batch)


def max_difference(model: torch.nn.Module, batch: dict) -> dict[str, float]:
    """Largest |fast - reference| per output (real agents only for y_hat_others)."""
    reference, fast, focal = (run_path(model, p, batch) for p in PATHS)
    real = ~batch["x_key_padding_mask"][:, 1:]
    return {
        "y_hat": float((fast["y_hat"] - reference["y_hat"]).abs().max()),
        "pi": float((fast["pi"] - reference["pi"]).abs().max()),
        "y_hat_others": float((fast["y_hat_others"] - reference["y_hat_others"])[real].abs().max()),
        "focal y_hat": float((focal["y_hat"] - reference["y_hat"]).abs().max()),
    }


def throughput(model: torch.nn.Module, samples: list[dict], batch_size: int, repeats: int,
               paths: list[str]) -> dict[str, tuple[float, float]]:
    """path -> (mean scenarios/s, best-batch scenarios/s), the paths interleaved batch by batch."""
    batches = [collate(samples[i : i + batch_size]) for i in range(0, len(samples), batch_size)]
    batches = [b for b in batches if len(b["scenario_id"]) == batch_size] or batches
    total = {p: 0.0 for p in paths}
    best = {p: float("inf") for p in paths}
    count = 0
    for path in paths:
        run_path(model, path, batches[0])  # warm-up
    for _ in range(repeats):
        for batch in batches:
            size = len(batch["scenario_id"])
            count += size
            for path in paths:
                start = time.perf_counter()
                run_path(model, path, batch)
                elapsed = time.perf_counter() - start
                total[path] += elapsed
                best[path] = min(best[path], elapsed / size)
    return {p: (count / total[p], 1.0 / best[p]) for p in paths}


def embedding_flops(model: torch.nn.Module, batch: dict) -> dict[str, float]:
    """Multiply-adds per scenario counted in the agent and lane embeddings of the real agents and
    lanes, per path (GMAC)."""
    from torch.utils.flop_counter import FlopCounterMode

    inputs = {
        "hist_embed": (model.hist_embed, agent_embedding_fast, scene.history_features(batch)[scene.agent_valid(batch)]),
        "lane_embed": (model.lane_embed, lane_embedding_fast, scene.lane_features(batch)[scene.lane_valid(batch)]),
    }
    out = {}
    scenarios = len(batch["scenario_id"])
    for path in ("reference", "fast"):
        for part, (module, fast, x) in inputs.items():
            counter = FlopCounterMode(display=False)
            with counter:
                module(x) if path == "reference" else fast(module, x)
            out[f"{path} {part}"] = counter.get_total_flops() / 2 / scenarios / 1e9
    return out


def profile_focal(model: torch.nn.Module, batch: dict) -> None:
    from torch.profiler import ProfilerActivity, profile

    run_path(model, "focal", batch)
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        run_path(model, "focal", batch)
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=15))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[32, 64])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--default-allocator", action="store_true", help="leave glibc malloc's settings as they are")
    parser.add_argument("--synthetic", type=int, default=128, help="number of synthetic scenarios")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--paths", nargs="+", choices=PATHS, default=list(PATHS))
    parser.add_argument("--flops", action="store_true", help="count embedding multiply-adds per scenario")
    parser.add_argument("--profile", action="store_true", help="print the focal path's top ops")
    parser.add_argument("--shared", type=Path, default=Path(os.environ.get("FMAE_SHARED_DATA", REPO.parent / "shared" / "data")))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if not args.default_allocator:
        tune_for_batch_work()  # what `fmae predict` runs with (fmae_eval/allocator.py)
    print(f"machine: {platform.machine()}, {os.cpu_count()} CPUs, torch {torch.__version__}, {args.threads} threads")
    model = build_model("forecast").eval()
    with tempfile.TemporaryDirectory(prefix="fmae-infer-bench-") as tmp:
        tmp = Path(tmp)
        inputs = {}
        if (args.shared / "av2").is_dir():
            from ingest_bench import copies_of_real

            copies_of_real(args.shared, tmp / "real", 64)
            inputs["real scenario x64"] = samples_from(tmp / "real", tmp / "r")
        from fmae_eval.synth import write_synthetic_dataset

        write_synthetic_dataset(tmp / "synth", args.synthetic, seed=5)
        inputs[f"synthetic x{args.synthetic}"] = samples_from(tmp / "synth", tmp / "s")
    with torch.inference_mode():
        for name, samples in inputs.items():
            agents = sum(s["x"].shape[0] for s in samples) / len(samples)
            lanes = sum(s["lane_positions"].shape[0] for s in samples) / len(samples)
            first = collate(samples[: args.batch_sizes[0]])
            diff = max_difference(model, first)
            print(f"{name}: max |fast - reference| " + ", ".join(f"{k} {v:.2e}" for k, v in diff.items()))
            if args.flops:
                print(f"{name}: GMAC/scenario " + ", ".join(f"{k} {v:.3f}" for k, v in embedding_flops(model, first).items()))
            if args.profile:
                profile_focal(model, first)
            for batch_size in args.batch_sizes:
                rates = throughput(model, samples, batch_size, args.repeats, args.paths)
                for path, (mean, best) in rates.items():
                    print(f"{name:22s} (mean {agents:.0f} agents, {lanes:.0f} lanes) batch {batch_size:3d} "
                          f"{path:9s}: {mean:7.1f} scenarios/s (best batch {best:7.1f})")


if __name__ == "__main__":
    main()
