"""Ingest throughput and peak memory: `python bench/ingest_bench.py [--sizes 1000 5000] [--source real|synth]`.

Prepares N scenarios (copies of the real AV2 scenario under new ids, or synthetic ones from
`fmae synth`), then runs `fmae ingest av2` on them in a subprocess and reports scenarios/s
and the peak resident memory of the ingest process tree (main process + reader workers),
sampled every 100 ms from /proc.
"""

from __future__ import annotations

import argparse
import os
import platform
import re
import resource
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

REPO = Path(__file__).resolve().parent.parent
REAL_ID = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"


def copies_of_real(shared: Path, out: Path, num: int) -> None:
    source = shared / "av2" / "forecasting" / REAL_ID
    table = pq.read_table(source / f"scenario_{REAL_ID}.parquet")
    map_bytes = (source / f"log_map_archive_{REAL_ID}.json").read_bytes()
    index = table.column_names.index("scenario_id")
    for i in range(num):
        new_id = str(uuid.UUID(int=i + 1))
        folder = out / new_id
        folder.mkdir(parents=True)
        ids = pa.array([new_id] * table.num_rows, pa.string())
        pq.write_table(table.set_column(index, "scenario_id", ids), folder / f"scenario_{new_id}.parquet")
        (folder / f"log_map_archive_{new_id}.json").write_bytes(map_bytes)


def synthetic(out: Path, num: int) -> None:
    from fmae_eval.synth import write_synthetic_dataset

    write_synthetic_dataset(out, num, seed=2024)


def _tree_memory_bytes(pid: int) -> tuple[int, int]:
    """(RSS, PSS) summed over the process tree. RSS counts the pages the forked readers share
    with the main process once per process; PSS splits shared pages among their users, so its
    sum is the memory the tree really holds (files in /dev/shm that no process maps are not in
    either; the in-flight window bounds them)."""
    rss, pss, stack = 0, 0, [pid]
    while stack:
        p = stack.pop()
        try:
            for line in Path(f"/proc/{p}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    rss += int(line.split()[1]) * 1024
            rollup = Path(f"/proc/{p}/smaps_rollup")
            if rollup.exists():
                for line in rollup.read_text().splitlines():
                    if line.startswith("Pss:"):
                        pss += int(line.split()[1]) * 1024
            for task in Path(f"/proc/{p}/task").iterdir():
                stack.extend(int(c) for c in (task / "children").read_text().split())
        except (FileNotFoundError, ProcessLookupError, PermissionError):
            continue
    return rss, pss


def measure(cmd: list[str], stderr=subprocess.DEVNULL) -> tuple[float, float, tuple[int, int], str]:
    """Runs `cmd`: wall seconds, CPU seconds of its whole process tree, peak tree (RSS, PSS) bytes, stdout."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=stderr, text=True)
    peak = [0, 0]
    done = threading.Event()

    def sample() -> None:
        while not done.is_set():
            rss, pss = _tree_memory_bytes(proc.pid)
            peak[0], peak[1] = max(peak[0], rss), max(peak[1], pss)
            time.sleep(0.1)  # reading smaps_rollup walks page tables: sample gently, the cores are shared

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    output = proc.communicate()[0]
    elapsed = time.perf_counter() - start
    done.set()
    sampler.join()
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({proc.returncode}):\n{output}")
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return elapsed, cpu, (peak[0], peak[1]), output.strip()


def run_ingest(data: Path, db: Path, workers: int, extra: list[str]) -> tuple[float, float, tuple[int, int], str]:
    """Wall seconds, CPU seconds of the whole process tree, peak tree (RSS, PSS) bytes, summary line."""
    cmd = [sys.executable, "-m", "fmae_eval", "ingest", "av2", str(data), "--db", str(db), "--workers", str(workers), *extra]
    elapsed, cpu, peak, output = measure(cmd, stderr=subprocess.STDOUT)
    return elapsed, cpu, peak, output.splitlines()[-1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[1000, 5000])
    parser.add_argument("--source", choices=["real", "synth"], nargs="+", default=["real", "synth"])
    parser.add_argument("--workers", type=int, default=0, help="reader processes (0: one per core)")
    parser.add_argument("--memory-limit", default=None, help="passed to fmae ingest av2 (DuckDB's buffer pool)")
    parser.add_argument("--batch-size", type=int, default=None, help="passed to fmae ingest av2 (scenarios per transaction)")
    parser.add_argument("--shared", type=Path, default=Path(os.environ.get("FMAE_SHARED_DATA", REPO.parent / "shared" / "data")))
    args = parser.parse_args()
    print(f"machine: {platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}")
    for source in args.source:
        if source == "real" and not (args.shared / "av2").is_dir():
            print(f"skip real: {args.shared}/av2 not found (set FMAE_SHARED_DATA)")
            continue
        for num in args.sizes:
            with tempfile.TemporaryDirectory(prefix="fmae-bench-") as tmp:
                data = Path(tmp) / "data"
                t0 = time.perf_counter()
                (copies_of_real(args.shared, data, num) if source == "real" else synthetic(data, num))
                prep = time.perf_counter() - t0
                elapsed, cpu, peak, summary = run_ingest(
                    data, Path(tmp) / "bench.duckdb", args.workers,
                    [*(["--memory-limit", args.memory_limit] if args.memory_limit else []),
                     *(["--batch-size", str(args.batch_size)] if args.batch_size else [])],
                )
                db_mb = (Path(tmp) / "bench.duckdb").stat().st_size / 2**20
                cores = os.cpu_count() or 1
                own = re.search(r"\((\d+) scenarios/s\)", summary)
                print(f"{source:5s} n={num:5d}: ingest's own rate (after start-up) {own.group(1) if own else '?'} scenarios/s")
                print(
                    f"{source:5s} n={num:5d}: {num / elapsed:7.1f} scenarios/s wall ({elapsed:.1f} s incl. process "
                    f"start); CPU {cpu / num * 1000:.2f} ms/scenario over all processes = "
                    f"{num * cores / cpu:.0f} scenarios/s if the {cores} cores were ours alone; "
                    f"peak RSS {peak[0] / 2**20:.0f} MiB, PSS {peak[1] / 2**20:.0f} MiB; db {db_mb:.0f} MiB; prep {prep:.0f} s | {summary}"
                )


if __name__ == "__main__":
    main()
