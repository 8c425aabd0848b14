"""The feature cache write as the cache grows: `python bench/feature_write_bench.py [--rows 20480] [--variants now ...]`.

`fmae features build` writes each batch of cache rows in one transaction (`_write_batch`,
fmae_eval/features/cache.py), through `batch_writer`. This bench writes `--rows` rows into a fresh fmae
database (made and closed first, as a build opens a database made before) in batches of `--batch-size`,
timing each batch (`time.process_time`, all of DuckDB's threads, and wall time, the checkpoints a commit
triggers included), and prints the write's ms per scenario at several sizes of the table already there (the
batches whose rows-before lie within a quarter of each size) and over all the rows, the final checkpoint
included. The rows are real: a few synthetic scenarios are ingested and featurised once (their blobs, about
96 KiB each for these synthetic scenes), then repeated under new scenario ids, so nothing but the write is timed.

The variants, each changing one thing, to measure the candidate causes apart:

- `now`: the write as `fmae features build` does it in this checkout (`batch_writer`);
- `plain`: each batch by `_write_batch` alone under DuckDB's defaults: the write before `batch_writer`;
- `plain-keyless`: `plain`, the cache table recreated without its primary key (no ART index);
- `plain-insert-only`: only the insert of the rows (no delete of old rows, no feature_errors statements);
- `plain-checkpoint-apart`: `plain` with checkpoint_threshold raised so no commit checkpoints, then an
  explicit `checkpoint` after every batch, timed apart (its own table);
- `plain-no-vacuum`: `plain` with DuckDB's max_vacuum_tasks 0 (no merging of row groups) during the writes,
  restored for the final checkpoint;
- `plain-threshold-256MB`, `plain-threshold-1GB`: `plain` with that checkpoint_threshold (fewer checkpoints, bigger
  row groups).

`--builds 1024 5120 20480` times whole writes of those sizes instead, each into a fresh database, and prints
their ms a scenario and the marginal cost between the sizes (as `bench/ray_bench.py` reads a build).

`--before REV` also runs the variant `now` on the code of git revision REV (a worktree in a temporary
folder; REV's `_write_batch` where it has no `batch_writer`), so the write before and after a change is
timed in one run at the same load.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as dt
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
SIZES = (512, 2048, 8192, 20000)


@dataclass(frozen=True)
class Variant:
    """One way of writing the batches (see the module docstring)."""
    writer: bool = True  # through the build's batch_writer; False: `_write_batch` alone, DuckDB's defaults
    primary_key: bool | None = None  # None: the table as the schema makes it; True / False: recreated with / without
    threshold: str | None = None  # DuckDB's checkpoint_threshold during the writes (None: its default, 16 MiB)
    vacuum: bool = True  # False: max_vacuum_tasks 0 during the writes, restored for the final checkpoint
    checkpoint_each_batch: bool = False  # no checkpoint at commits, an explicit one after each batch, timed apart
    insert_only: bool = False


VARIANTS = {
    "now": Variant(),
    "plain": Variant(writer=False),
    "plain-keyless": Variant(writer=False, primary_key=False),
    "plain-insert-only": Variant(writer=False, insert_only=True),
    "plain-checkpoint-apart": Variant(writer=False, threshold="1TB", checkpoint_each_batch=True),
    "plain-no-vacuum": Variant(writer=False, vacuum=False),
    "plain-threshold-256MB": Variant(writer=False, threshold="256MB"),
    "plain-threshold-1GB": Variant(writer=False, threshold="1GB"),
}


def template_rows(work: Path, num: int) -> Any:
    """The cache rows of `num` synthetic scenarios, ingested and featurised once (real blobs)."""
    from fmae_eval.api.steps import ingest
    from fmae_eval.database.db import Database
    from fmae_eval.features.cache import build_features
    from fmae_eval.synth import write_synthetic_dataset

    write_synthetic_dataset(work / "data", num, seed=3)
    db = work / "template.duckdb"
    ingest([work / "data"], db)
    with Database(db).writer() as con:
        build_features(con)
        return con.sql("select * from scenario_features order by scenario_id").to_arrow_table()


def batch_rows(template: Any, first: int, size: int) -> tuple[list[str], Any]:
    """Rows `first .. first + size` of the growing cache: the template's rows in turn under new ids."""
    import pyarrow as pa

    ids = [f"bench-{i:09d}" for i in range(first, first + size)]
    picks = pa.array([i % template.num_rows for i in range(first, first + size)], pa.int64())
    rows = template.take(picks)
    return ids, rows.set_column(rows.schema.get_field_index("scenario_id"), "scenario_id", pa.array(ids, pa.string()))


def _recreate(con: Any, table: str, key: bool) -> None:
    """`table` recreated (empty) with the same columns, scenario_id its primary key or no key."""
    columns = con.execute("select column_name, data_type, is_nullable from information_schema.columns "
                          "where table_name = ? order by ordinal_position", [table]).fetchall()
    defined = ", ".join(f"{name} {kind}{'' if nullable == 'YES' else ' not null'}" for name, kind, nullable in columns)
    con.execute(f"drop table {table}")
    con.execute(f"create table {table} ({defined}{', primary key (scenario_id)' if key else ''})")


def run_variant(work: Path, template: Any, variant: Variant, rows: int, batch_size: int) -> list[dict[str, float]]:
    """Writes `rows` cache rows into a fresh database the `variant` way; one record per batch."""
    from fmae_eval.database.db import Database
    from fmae_eval.database.transaction import registered, transaction
    from fmae_eval.features import cache, constants

    spec = constants.feature_task("single-agent")
    db = work / "bench.duckdb"
    for stale in (db, Path(f"{db}.wal")):
        stale.unlink(missing_ok=True)
    records: list[dict[str, float]] = []
    with Database(db).writer() as con:  # made and closed first, as a build opens a database made before
        if variant.primary_key is not None:
            _recreate(con, spec.table, variant.primary_key)
    with Database(db).writer() as con:
        if variant.threshold:
            con.execute(f"set checkpoint_threshold = '{variant.threshold}'")
        vacuum_tasks = con.execute("select current_setting('max_vacuum_tasks')").fetchall()[0][0]
        if not variant.vacuum:
            con.execute("set max_vacuum_tasks = 0")
        writes = contextlib.ExitStack()
        if variant.writer and hasattr(cache, "batch_writer"):  # as `fmae features build` writes its batches
            write = writes.enter_context(cache.batch_writer(con, spec))
        else:  # the write before batch_writer (`plain`, or `--before` an older revision)
            def write(ids: list[str], batch: Any, failures: list[Any]) -> None:
                cache._write_batch(con, ids, batch, failures, spec)
        for first in range(0, rows, batch_size):
            ids, batch = batch_rows(template, first, min(batch_size, rows - first))
            cpu, wall = time.process_time(), time.perf_counter()
            if variant.insert_only:
                columns = ", ".join(batch.column_names)
                with registered(con, _fmae_bench_rows=batch), transaction(con):
                    con.execute(f"insert into {spec.table} ({columns}) select {columns} from _fmae_bench_rows")
            else:
                write(ids, batch, [])
            record = {"before": first, "rows": len(ids), "cpu": time.process_time() - cpu,
                      "wall": time.perf_counter() - wall, "checkpoint_cpu": 0.0, "checkpoint_wall": 0.0}
            if variant.checkpoint_each_batch:
                cpu, wall = time.process_time(), time.perf_counter()
                con.execute("checkpoint")
                record["checkpoint_cpu"], record["checkpoint_wall"] = time.process_time() - cpu, time.perf_counter() - wall
            records.append(record)
        cpu, wall = time.process_time(), time.perf_counter()
        writes.close()  # batch_writer's own checkpoint
        con.execute(f"set max_vacuum_tasks = {vacuum_tasks}")
        con.execute("checkpoint")
        records.append({"before": rows, "rows": 0, "cpu": 0.0, "wall": 0.0,
                        "checkpoint_cpu": time.process_time() - cpu, "checkpoint_wall": time.perf_counter() - wall})
        stored = con.execute(f"select count(*), count(distinct scenario_id) from {spec.table}").fetchall()[0]
        row_groups = con.execute(f"select count(distinct row_group_id) from pragma_storage_info('{spec.table}')"
                                 ).fetchall()[0][0]
    if stored != (rows, rows):
        raise SystemExit(f"the bench's table holds {stored[0]} rows, {stored[1]} scenarios; expected {rows}")
    size_mb = db.stat().st_size / 2**20
    print(f"  file {size_mb:.0f} MiB, the table in {row_groups} row groups", file=sys.stderr)
    db.unlink()
    return records


def summarise(records: list[dict[str, float]], sizes: tuple[int, ...]) -> dict[str, dict[str, float]]:
    """ms per scenario (CPU, wall, and the checkpoint apart) of the batches near each size of the table."""
    batches = [r for r in records if r["rows"]]
    out: dict[str, dict[str, float]] = {}
    for size in sizes:
        near = [r for r in batches if abs(r["before"] - size) <= size / 4] or \
               [min(batches, key=lambda r: abs(r["before"] - size))]
        if min(abs(r["before"] - size) for r in near) > size / 4:
            continue
        scenarios = sum(r["rows"] for r in near)
        out[str(size)] = {key: 1000 * sum(r[key] for r in near) / scenarios
                          for key in ("cpu", "wall", "checkpoint_cpu", "checkpoint_wall")}
    final = records[-1]
    rows = sum(r["rows"] for r in records)
    out["whole"] = {key: 1000 * sum(r[key] + r[f"checkpoint_{key}"] for r in records) / rows for key in ("cpu", "wall")}
    out["final checkpoint s"] = {"cpu": final["checkpoint_cpu"], "wall": final["checkpoint_wall"]}
    return out


def whole(records: list[dict[str, float]]) -> dict[str, float]:
    """Seconds of CPU and wall of a whole write (its batches and checkpoints, the final one included)."""
    return {key: sum(r[key] + r[f"checkpoint_{key}"] for r in records) for key in ("cpu", "wall")}


def print_builds(summaries: dict[str, dict[str, dict[str, float]]], sizes: list[int], batch_size: int) -> None:
    """One markdown table: per variant and size, ms a scenario of the whole write, then the marginal costs."""
    print(f"whole writes into a fresh database, batches of {batch_size}, checkpoints included; "
          f"{os.getloadavg()[0]:.1f} load at the end")
    print("\n| variant | " + " | ".join(f"{n} rows: CPU / wall ms a scenario" for n in sizes)
          + " | marginal CPU ms a scenario | marginal growth |")
    print("| --- | " + " | ".join("---:" for _ in sizes) + " | --- | ---: |")
    for name, summary in summaries.items():
        cells = [f"{1000 * summary[str(n)]['cpu'] / n:.2f} / {1000 * summary[str(n)]['wall'] / n:.2f}" for n in sizes]
        marginal = [1000 * (summary[str(b)]["cpu"] - summary[str(a)]["cpu"]) / (b - a) for a, b in zip(sizes, sizes[1:])]
        growth = f"{marginal[-1] / marginal[0]:.2f}x" if len(marginal) > 1 and marginal[0] else "-"
        print(f"| {name} | " + " | ".join(cells) + " | " + ", then ".join(f"{m:.2f}" for m in marginal)
              + f" | {growth} |")


def _before_worktree(rev: str, folder: Path) -> Path:
    """A detached worktree of `rev` in `folder` (removed by the caller's temporary folder)."""
    subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", str(folder), rev],
                   check=True, capture_output=True)
    return folder


def main() -> None:
    """Runs the variants and prints one markdown table per measure on stdout."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=20480, help="cache rows written in all")
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--templates", type=int, default=32, help="synthetic scenarios featurised for the blobs")
    parser.add_argument("--variants", nargs="+", default=["now"], choices=sorted(VARIANTS))
    parser.add_argument("--before", metavar="REV", help="also time `now` on the code of git revision REV")
    parser.add_argument("--builds", type=int, nargs="+", metavar="N",
                        help="instead: whole writes of N rows each into a fresh database (checkpoints included), "
                             "their ms a scenario and the marginal cost between sizes")
    parser.add_argument("--json", action="store_true", help="one JSON object of the summaries instead (used by --before)")
    parser.add_argument("--code", type=Path, default=REPO, help="the checkout whose fmae_eval is timed (used by --before)")
    args = parser.parse_args()
    sys.path.insert(0, str(args.code))
    sizes = tuple(s for s in SIZES if s < args.rows) or (args.rows // 2,)
    summaries: dict[str, dict[str, dict[str, float]]] = {}
    with tempfile.TemporaryDirectory(prefix="fmae-feature-write-bench-") as folder:
        work = Path(folder)
        template = template_rows(work, args.templates)
        if args.before:
            tree = _before_worktree(args.before, work / "before")
            try:
                command = [sys.executable, str(Path(__file__).resolve()), "--rows", str(args.rows),
                           "--batch-size", str(args.batch_size), "--templates", str(args.templates), "--json", "--code", str(tree)]
                if args.builds:
                    command += ["--builds", *map(str, args.builds)]
                print(f"now, at {args.before}", file=sys.stderr)
                done = subprocess.run(command, check=True, capture_output=True, text=True,
                                      env={**os.environ, "PYTHONPATH": str(tree)})
                print(done.stderr.strip().splitlines()[-1], file=sys.stderr)
                summaries[f"now at {args.before}"] = json.loads(done.stdout)["now"]
            finally:
                subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(tree)], check=False)
        for name in args.variants:
            print(f"{name} ({dt.datetime.now():%H:%M:%S})", file=sys.stderr)
            if args.builds:
                summaries[name] = {str(n): whole(run_variant(work, template, VARIANTS[name], n, args.batch_size))
                                   for n in args.builds}
            else:
                summaries[name] = summarise(run_variant(work, template, VARIANTS[name], args.rows, args.batch_size),
                                            sizes)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**10
    print(f"peak resident memory of this process: {peak:.0f} MiB ({', '.join(args.variants)})", file=sys.stderr)
    if args.json:
        print(json.dumps(summaries))
        return
    if args.builds:
        print_builds(summaries, args.builds, args.batch_size)
        return
    shown = [str(s) for s in sizes]
    print(f"ms a scenario of the write, batches of {args.batch_size}, at N rows already in the table "
          f"(mean over the batches within N/4); {os.getloadavg()[0]:.1f} load at the end")
    for key, what in (("cpu", "CPU"), ("wall", "wall"), ("checkpoint_cpu", "explicit checkpoint CPU")):
        if key.startswith("checkpoint") and not any(s[n][key] for s in summaries.values() for n in shown if n in s):
            continue
        print(f"\n| variant: {what} ms / scenario | " + " | ".join(shown)
              + " | last / first | final checkpoint CPU s | all rows, checkpoints included |")
        print("| --- | " + " | ".join("---:" for _ in shown) + " | ---: | ---: | ---: |")
        for name, summary in summaries.items():
            values = [summary[n][key] for n in shown if n in summary]
            ratio = values[-1] / values[0] if values and values[0] else float("nan")
            print(f"| {name} | " + " | ".join(f"{v:.2f}" for v in values)
                  + f" | {ratio:.2f}x | {summary['final checkpoint s']['cpu']:.2f} | "
                  + (f"{summary['whole'][key]:.2f} |" if key in summary["whole"] else "- |"))


if __name__ == "__main__":
    main()
