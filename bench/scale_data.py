"""Databases of N copies of the real AV2 scenario, shared by the scale benchmarks.

`prepare(shared, work, num)` writes N copies (new ids, split train) plus VAL_COPIES (split val)
under `work/data`, ingests them into `work/bench.duckdb` with `fmae ingest av2`, builds their
features (`build_features`, in this process), and records the timings in `work/prepared.json`; a folder
already prepared is reused as it is.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

REPO = Path(__file__).resolve().parent.parent
REAL_ID = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
VAL_COPIES = 64
RECORD_VERSION = 2  # what prepared.json holds (older records are prepared again)


def copies(shared: Path, out: Path, num: int, first: int) -> None:
    """`num` copies of the real scenario under ids uuid(first + 1) ... in `out`."""
    source = shared / "av2" / "forecasting" / REAL_ID
    table = pq.read_table(source / f"scenario_{REAL_ID}.parquet")
    map_bytes = (source / f"log_map_archive_{REAL_ID}.json").read_bytes()
    index = table.column_names.index("scenario_id")
    for i in range(first, first + num):
        new_id = str(uuid.UUID(int=i + 1))
        folder = out / new_id
        folder.mkdir(parents=True, exist_ok=True)
        ids = pa.array([new_id] * table.num_rows, pa.string())
        pq.write_table(table.set_column(index, "scenario_id", ids), folder / f"scenario_{new_id}.parquet")
        (folder / f"log_map_archive_{new_id}.json").write_bytes(map_bytes)


def fmae(*args: str) -> tuple[float, str]:
    """Runs `fmae ARGS` from this checkout; (wall seconds, stdout)."""
    start = time.perf_counter()
    result = subprocess.run([sys.executable, "-m", "fmae_eval", *args], capture_output=True, text=True,
                            env={**os.environ, "PYTHONPATH": str(REPO)})
    if result.returncode != 0:
        raise SystemExit(f"fmae {' '.join(args)} failed ({result.returncode}):\n{result.stdout}\n{result.stderr}")
    return time.perf_counter() - start, result.stdout


def prepare(shared: Path, work: Path, num: int) -> tuple[Path, dict]:
    """(database, {"scenarios", "ingest_s", "features_s", "data_bytes"}) for N + VAL_COPIES scenarios.

    ingest_s is the ingest's own figure (`fmae ingest` prints it: the run without the command's
    start-up), features_s the time of `build_features` in this process.
    """
    db, record = work / "bench.duckdb", work / "prepared.json"
    if record.exists() and db.exists():
        info = json.loads(record.read_text())
        if info.get("version") == RECORD_VERSION:
            return db, info
    for stale in (db, db.with_name(db.name + ".wal"), record):
        stale.unlink(missing_ok=True)
    work.mkdir(parents=True, exist_ok=True)
    data = work / "data"
    for split, count, first in (("train", num, 0), ("val", VAL_COPIES, num)):
        if not (data / split).is_dir() or len(list((data / split).iterdir())) != count:
            copies(shared, data / split, count, first)
    data_bytes = sum(f.stat().st_size for f in data.rglob("*") if f.is_file())
    wall_s, out = fmae("ingest", "av2", str(data), "--db", str(db))
    found = re.search(r" in ([0-9.]+) s", out)
    ingest_s = float(found.group(1)) if found else wall_s
    sys.path.insert(0, str(REPO))
    from fmae_eval.database.db import Database
    from fmae_eval.features.cache import build_features

    start = time.perf_counter()
    with Database(db).writer() as con:
        built = build_features(con)
    features_s = time.perf_counter() - start
    if built.failed:
        raise SystemExit(f"{db}: {built.failed} scenarios could not be featurised: {built.failures[0].message()}")
    info = {"version": RECORD_VERSION, "scenarios": num + VAL_COPIES, "ingest_s": ingest_s, "ingest_wall_s": wall_s,
            "features_s": features_s, "data_bytes": data_bytes}
    record.write_text(json.dumps(info))
    return db, info
