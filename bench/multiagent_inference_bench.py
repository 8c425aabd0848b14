"""Multi-agent inference throughput: `python bench/multiagent_inference_bench.py [--batch-sizes 32]`.

The paper-size MultiAgentModel (the paper code's multi-agent baseline at its defaults), eval mode,
torch.inference_mode, on the CPU threads torch is given (`--threads`, default 2). Inputs: the
real AV2 scenario repeated (when FMAE_SHARED_DATA has it) and synthetic scenarios, featurised
for the multi-agent task once beforehand (scene around the AV, every scored track kept); only
the model is timed. Two paths, interleaved batch by batch so a noisy machine hits them alike:
``reference`` (``model(batch)``, every agent's joint modes) and ``fast``
(``fast_multiagent(model).forecast(batch, scored)``: what ``fmae predict --task multi-agent``
runs, the scored agents' joint modes only). Prints the largest fast - reference difference,
then scenarios/s per path (mean = scenarios over total time; best = fastest batch) and the machine.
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
from fmae_eval.models.fast.fast_multiagent import fast_multiagent  # noqa: E402
from fmae_eval.models.nets.multiagent import scored_agents  # noqa: E402
from fmae_eval.sources.av2.discover import discover_av2  # noqa: E402
from fmae_eval.sources.av2.ingest import ingest_av2  # noqa: E402
from fmae_eval.tasks import MULTI_AGENT  # noqa: E402

PATHS = ("reference", "fast")


def samples_from(data: Path, tmp: Path) -> list[dict]:
    tmp.mkdir(parents=True, exist_ok=True)
    con = connect(tmp / "bench.duckdb")
    ingest_av2(con, discover_av2([data]), IngestConfig(workers=1))
    ids = [r[0] for r in con.execute("select scenario_id from scenarios order by 1").fetchall()]
    samples = extract_features(con, ids, task=MULTI_AGENT)
    con.close()
    return samples


def run_path(model: torch.nn.Module, path: str, batch: dict) -> dict:
    if path == "fast":
        return fast_multiagent(model).forecast(batch, scored_agents(batch))
    return model(batch)


def max_difference(model: torch.nn.Module, batch: dict) -> dict[str, float]:
    reference, fast = (run_path(model, p, batch) for p in PATHS)
    scored = scored_agents(batch)[:, None, :, None, None]
    return {"y_hat (scored)": float(((fast["y_hat"] - reference["y_hat"]) * scored).abs().max()),
            "pi": float((fast["pi"] - reference["pi"]).abs().max())}


def throughput(model: torch.nn.Module, samples: list[dict], batch_size: int, repeats: int) -> dict[str, tuple[float, float]]:
    """path -> (mean scenarios/s, best-batch scenarios/s), the paths interleaved batch by batch."""
    batches = [collate(samples[i : i + batch_size]) for i in range(0, len(samples), batch_size)]
    batches = [b for b in batches if len(b["scenario_id"]) == batch_size] or batches
    total = {p: 0.0 for p in PATHS}
    best = {p: float("inf") for p in PATHS}
    count = 0
    for path in PATHS:
        run_path(model, path, batches[0])  # warm-up
    for _ in range(repeats):
        for batch in batches:
            size = len(batch["scenario_id"])
            count += size
            for path in PATHS:
                start = time.perf_counter()
                run_path(model, path, batch)
                elapsed = time.perf_counter() - start
                total[path] += elapsed
                best[path] = min(best[path], elapsed / size)
    return {p: (count / total[p], 1.0 / best[p]) for p in PATHS}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[32])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--synthetic", type=int, default=128, help="number of synthetic scenarios")
    parser.add_argument("--real-copies", type=int, default=64, help="copies of the real AV2 scenario (0: none)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--shared", type=Path, default=Path(os.environ.get("FMAE_SHARED_DATA", REPO.parent / "shared" / "data")))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    tune_for_batch_work()  # what `fmae predict` runs with (fmae_eval/allocator.py)
    load = os.getloadavg()
    print(f"machine: {platform.machine()}, {os.cpu_count()} CPUs, torch {torch.__version__}, {args.threads} threads, "
          f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    torch.manual_seed(0)
    model = build_model("multiagent").eval()
    print(f"model: MultiAgentModel, paper size, {sum(p.numel() for p in model.parameters()):,} parameters")
    with tempfile.TemporaryDirectory(prefix="fmae-ma-infer-bench-") as tmp:
        tmp = Path(tmp)
        inputs = {}
        if args.real_copies and (args.shared / "av2").is_dir():
            from ingest_bench import copies_of_real

            copies_of_real(args.shared, tmp / "real", args.real_copies)
            inputs[f"real scenario x{args.real_copies}"] = samples_from(tmp / "real", tmp / "r")
        from fmae_eval.synth import write_synthetic_dataset

        write_synthetic_dataset(tmp / "synth", args.synthetic, seed=5)
        inputs[f"synthetic x{args.synthetic}"] = samples_from(tmp / "synth", tmp / "s")
    with torch.inference_mode():
        for name, samples in inputs.items():
            agents = sum(s["x"].shape[0] for s in samples) / len(samples)
            lanes = sum(s["lane_positions"].shape[0] for s in samples) / len(samples)
            scored = sum(int((s["x_attr"][:, 1] >= 2).sum()) for s in samples) / len(samples)
            diff = max_difference(model, collate(samples[: args.batch_sizes[0]]))
            print(f"{name}: max |fast - reference| " + ", ".join(f"{k} {v:.2e}" for k, v in diff.items()))
            for batch_size in args.batch_sizes:
                for path, (mean, best) in throughput(model, samples, batch_size, args.repeats).items():
                    print(f"{name:22s} (mean {agents:.0f} agents, {scored:.1f} scored, {lanes:.0f} lanes) batch "
                          f"{batch_size:3d} {path:9s}: {mean:7.1f} scenarios/s (best batch {best:7.1f})")
    load = os.getloadavg()
    print(f"load average after: {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")


if __name__ == "__main__":
    main()
