"""The driver's own share of `--engine ray`, measured in one process: `python bench/ray_driver_bench.py [--num 512]`.

`bench/ray_bench.py` reads the whole driver process's CPU time, which with Ray also holds Ray's start, its
threads (they run while the driver waits, so their share grows with the wall time of a loaded machine) and the
interpreter's imports. This bench times only the work the driver does per scenario, with `time.process_time`,
on N synthetic scenarios read once, each way of doing it on the same rows:

- ingest, before (the rows of each read task sent back as Arrow and written by `write_batch`: screening,
  the inserts, the ground truth fragment) and now (`read_to_parts`' parts loaded by `write_staged`: the inserts
  alone); the tasks' own work (`read_to_parts`) is timed apart, as what spreads over a cluster;
- features build, before (`fetch_batch`'s SQL, the computed features received and encoded here) and now
  (`raw_batch`'s scans, the encoded rows received), the write of the cache rows (the same code both ways: `batch_writer`, as a build writes) apart.

Each Ray transfer is stood in for by a pickle (protocol 5, buffers out of band) and a copy, as the object store
does. Prints one markdown table (ms of CPU per scenario).
"""

from __future__ import annotations

import argparse
import datetime as dt
import pickle
import shutil
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any


def _through_ray(value: Any) -> Any:
    """`value` as a task's argument or result reaches the other side: pickled, buffers copied, unpickled."""
    buffers: list[pickle.PickleBuffer] = []
    data = pickle.dumps(value, protocol=5, buffer_callback=buffers.append)
    return pickle.loads(data, buffers=[bytes(b.raw()) for b in buffers])


class Clock:
    """CPU seconds per label, summed over calls."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    def __call__(self, label: str, work: Callable[[], Any]) -> Any:
        """`work()`, its CPU time added to `label`."""
        start = time.process_time()
        result = work()
        self.seconds[label] = self.seconds.get(label, 0.0) + time.process_time() - start
        return result


def main() -> None:
    """Runs the bench and prints its table (markdown) on stdout."""
    from fmae_eval.database.db import Database
    from fmae_eval.features import constants
    from fmae_eval.features.cache import batch_writer
    from fmae_eval.features.extract import compute_batch, fetch_batch, resolve_failures
    from fmae_eval.features.fetch import storage_ranges
    from fmae_eval.features.remote import feature_rows, featurise, raw_batch
    from fmae_eval.ingest.loop import IngestConfig, _ingest_settings
    from fmae_eval.ingest.parts import write_staged
    from fmae_eval.ingest.tables import TableBatch
    from fmae_eval.ingest.writer import write_batch
    from fmae_eval.sources.av2.discover import discover_av2
    from fmae_eval.sources.av2.readers import READ_CHUNK, StageTask, _read_safely, read_to_parts
    from fmae_eval.synth import write_synthetic_dataset

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num", type=int, default=512, help="synthetic scenarios")
    parser.add_argument("--batch-size", type=int, default=256)
    args = parser.parse_args()
    clock = Clock()
    with tempfile.TemporaryDirectory(prefix="fmae-ray-driver-bench-") as folder:
        work = Path(folder)
        write_synthetic_dataset(work / "data", args.num, seed=1)
        sources = sorted(discover_av2([work / "data"]), key=lambda s: s.scenario_id)
        chunks = [sources[i : i + READ_CHUNK] for i in range(0, len(sources), READ_CHUNK)]
        per_batch = max(1, args.batch_size // READ_CHUNK)
        read = [_through_ray(_read_safely(chunk)[0]) for chunk in chunks]
        staging = work / "staging"
        staging.mkdir()
        staged = [_through_ray(clock("ingest: the tasks' work now (read, screen, truth rows, parts)",
                                     lambda c=chunk, i=i: read_to_parts(StageTask(c, str(staging), f"{i:07d}"))[0]))
                  for i, chunk in enumerate(chunks)]
        for name, write in (("before", lambda con, i: write_batch(con, TableBatch.of(read[i : i + per_batch]), False)),
                            ("now", lambda con, i: write_staged(con, staged[i : i + per_batch], False))):
            with Database(work / f"{name}.duckdb").writer() as con, _ingest_settings(con, IngestConfig()):
                for i in range(0, len(chunks), per_batch):
                    clock(f"ingest: the driver's share {name}", lambda con=con, i=i, write=write: write(con, i))
                clock(f"ingest: the driver's share {name}", lambda con=con: con.execute("checkpoint"))
        spec = constants.feature_task("single-agent")

        def featurised(con: Any, batch: list[str], ranges: Any, name: str) -> tuple[Any, Any]:
            """A batch's cache rows and failures, the driver's part of it timed (`name`: before or now)."""
            label = f"features: the driver's read and receive {name}"
            if name == "before":
                fetched = _through_ray(clock(label, lambda: fetch_batch(con, batch, ranges, spec)))
                computed = _through_ray(compute_batch(fetched))

                def encoded() -> tuple[Any, Any]:
                    features, failures = resolve_failures(con, computed)
                    return feature_rows(features, dt.datetime.now(), spec.version), failures

                return clock(label, encoded)
            raw = _through_ray(clock(label, lambda: raw_batch(con, batch, ranges, spec)))
            return _through_ray(clock("features: the tasks' work now (featurise)", lambda: featurise(raw)))

        for name in ("before", "now"):
            db = work / f"features-{name}.duckdb"
            shutil.copy(work / "now.duckdb", db)
            with Database(db).writer() as con:
                ids = [r[0] for r in con.execute("select scenario_id from scenarios").fetchall()]
                ranges = storage_ranges(con)
                ids = ranges.storage_order(ids)
                with batch_writer(con, spec) as write:  # as `fmae features build` writes its batches
                    for start in range(0, len(ids), args.batch_size):
                        batch = ids[start : start + args.batch_size]
                        rows, failures = featurised(con, batch, ranges, name)
                        clock(f"features: the driver's write of the cache rows {name}",
                              lambda b=batch, r=rows, f=failures, w=write: w(b, r, f))
    print(f"| what ({args.num} synthetic scenarios, batches of {args.batch_size}) | CPU ms / scenario |")
    print("| --- | ---: |")
    for label, seconds in clock.seconds.items():
        print(f"| {label} | {1000 * seconds / args.num:.2f} |")


if __name__ == "__main__":
    main()
