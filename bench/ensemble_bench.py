"""`fmae ensemble` of several runs over many scenarios: wall time, broken down into read, merge and store.

`python bench/ensemble_bench.py [--scenarios 25000] [--runs 6] [--modes 6] [--method kmeans]` builds a
database with that many scored scenarios (random ground truth, written through the real tables)
and `--runs` runs of `--modes` modes each: every run's modes are the ground truth plus noise of its
own (its probability falling with its noise), so the runs disagree as real models do. Then it times, in a fresh process, the command a user
runs:

    fmae ensemble --db DB --run r0 ... --run r5 --out-run ens --method kmeans --modes 6

and, in this process, `fmae_eval.ensemble.ensemble` again with its own breakdown (read: the
members' endpoints and probabilities; merge: the vectorised merging; store: the trajectories
joined and `store_run`, per-mode errors included), and the metrics of a member and the ensemble.
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from metrics_bench import synthetic_ground_truth  # bench/ is the script's folder

from fmae_eval.constants import AV2_FUTURE_NUM_TIMESTEPS, XY
from fmae_eval.database.db import Database, connect
from fmae_eval.ensemble import EnsembleConfig, ensemble
from fmae_eval.metrics import compute_metrics
from fmae_eval.predict.store import RunInfo, predictions_table, write_run

REPO = Path(__file__).resolve().parents[1]


def build(db: Path, num: int, runs: int, modes: int) -> float:
    """The scenarios, their ground truth and `runs` runs; returns the seconds it took."""
    start = time.perf_counter()
    rng = np.random.default_rng(0)
    con = connect(db)
    ids, gt = synthetic_ground_truth(con, rng, num, origin_spread_m=3000.0)
    for r in range(runs):
        scale = rng.uniform(0.2, 3.0, (num, modes, 1, 1))
        noise = rng.normal(scale=scale, size=(num, modes, AV2_FUTURE_NUM_TIMESTEPS, XY)).cumsum(axis=2) * 0.2
        confidence = np.exp(-scale[:, :, 0, 0])  # the closer a mode (less noise), the likelier
        probabilities = confidence / confidence.sum(axis=1, keepdims=True)
        write_run(con, RunInfo(f"r{r}", "submission"), predictions_table(ids, ["focal"] * num, gt[:, None] + noise,
                                                                         probabilities))
    con.close()
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", type=int, default=25_000)
    parser.add_argument("--runs", type=int, default=6)
    parser.add_argument("--modes", type=int, default=6)
    parser.add_argument("--method", default="kmeans")
    args = parser.parse_args()
    print(f"machine: {platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}, "
          f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    with tempfile.TemporaryDirectory(prefix="fmae-ensemble-bench-") as tmp:
        db = Path(tmp) / "bench.duckdb"
        built = build(db, args.scenarios, args.runs, args.modes)
        print(f"built {args.runs} runs x {args.scenarios} scenarios x {args.modes} modes in {built:.1f} s")
        members = [f"r{r}" for r in range(args.runs)]
        command = [sys.executable, "-m", "fmae_eval", "ensemble", "--db", str(db), "--out-run", "ens",
                   "--method", args.method, "--modes", str(min(args.modes, 6))]
        for run in members:
            command += ["--run", run]
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
        start, cpu_before = time.perf_counter(), resource.getrusage(resource.RUSAGE_CHILDREN)
        done = subprocess.run(command, env=env, cwd=REPO, capture_output=True, text=True)
        wall = time.perf_counter() - start
        usage = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = usage.ru_utime + usage.ru_stime - cpu_before.ru_utime - cpu_before.ru_stime
        if done.returncode != 0:
            raise SystemExit(f"fmae ensemble failed ({done.returncode}): {done.stderr}")
        print(f"`fmae ensemble` ({args.method}, {args.runs} runs): {wall:.2f} s wall, {cpu:.2f} s CPU, process start "
              f"included (goal: under 10 s wall); it printed: {done.stdout.strip()}")
        config = EnsembleConfig(runs=tuple(members), out_run="ens", method=args.method,
                                modes=min(args.modes, 6), replace=True)
        start = time.perf_counter()
        result = ensemble(Database(db), config)
        total = time.perf_counter() - start
        parts = ", ".join(f"{name} {seconds:.2f} s" for name, seconds in result.seconds.items())
        print(f"in-process: {total:.2f} s = {parts} ({result.write.scenarios} scenarios, "
              f"{result.pooled_modes} pooled modes each)")
        con = connect(db, read_only=True)
        scores = {row["run"]: row for row in compute_metrics(con, [*members, "ens"]).to_pylist()}
        con.close()
        for label, pick in (("members' mean", lambda name: np.mean([scores[m][name] for m in members])),
                            ("ensemble", lambda name: scores["ens"][name])):
            print(f"  {label:>13}: " + "  ".join(f"{name} {pick(name):.3f}" for name in ("minFDE6", "brier_minFDE6",
                                                                                          "MR6")))


if __name__ == "__main__":
    main()
