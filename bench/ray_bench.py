"""Local vs `--engine ray` on this machine: `python bench/ray_bench.py [--sizes 1000 5000] [--ray-cpus 2]`.

For each size N: N synthetic scenarios (`fmae synth --num N`), then each step run twice as a
subprocess, `--engine local` and `--engine ray` (a local Ray of --ray-cpus CPUs started by the command):
`fmae ingest av2`, `fmae features build`, `fmae predict --model cv` and `fmae predict` with a tiny
model (random weights). Prints, per step and engine, the wall seconds, the milliseconds per scenario, the
driver process's own CPU time per scenario (with Ray: the one writer and what else stays on the driver,
the part that does not spread over a cluster) and the machine's load average over the run (the machine may be shared: read each figure beside its load).
With two sizes or more, a second table splits each step's time into a fixed part and a per-scenario part
(a least-squares line through its points, seconds = fixed + N x per-scenario): the fixed part is what a
run pays whatever its size (the interpreter and its imports; for Ray, starting a local Ray and its
worker processes), the per-scenario part what scales. A Ray start alone is measured first.
docs/cluster.md "Cost on one machine" has the numbers of a run and the projection made from them.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
STEPS = ("ingest av2", "features build", "predict cv", "predict tiny model")
ENGINES = ("local", "ray")


# `fmae ARGS` in a process that, as it exits, prints its own CPU seconds (user + system, all its threads,
# none of its children: the driver's share, which with Ray is what does not spread over the cluster) and
# its waited-for children's (the local engine's reader processes; a local Ray's workers are not counted)
DRIVER = ("import atexit, resource, sys\n"
          "def cpu():\n"
          "    own = resource.getrusage(resource.RUSAGE_SELF)\n"
          "    kids = resource.getrusage(resource.RUSAGE_CHILDREN)\n"
          "    sys.stderr.write(f'\\ndriver-cpu-s {own.ru_utime + own.ru_stime} {kids.ru_utime + kids.ru_stime}\\n')\n"
          "atexit.register(cpu)\n"
          "sys.argv = ['fmae', *sys.argv[1:]]\n"
          "from fmae_eval.__main__ import main\n"
          "import os\n"
          "if os.environ.get('FMAE_BENCH_PROFILE'):\n"
          "    import cProfile, time\n"
          "    profile = cProfile.Profile(time.process_time)  # the driver's CPU, as the CPU columns count it\n"
          "    try:\n"
          "        profile.runcall(main)\n"
          "    finally:\n"
          "        profile.dump_stats(os.environ['FMAE_BENCH_PROFILE'])\n"
          "else:\n"
          "    main()\n")


@dataclass(frozen=True)
class Timed:
    """One step's run: its wall seconds, the driver process's own CPU seconds, its children's (the local
    engine's readers) and the 1-minute load average at its start and at its end."""

    seconds: float
    driver_cpu_s: float
    children_cpu_s: float
    load_start: float
    load_end: float

    @property
    def load(self) -> str:
        """The load over the run, as `start-end`."""
        return f"{self.load_start:.1f}-{self.load_end:.1f}"


def fmae(*args: str, profile: Path | None = None) -> Timed:
    """`fmae ARGS` timed; exits when it fails. `profile`: the driver run under cProfile, its stats written there."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
    if profile is not None:
        env["FMAE_BENCH_PROFILE"] = str(profile)
    load = os.getloadavg()[0]
    start = time.perf_counter()
    done = subprocess.run([sys.executable, "-c", DRIVER, *args], env=env, capture_output=True, text=True)
    seconds = time.perf_counter() - start
    if done.returncode not in (0, 1):
        sys.exit(f"fmae {' '.join(args)} failed ({done.returncode}): {done.stderr[-2000:]}")
    cpu = [line.split()[1:] for line in done.stderr.splitlines() if line.startswith("driver-cpu-s ")][-1]
    return Timed(seconds, float(cpu[0]), float(cpu[1]), load, os.getloadavg()[0])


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


def bench(size: int, cpus: int, work: Path, report, steps: tuple[str, ...] = STEPS,
          engines: tuple[str, ...] = ENGINES, profiles: Path | None = None) -> dict[tuple[str, str], Timed]:
    """{(step, engine): its run} at `size` scenarios, for `steps` and `engines`; `report(step, engine, timed)`
    told of each as it ends. `profiles`: each driver's cProfile stats written there (`<size>-<engine>-<step>.prof`)."""
    data = work / f"synth{size}"
    made = fmae("synth", "--out", str(data), "--num", str(size), "--seed", "1")
    print(f"synth {size}: {made.seconds:.1f} s (load {made.load})", file=sys.stderr, flush=True)
    checkpoint = tiny_checkpoint(work / "tiny.ckpt")
    ray = ["--engine", "ray", "--ray-cpus", str(cpus)]
    timed: dict[tuple[str, str], Timed] = {}
    for engine, extra in (("local", ["--engine", "local"]), ("ray", ray)):
        if engine not in engines:
            continue
        db = work / f"{engine}{size}.duckdb"
        commands = {
            "ingest av2": ["ingest", "av2", str(data), "--db", str(db), *extra],
            "features build": ["features", "build", "--db", str(db), *extra],
            "predict cv": ["predict", "--db", str(db), "--run", "cv", "--model", "cv", *extra],
            "predict tiny model": ["predict", "--db", str(db), "--run", "tiny", "--checkpoint", str(checkpoint), *extra],
        }
        # ingest always runs, and features before a model's predict: the later steps read what they wrote
        needed = {*steps, "ingest av2", *(["features build"] if "predict tiny model" in steps else [])}
        for step in STEPS:
            if step not in needed:
                continue
            profile = None if profiles is None else profiles / f"{size}-{engine}-{step.replace(' ', '_')}.prof"
            timed[step, engine] = fmae(*commands[step], profile=profile)
            if step in steps:
                report(step, engine, timed[step, engine])
        db.unlink()
    return timed


def fit(points: list[tuple[int, float]]) -> tuple[float, float]:
    """(fixed s, per-scenario ms) of the least-squares line seconds = fixed + size x per-scenario."""
    n = len(points)
    mean_x = sum(x for x, _ in points) / n
    mean_y = sum(y for _, y in points) / n
    slope = sum((x - mean_x) * (y - mean_y) for x, y in points) / sum((x - mean_x) ** 2 for x, _ in points)
    return mean_y - slope * mean_x, 1000 * slope


def main() -> None:
    """Runs the bench and prints its tables (markdown) on stdout."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[1000, 5000])
    parser.add_argument("--ray-cpus", type=int, default=2)
    parser.add_argument("--steps", nargs="+", default=list(STEPS), choices=STEPS, metavar="STEP",
                        help=f"the steps to time (of: {', '.join(STEPS)}; ingest always runs)")
    parser.add_argument("--engines", nargs="+", default=list(ENGINES), choices=ENGINES)
    parser.add_argument("--profile", type=Path, default=None,
                        help="a folder: each driver run under cProfile, its stats written there")
    args = parser.parse_args()
    if args.profile is not None:
        args.profile.mkdir(parents=True, exist_ok=True)
    print(f"cores {os.cpu_count()}, load average {os.getloadavg()[0]:.1f} at the start", file=sys.stderr)
    load = os.getloadavg()[0]
    print(f"ray start (local, {args.ray_cpus} CPUs, one trivial task, shutdown): {ray_start_s(args.ray_cpus):.1f} s "
          f"(load {load:.1f}-{os.getloadavg()[0]:.1f})")
    print()
    print("| scenarios | step | engine | wall s | ms / scenario | driver CPU ms / scenario | local readers' CPU ms / "
          "scenario | load (start-end) |")
    print("| ---: | --- | --- | ---: | ---: | ---: | ---: | --- |")
    results: dict[int, dict[tuple[str, str], Timed]] = {}
    with tempfile.TemporaryDirectory(prefix="fmae-ray-bench-") as folder:
        for size in args.sizes:
            def report(step: str, engine: str, timed: Timed, size: int = size) -> None:
                print(f"| {size} | {step} | {engine} | {timed.seconds:.1f} | {1000 * timed.seconds / size:.2f} | "
                      f"{1000 * timed.driver_cpu_s / size:.2f} | "
                      f"{1000 * timed.children_cpu_s / size:.2f}{'' if engine == 'local' else ' (not counted)'} | "
                      f"{timed.load} |", flush=True)
            results[size] = bench(size, args.ray_cpus, Path(folder) / str(size), report, tuple(args.steps),
                                  tuple(args.engines), args.profile)
    if len(results) >= 2:
        print()
        print(f"fixed part and per-scenario part (least squares through {', '.join(map(str, results))} scenarios)")
        print()
        print("| step | engine | fixed s | ms / scenario | driver CPU: fixed s | driver CPU: ms / scenario |")
        print("| --- | --- | ---: | ---: | ---: | ---: |")
        for step in args.steps:
            for engine in args.engines:
                fixed, per = fit([(size, runs[step, engine].seconds) for size, runs in results.items()])
                cpu_fixed, cpu_per = fit([(size, runs[step, engine].driver_cpu_s) for size, runs in results.items()])
                print(f"| {step} | {engine} | {fixed:.1f} | {per:.2f} | {cpu_fixed:.1f} | {cpu_per:.2f} |")
    print(f"load average {os.getloadavg()[0]:.1f} at the end", file=sys.stderr)


if __name__ == "__main__":
    main()
