"""A read-only open and close of an fmae database, with and without fmae's SQL objects: `python
bench/open_bench.py [--db FILE] [--scenarios 2000] [--rounds 20]`.

`Database.connect(read_only=True)` defines fmae's SQL constants, macros and views (temporary, from their
current definitions) on every open; `sql_objects=False` skips them, as `fmae predict --checkpoint` opens
each chunk's short read (it reads the stored tables only). The two are alternated `--rounds` times in this
process (so a change of the shared machine's load falls on both), each an open and a close timed on the
wall clock; prints the median and the fastest of each, and the 1-minute load average before and after.

`--db`: an existing fmae database (read only). Without it, `fmae synth --num N` scenarios are ingested into
a new file in a temporary folder (the open's cost depends on the schema, hardly on the number of rows).
Results on stdout, progress on stderr.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))


def made_database(folder: Path, num: int) -> Path:
    """`num` synthetic scenarios ingested into a new fmae database under `folder`."""
    data, db = folder / "synth", folder / "open.duckdb"
    fmae = [sys.executable, "-m", "fmae_eval"]
    print(f"making {num} synthetic scenarios and ingesting them ...", file=sys.stderr, flush=True)
    subprocess.run([*fmae, "synth", "--out", str(data), "--num", str(num), "--seed", "1"], check=True,
                   capture_output=True)
    subprocess.run([*fmae, "ingest", "av2", str(data), "--db", str(db)], check=True, capture_output=True)
    return db


def timed_opens(path: Path, rounds: int) -> dict[bool, list[float]]:
    """{sql_objects: wall seconds of each open and close}, the two alternated `rounds` times."""
    from fmae_eval.database.db import Database  # lazy: after sys.path has the repository

    db = Database(path)
    db.connect(read_only=True).close()  # the first open brings an older file's schema up to date
    seconds: dict[bool, list[float]] = {True: [], False: []}
    for _ in range(rounds):
        for sql_objects in (True, False):
            start = time.perf_counter()
            db.connect(read_only=True, sql_objects=sql_objects).close()
            seconds[sql_objects].append(time.perf_counter() - start)
    return seconds


def main() -> None:
    """Runs the bench; results on stdout, progress on stderr."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--db", type=Path, help="an existing fmae database (default: make one)")
    parser.add_argument("--scenarios", type=int, default=2000, help="scenarios of the database made without --db")
    parser.add_argument("--rounds", type=int, default=20)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="fmae-open-bench-") as folder:
        path = args.db if args.db is not None else made_database(Path(folder), args.scenarios)
        load = os.getloadavg()[0]
        seconds = timed_opens(path, args.rounds)
        print(f"{path}: read-only open + close, alternated {args.rounds} times, load {load:.1f}-{os.getloadavg()[0]:.1f}")
        print("| open | median ms | fastest ms |")
        print("| --- | ---: | ---: |")
        for sql_objects, label in ((True, "with the SQL objects (default)"), (False, "sql_objects=False")):
            values = seconds[sql_objects]
            print(f"| {label} | {1000 * statistics.median(values):.1f} | {1000 * min(values):.1f} |")
        ratio = statistics.median(seconds[True]) / statistics.median(seconds[False])
        print(f"\nratio of the medians: {ratio:.2f}x")


if __name__ == "__main__":
    main()
