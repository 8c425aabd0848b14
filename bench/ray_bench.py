"""Local vs `--engine ray` on this machine: `python bench/ray_bench.py [--sizes 1000 5000] [--ray-cpus 2]`.

For each size N: N synthetic scenarios (`fmae synth --num N`), then each step run twice as a
subprocess, `--engine local` and `--engine ray` (a local Ray of --ray-cpus CPUs started by the command):
`fmae ingest av2`, `fmae features build`, `fmae predict --model cv` and `fmae predict` with a tiny
model (random weights). Prints, per step and engine, the wall seconds and the milliseconds per
scenario; the difference at equal N is the engine's overhead on this machine (Ray's start, the rows
sent to the workers and back), the per-scenario cost across N whether it stays flat. Each Ray run
starts its own Ray, so its time includes that start (measured alone as `ray start`).
docs/cluster.md "Cost on one machine" has the numbers of a run and the projection made from them.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def fmae(*args: str) -> float:
    """Seconds `fmae ARGS` took; exits when it fails."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
    start = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "fmae_eval", *args], env=env, capture_output=True, text=True)
    seconds = time.perf_counter() - start
    if done.returncode not in (0, 1):
        sys.exit(f"fmae {' '.join(args)} failed ({done.returncode}): {done.stderr[-2000:]}")
    return seconds


def ray_start_s(cpus: int) -> float:
    """Seconds a local Ray of `cpus` CPUs takes to start and stop in a fresh process (what every Ray run pays)."""
    code = ("import time; t = time.perf_counter(); import ray; "
            f"ray.init(num_cpus={cpus}, include_dashboard=False, log_to_driver=False); "
            "ray.get(ray.remote(lambda: 1).remote()); ray.shutdown(); print(time.perf_counter() - t)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return float(done.stdout.strip().splitlines()[-1])


def tiny_checkpoint(path: Path) -> Path:
    """A tiny forecasting model (random weights) saved where `fmae predict --checkpoint` reads it."""
    import torch

    from fmae_eval.features import FEATURE_VERSION
    from fmae_eval.models import ForecastModel, save_checkpoint
    from fmae_eval.models.sizes import forecast_config

    torch.manual_seed(0)
    config = forecast_config("tiny")
    return save_checkpoint(path, ForecastModel(config), "forecast", config, FEATURE_VERSION)


def bench(size: int, cpus: int, work: Path) -> list[tuple[str, str, float]]:
    """(step, engine, seconds) of each step at `size` scenarios."""
    data = work / f"synth{size}"
    fmae("synth", "--out", str(data), "--num", str(size), "--seed", "1")
    checkpoint = tiny_checkpoint(work / "tiny.ckpt")
    ray = ["--engine", "ray", "--ray-cpus", str(cpus)]
    rows = []
    for engine, extra in (("local", ["--engine", "local"]), ("ray", ray)):
        db = work / f"{engine}{size}.duckdb"
        rows.append(("ingest av2", engine, fmae("ingest", "av2", str(data), "--db", str(db), *extra)))
        rows.append(("features build", engine, fmae("features", "build", "--db", str(db), *extra)))
        rows.append(("predict cv", engine, fmae("predict", "--db", str(db), "--run", "cv", "--model", "cv", *extra)))
        rows.append(("predict tiny model", engine,
                     fmae("predict", "--db", str(db), "--run", "tiny", "--checkpoint", str(checkpoint), *extra)))
    return rows


def main() -> None:
    """Runs the bench and prints its table (markdown) on stdout."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[1000, 5000])
    parser.add_argument("--ray-cpus", type=int, default=2)
    args = parser.parse_args()
    print(f"cores {os.cpu_count()}, load average {os.getloadavg()[0]:.1f} at the start", file=sys.stderr)
    print(f"ray start (local, {args.ray_cpus} CPUs, one trivial task, shutdown): {ray_start_s(args.ray_cpus):.1f} s")
    print("| scenarios | step | engine | wall s | ms / scenario |")
    print("| ---: | --- | --- | ---: | ---: |")
    with tempfile.TemporaryDirectory(prefix="fmae-ray-bench-") as folder:
        for size in args.sizes:
            for step, engine, seconds in bench(size, args.ray_cpus, Path(folder)):
                print(f"| {size} | {step} | {engine} | {seconds:.1f} | {1000 * seconds / size:.1f} |", flush=True)
    print(f"load average {os.getloadavg()[0]:.1f} at the end", file=sys.stderr)


if __name__ == "__main__":
    main()
