"""MCAP ingest throughput and peak memory: `python bench/mcap_ingest_bench.py [--minutes 10 60]`.

Writes a synthetic drive log of each length (`fmae synth --format mcap`: 10 Hz, about 50
objects per frame, a ring-road map of 400 lane segments), then runs `fmae ingest mcap` on it in
a subprocess and reports frames/s, windows/s, the multiple of real time, the CPU time of the
process tree and its peak RSS and PSS (sampled every 100 ms from /proc, as bench/ingest_bench.py
does), and the machine's load average before and after.
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from bench.ingest_bench import measure as run  # noqa: E402 (ros2_ingest_bench imports it from here)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, nargs="+", default=[10, 60])
    parser.add_argument("--batch-size", type=int, default=None, help="passed to fmae ingest mcap (windows per transaction)")
    parser.add_argument("--keep", type=Path, default=None, help="folder to keep (and reuse) the logs in")
    args = parser.parse_args()
    print(f"machine: {platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}")
    fmae = [sys.executable, "-m", "fmae_eval"]
    with tempfile.TemporaryDirectory(prefix="fmae-mcap-bench-") as tmp:
        logs = args.keep or Path(tmp)
        logs.mkdir(parents=True, exist_ok=True)
        for minutes in args.minutes:
            log = logs / f"drive-{minutes:g}min.mcap"
            if not log.exists():
                t0 = time.perf_counter()
                subprocess.run([*fmae, "synth", "--format", "mcap", "--duration", str(minutes * 60), "--seed", "7",
                                "--out", str(log)], check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                print(f"{minutes:g} min: wrote {log.stat().st_size / 2**20:.0f} MiB in {time.perf_counter() - t0:.0f} s")
            db = Path(tmp) / f"bench-{minutes:g}.duckdb"
            load_before = os.getloadavg()[0]
            extra = ["--batch-size", str(args.batch_size)] if args.batch_size else []
            elapsed, cpu, peak, output = run([*fmae, "ingest", "mcap", str(log), "--db", str(db), *extra])
            load_after = os.getloadavg()[0]
            frames = int(minutes * 60 * 10)
            windows = int(output.split(" windows ingested")[0].split()[-1])
            print(f"{minutes:g} min ({frames} frames): {elapsed:.1f} s wall incl. process start = "
                  f"{frames / elapsed:,.0f} frames/s, {windows / elapsed:.1f} windows/s, {minutes * 60 / elapsed:.0f}x "
                  f"real time; CPU {cpu:.1f} s; peak RSS {peak[0] / 2**20:.0f} MiB, PSS {peak[1] / 2**20:.0f} MiB; "
                  f"db {db.stat().st_size / 2**20:.0f} MiB; load {load_before:.1f} -> {load_after:.1f} | {output}")


if __name__ == "__main__":
    main()
