"""`fmae predict` with the feature cache built against without: `python bench/predict_cache_bench.py
[--scenarios 640] [--rounds 3] [--size paper] [--work DIR] [--no-cli]`.

Two database files with the same raw tables (one ingest, the file copied), `fmae features build` run on
one of them only; then `fmae predict --checkpoint CKPT` (batch 32) in fresh CLI processes, alternating
without and with the cache (`--rounds` pairs, so a change of the shared machine's load falls on both),
each timed as a user runs it (interpreter start and imports included): wall seconds, CPU seconds (user +
system) and the 1-minute load average before and after. The checkpoint is a seeded, random forecasting
model of `--size` (the paper's default sizes unless said). At the end the two files' runs are compared
row by row (probabilities and positions, to the bit). Then predict's read alone (every chunk's
`cached_or_extracted`, in this process, no model: the part the cache changes), alternating likewise, in
wall and process CPU seconds.

Scenarios: half copies of the real AV2 scenario under new ids (``FMAE_SHARED_DATA``, when present), half
synthetic ones (seed 2024), as ``bench/ingest_bench.py`` makes them; ``--work DIR`` keeps them and the files.
Results on stdout, progress on stderr.
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

RUN = "cache-bench"
BATCH = 32


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def fmae(*args: str) -> tuple[float, float]:
    """`fmae args` in a fresh process: (wall s, CPU s); a failure stops the bench with its stderr."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    cpu0, wall0 = _children_cpu(), time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "fmae_eval", *args], capture_output=True, text=True, env=env)
    wall, cpu = time.perf_counter() - wall0, _children_cpu() - cpu0
    if done.returncode != 0:
        sys.exit(f"fmae {' '.join(args)} failed ({done.returncode}):\n{done.stderr[-3000:]}")
    return wall, cpu


def prepare(work: Path, num: int, size: str) -> tuple[Path, Path, Path]:
    """(database without the cache, database with it, checkpoint), made under `work` unless already there."""
    import torch
    from ingest_bench import REAL_ID, copies_of_real, synthetic

    from fmae_eval.features import FEATURE_VERSION
    from fmae_eval.models import save_checkpoint
    from fmae_eval.models.checkpoint import build_model
    from fmae_eval.models.sizes import forecast_config

    data, plain, cached = work / "scenarios", work / "plain.duckdb", work / "cached.duckdb"
    if not data.exists():
        shared = Path(os.environ.get("FMAE_SHARED_DATA", "/nonexistent"))
        real = num // 2 if (shared / "av2" / "forecasting" / REAL_ID).exists() else 0
        partial = work / "scenarios.partial"
        shutil.rmtree(partial, ignore_errors=True)
        if real:
            copies_of_real(shared, partial / "real", real)
        synthetic(partial / "synthetic", num - real)
        partial.rename(data)
    if not cached.exists():
        for path in (plain, cached):
            path.unlink(missing_ok=True)
        fmae("ingest", "av2", str(data), "--db", str(plain))
        shutil.copyfile(plain, cached)
        fmae("features", "build", "--db", str(cached))
    checkpoint = work / f"{size}.ckpt"
    if not checkpoint.exists():
        torch.manual_seed(0)
        config = forecast_config(size)
        save_checkpoint(checkpoint, build_model("forecast", config), "forecast", config, FEATURE_VERSION)
    return plain, cached, checkpoint


def read_chunks(db: Path) -> tuple[float, float, int]:
    """predict's read of every chunk of `db` in this process (its `read` without the model): (wall s, CPU s of
    the process, DuckDB's threads included; scenarios featurised)."""
    from fmae_eval.database.db import Database
    from fmae_eval.features.fetch import storage_ranges
    from fmae_eval.features.reuse import cached_or_extracted
    from fmae_eval.predict.pipeline import FEATURE_CHUNK

    with Database(db).reader() as con:
        wall0, cpu0 = time.perf_counter(), time.process_time()
        ranges = storage_ranges(con)
        ids = ranges.storage_order([r[0] for r in con.execute("select scenario_id from scenarios").fetchall()])
        count = 0
        for start in range(0, len(ids), FEATURE_CHUNK):
            features, _ = cached_or_extracted(con, ids[start : start + FEATURE_CHUNK], ranges)
            count += len(features)
        return time.perf_counter() - wall0, time.process_time() - cpu0, count


def same_runs(plain: Path, cached: Path) -> str:
    """Whether the two files' runs are equal row by row, to the bit."""
    from fmae_eval.database.db import connect

    def rows(db: Path) -> list[tuple]:
        con = connect(db, read_only=True)
        try:
            return con.execute("select scenario_id, mode, probability, x, y from predictions where run = ? "
                               "order by scenario_id, mode", [RUN]).fetchall()
        finally:
            con.close()

    one, two = rows(plain), rows(cached)
    return f"{len(one)} rows, " + ("equal to the bit" if one == two else
                                   f"DIFFERENT ({sum(a != b for a, b in zip(one, two))} rows differ)")


def _uptime() -> str:
    return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()


def cli_rounds(args: argparse.Namespace, plain: Path, cached: Path, checkpoint: Path) -> None:
    """`fmae predict` in fresh processes, without and with the cache alternating; the medians and whether the
    two files' last runs are equal."""
    print("| round | features | wall s | CPU s | ms CPU / scenario | load before -> after |")
    print("| --- | --- | --- | --- | --- | --- |")
    times: dict[str, list[tuple[float, float]]] = {"extracted": [], "cached": []}
    for round_ in range(1, args.rounds + 1):
        for name, db in (("extracted", plain), ("cached", cached)):
            print(f"round {round_}: predict, features {name}", file=sys.stderr, flush=True)
            load = os.getloadavg()[0]
            wall, cpu = fmae("predict", "--db", str(db), "--run", RUN, "--checkpoint", str(checkpoint),
                             "--batch-size", str(BATCH))
            times[name].append((wall, cpu))
            print(f"| {round_} | {name} | {wall:.2f} | {cpu:.2f} | {1000 * cpu / args.scenarios:.2f} | "
                  f"{load:.2f} -> {os.getloadavg()[0]:.2f} |", flush=True)
    medians = {name: (statistics.median(w for w, _ in t), statistics.median(c for _, c in t)) for name, t in times.items()}
    (wall_x, cpu_x), (wall_c, cpu_c) = medians["extracted"], medians["cached"]
    print(f"median: extracted {wall_x:.2f} s wall / {cpu_x:.2f} s CPU, cached {wall_c:.2f} s / {cpu_c:.2f} s; "
          f"saved {wall_x - wall_c:.2f} s wall ({1000 * (wall_x - wall_c) / args.scenarios:.2f} ms/scenario), "
          f"{cpu_x - cpu_c:.2f} s CPU ({1000 * (cpu_x - cpu_c) / args.scenarios:.2f} ms/scenario)")
    print(f"forecasts: {same_runs(plain, cached)}; uptime: {_uptime()}")


def read_rounds(args: argparse.Namespace, plain: Path, cached: Path) -> None:
    """predict's read alone, without and with the cache alternating, and the medians."""
    print("\npredict's read alone (every chunk, in this process, no model):")
    print("| round | features | wall s | CPU s | ms CPU / scenario |")
    print("| --- | --- | --- | --- | --- |")
    reads: dict[str, list[float]] = {"extracted": [], "cached": []}
    for round_ in range(1, args.rounds + 1):
        for name, db in (("extracted", plain), ("cached", cached)):
            wall, cpu, count = read_chunks(db)
            reads[name].append(1000 * cpu / count)
            print(f"| {round_} | {name} | {wall:.2f} | {cpu:.2f} | {1000 * cpu / count:.2f} |", flush=True)
    print(f"median read CPU per scenario: extracted {statistics.median(reads['extracted']):.2f} ms, "
          f"cached {statistics.median(reads['cached']):.2f} ms; uptime: {_uptime()}")


def main(args: argparse.Namespace) -> None:
    """Runs the bench with the options `args`; results on stdout, progress on stderr."""
    work = args.work or Path(tempfile.mkdtemp(prefix="fmae-cache-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    plain, cached, checkpoint = prepare(work, args.scenarios, args.size)
    print(f"# {args.scenarios} scenarios, model size {args.size} (random, seed 0), batch {BATCH}, "
          f"{os.cpu_count()} CPUs; uptime: {_uptime()}")
    if not args.no_cli:
        cli_rounds(args, plain, cached, checkpoint)
    read_rounds(args, plain, cached)
    if args.work is None:
        shutil.rmtree(work, ignore_errors=True)


def _arguments() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenarios", type=int, default=640)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--size", default="paper", help="model size: paper, small or tiny")
    parser.add_argument("--work", type=Path, default=None, help="keep the scenarios and databases here")
    parser.add_argument("--no-cli", action="store_true", help="time predict's read alone, not the CLI runs")
    return parser.parse_args()


if __name__ == "__main__":
    main(_arguments())
