"""Feature extraction throughput: `python bench/features_bench.py [--copies 1000] [--synthetic 100]`.

Builds a scratch database with the real AV2 scenario ingested once and copied under new ids
inside DuckDB (`--copies`), plus `--synthetic` scenarios from `fmae_eval.synth`; then times
`extract_batch` (the SQL fetch + numpy of every scenario, no caching) with DuckDB limited to
one thread, and reports milliseconds per scenario per core (process CPU time and wall time),
split into the SQL fetch and the numpy work. Batches run as `build_features` runs them: in
storage order, with each scan limited to the batch's rowid span (`fetch.storage_ranges`,
whose one pass over the tables is included in the figures). Also times writing the cache (`build_features`)
and reading it back (`read_cached` + decoding every sample), and the loop-based reference
implementation of tests/features/reference.py on the real scenario, for comparison.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

REAL_ID = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
BATCH = 256
GOAL_MS_PER_SCENARIO_PER_CORE = 3.5  # 20x the paper extractor's ~70 ms


def machine() -> str:
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    model = "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import duckdb
    import numpy

    return (f"{model}, {cores} cores available, Python {platform.python_version()}, "
            f"numpy {numpy.__version__}, duckdb {duckdb.__version__}")


COPY_CHUNK = 1000  # copies per INSERT ... SELECT


def copy_scenario(con, scenario_id: str, num: int) -> list[str]:
    """`num` copies of an ingested scenario under random uuids, each copy's rows stored together
    (as `fmae ingest` stores a scenario), made with INSERT ... SELECT ... ORDER BY."""
    ids: list[str] = []
    for first in range(0, num, COPY_CHUNK):
        con.execute("begin transaction")
        con.execute(f"create or replace temp table copies as select i, uuid()::varchar as new_id "
                    f"from range({min(COPY_CHUNK, num - first)}) t(i)")
        for table in ("scenarios", "object_states", "lane_segments"):
            con.execute(f"insert into {table} select t.* replace (c.new_id as scenario_id) "
                        f"from {table} t, copies c where t.scenario_id = ? order by c.i, t.rowid", [scenario_id])
        con.execute("commit")
        ids += [r[0] for r in con.execute("select new_id from copies order by i").fetchall()]
    con.execute("drop table copies")
    return ids


def time_extract(con, ids: list[str]) -> dict[str, float]:
    """Times extract_batch over `ids` in batches, as build_features runs it (storage order, row ranges)."""
    from fmae_eval.features import extract
    from fmae_eval.features.fetch import fetch_rows, fetch_scenes, storage_ranges

    ranges = storage_ranges(con)  # once per build; timed below as part of the work
    c, w = time.process_time(), time.perf_counter()
    ranges = storage_ranges(con)
    ids = ranges.storage_order(ids)
    ranges_cpu, ranges_wall = time.process_time() - c, time.perf_counter() - w
    fetch_cpu = 0.0
    wall0 = time.perf_counter()
    for start in range(0, len(ids), BATCH):
        batch = ids[start : start + BATCH]
        c = time.process_time()
        scenes, _ = fetch_scenes(con, batch, ranges)
        fetch_rows(con, scenes, ranges)
        fetch_cpu += time.process_time() - c
    fetch_wall = time.perf_counter() - wall0
    wall1, cpu1 = time.perf_counter() - ranges_wall, time.process_time() - ranges_cpu
    count = 0
    for start in range(0, len(ids), BATCH):
        features, failures = extract.extract_batch(con, ids[start : start + BATCH], ranges)
        assert not failures, failures[:1]
        count += len(features)
    wall, cpu = time.perf_counter() - wall1, time.process_time() - cpu1
    n = len(ids)
    return {"n": n, "ms_cpu": 1e3 * cpu / n, "ms_wall": 1e3 * wall / n,
            "ms_fetch_cpu": 1e3 * fetch_cpu / n, "ms_fetch_wall": 1e3 * fetch_wall / n, "count": count}


def report(name: str, r: dict[str, float]) -> None:
    ok = "meets" if r["ms_cpu"] <= GOAL_MS_PER_SCENARIO_PER_CORE else "MISSES"
    print(f"  {name:<28} {r['n']:>6} scenarios: {r['ms_cpu']:.2f} ms/scenario CPU ({r['ms_wall']:.2f} ms wall) "
          f"= {1e3 / r['ms_cpu']:,.0f} scenarios/s per core; of it SQL fetch {r['ms_fetch_cpu']:.2f} ms CPU "
          f"[{ok} the {GOAL_MS_PER_SCENARIO_PER_CORE} ms goal]")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--copies", type=int, default=1000, help="copies of the real scenario")
    parser.add_argument("--synthetic", type=int, default=100, help="synthetic scenarios")
    default_shared = Path(os.environ.get("FMAE_SHARED_DATA", REPO.parent / "shared" / "data"))
    parser.add_argument("--shared", type=Path, default=default_shared, help="folder holding av2/ (FMAE_SHARED_DATA)")
    args = parser.parse_args()

    from fmae_eval.database.db import Database, connect
    from fmae_eval.features.cache import FeatureBuildConfig, build_features
    from fmae_eval.features.dataset import read_cached
    from fmae_eval.ingest.loop import IngestConfig
    from fmae_eval.sources.av2.discover import discover_av2
    from fmae_eval.sources.av2.ingest import ingest_av2

    print(f"machine: {machine()}")
    print("DuckDB limited to 1 thread; figures are per core (process CPU time); wall time beside them\n")
    real_dir = args.shared / "av2" / "forecasting" / REAL_ID
    with tempfile.TemporaryDirectory(prefix="fmae_features_bench_") as tmp:
        db = Path(tmp) / "bench.duckdb"
        con = connect(db)
        con.execute("set threads = 1")
        results = {}
        if real_dir.is_dir() and args.copies:
            ingest_av2(con, discover_av2([real_dir]), IngestConfig(workers=1))
            copies = copy_scenario(con, REAL_ID, args.copies)
            results["real scenario copies"] = time_extract(con, copies)
        elif args.copies:
            print(f"  (no real scenario at {real_dir}: set FMAE_SHARED_DATA; skipping the copies)")
        synth_ids: list[str] = []
        if args.synthetic:
            from fmae_eval.synth import write_synthetic_dataset

            synth_ids = write_synthetic_dataset(Path(tmp) / "synth" / "train", args.synthetic, seed=2024)
            ingest_av2(con, discover_av2([Path(tmp) / "synth"]), IngestConfig(workers=1))
            results["synthetic"] = time_extract(con, synth_ids)
        print("extract_batch (SQL fetch + numpy, no cache):")
        for name, r in results.items():
            report(name, r)

        all_ids = [r[0] for r in con.execute("select scenario_id from scenarios").fetchall()]
        wall0, cpu0 = time.perf_counter(), time.process_time()
        summary = build_features(con, None, None, FeatureBuildConfig(batch_size=BATCH))
        wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
        size = con.execute("select sum(octet_length(tensors)) from scenario_features").fetchall()[0][0]
        print(f"build_features (extract + encode + write), {summary.built} scenarios: "
              f"{1e3 * cpu / len(all_ids):.2f} ms/scenario CPU ({1e3 * wall / len(all_ids):.2f} ms wall); "
              f"cache {size / len(all_ids) / 1024:.0f} KiB/scenario")
        con.close()
        wall0, cpu0 = time.perf_counter(), time.process_time()
        cached = read_cached(Database(db), all_ids)
        for i in range(len(cached)):
            cached.sample(i)
        wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
        print(f"read_cached + decode every sample (read-only), {len(cached)} scenarios: "
              f"{1e3 * cpu / len(all_ids):.3f} ms/scenario CPU ({1e3 * wall / len(all_ids):.3f} ms wall)")

    if real_dir.is_dir():
        try:
            from tests.features.reference import reference_features
        except ImportError:
            return
        reference_features(real_dir)
        runs = 5
        t = time.process_time()
        for _ in range(runs):
            reference_features(real_dir)
        ms = 1e3 * (time.process_time() - t) / runs
        fast = results.get("real scenario copies")
        ratio = f", {ms / fast['ms_cpu']:.0f}x the extractor" if fast else ""
        print(f"loop reference (tests/features/reference.py, reads the source files): {ms:.1f} ms/scenario CPU{ratio}")


if __name__ == "__main__":
    main()
