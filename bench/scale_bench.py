"""Per-scenario cost of every stage from 1,000 to 20,000 scenarios, and a projection to the full dataset.

    python bench/scale_bench.py [--sizes 1000 5000 20000] [--work DIR] [--project 250000]

Per size N (N copies of the real AV2 scenario in split train, plus 64 in val: `bench/scale_data.py`,
`--work` keeps and reuses the databases): the database file size; the ingest rate (`fmae ingest av2`'s own
figure) and the features-build rate (`build_features`); the predict rate of the constant-velocity
baseline and of the tiny forecasting model (`api.predict`, what `fmae predict` runs, in process);
the time of `compute_metrics` for the two runs per slice (in process, read-only); and the time of
`check_database` (what `fmae check` runs). Per-scenario costs are compared with the smallest size
(goal: flat within 15%), and the largest size's costs are projected to `--project` scenarios:
file size and hours per stage on this machine. Prints the load average before and after: the
project's machines are shared, so rates move with the load.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from scale_data import REPO, prepare  # noqa: E402

sys.path.insert(0, str(REPO))
STAGES = ("ingest", "features", "predict cv", "predict tiny", "check")
QUIET = None


def tiny_checkpoint(path: Path) -> Path:
    import torch

    from fmae_eval.features import FEATURE_VERSION
    from fmae_eval.models import ForecastModel, save_checkpoint
    from fmae_eval.models.sizes import forecast_config

    torch.manual_seed(0)
    config = forecast_config("tiny", 0.0)
    return save_checkpoint(path, ForecastModel(config), "forecast", config, FEATURE_VERSION)


def timed(work) -> float:
    start = time.perf_counter()
    work()
    return time.perf_counter() - start


def measure(db: Path, info: dict, checkpoint: Path) -> dict:
    from rich.console import Console

    from fmae_eval import api
    from fmae_eval.check import check_database
    from fmae_eval.database.db import Database
    from fmae_eval.metrics import DEFAULT_CITY_GROUPS, SLICES, compute_metrics

    global QUIET
    QUIET = Console(stderr=True, quiet=True)
    n = info["scenarios"]
    out = {"scenarios": n, "file_bytes": db.stat().st_size, "ingest": info["ingest_s"], "features": info["features_s"]}
    out["predict cv"] = timed(lambda: api.predict(db, "cv", cv=True, console=QUIET))
    out["predict tiny"] = timed(lambda: api.predict(db, "tiny", checkpoint=checkpoint, batch_size=64, console=QUIET))
    out["file_bytes_with_runs"] = db.stat().st_size
    out["metrics"] = {}
    with Database(db).reader() as con:
        for by in SLICES:
            start = time.perf_counter()
            compute_metrics(con, ["cv", "tiny"], by, DEFAULT_CITY_GROUPS)
            out["metrics"][by] = time.perf_counter() - start
        start = time.perf_counter()
        violations, _ = check_database(con)
        out["check"] = time.perf_counter() - start
    if violations:
        raise SystemExit(f"{db}: fmae check found {len(violations)} violation(s): {violations[0].line()}")
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=[1000, 5000, 20000])
    parser.add_argument("--shared", type=Path, default=Path(os.environ.get("FMAE_SHARED_DATA", REPO.parent / "shared" / "data")))
    parser.add_argument("--work", type=Path, default=None, help="Folder of the databases (kept and reused).")
    parser.add_argument("--project", type=int, default=250_000, help="Scenarios to project the largest size to.")
    args = parser.parse_args()
    print(f"load average at start: {' '.join(f'{x:.1f}' for x in os.getloadavg())} on {os.cpu_count()} cores",
          flush=True)
    base = args.work or Path(tempfile.mkdtemp(prefix="fmae-scale-bench-"))
    checkpoint = tiny_checkpoint(base / "tiny.ckpt")
    results = []
    for num in args.sizes:
        db, info = prepare(args.shared, base / f"n{num}", num)
        r = measure(db, info, checkpoint)
        results.append(r)
        n = r["scenarios"]
        rates = "  ".join(f"{stage} {n / r[stage]:.0f}/s" for stage in STAGES if stage != "check")
        metrics = "  ".join(f"{by} {1000 * s:.0f}" for by, s in r["metrics"].items())
        print(f"{n:6d} scenarios: file {r['file_bytes'] / 2**20:.0f} MiB ({r['file_bytes'] / n / 1024:.1f} KiB/scenario; "
              f"{r['file_bytes_with_runs'] / 2**20:.0f} MiB with both runs)\n"
              f"        rates: {rates}\n"
              f"        metrics ms per slice (2 runs): {metrics}\n"
              f"        check {r['check']:.2f} s", flush=True)
    first = results[0]
    print("\nper-scenario cost relative to the smallest size (1.00 = flat; goal within 0.85..1.15):")
    for r in results:
        ratios = {stage: (r[stage] / r["scenarios"]) / (first[stage] / first["scenarios"]) for stage in STAGES}
        ratios["metrics overall"] = ((r["metrics"]["overall"] / r["scenarios"])
                                     / (first["metrics"]["overall"] / first["scenarios"]))
        ratios["file"] = (r["file_bytes"] / r["scenarios"]) / (first["file_bytes"] / first["scenarios"])
        print(f"  {r['scenarios']:6d}: " + "  ".join(f"{k} {v:.2f}" for k, v in ratios.items()))
    last = results[-1]
    scale = args.project / last["scenarios"]
    print(f"\nprojection to {args.project} scenarios (linear from {last['scenarios']}):")
    print(f"  file {last['file_bytes'] * scale / 2**30:.0f} GiB ({last['file_bytes_with_runs'] * scale / 2**30:.0f} GiB "
          "with a cv and a 6-mode run)")
    for stage in STAGES:
        print(f"  {stage}: {last[stage] * scale / 3600:.2f} h")
    print(f"  metrics, one slice: {max(last['metrics'].values()) * scale:.0f} s at most")
    print(f"load average at end: {' '.join(f'{x:.1f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
