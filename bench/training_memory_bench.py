"""Training memory and throughput, features in memory vs streamed from a feature pack.

    python bench/training_memory_bench.py [--sizes 1000 5000 20000] [--workers 2] [--steps 25] [--work DIR]

Per size N: a database of N copies of the real AV2 scenario (split train) plus 64 (split val),
ingested and featurised (`bench/scale_data.py`; `--work` keeps and reuses them). Then, for each
source, a fresh process reads the whole training selection (in memory: `read_cached_features`;
streamed: `pack_features` writes the pack, `PackedReader` reads it) and times the data path
alone (`--steps` batches from the DataLoader, no model: "loader scen/s"), then the first
`--steps` training steps of an epoch of the tiny forecasting model over it (the real sampler,
DataLoader with `--workers` workers, and engine), while /proc is sampled every 200 ms for the
peak RSS of the training process, and the peak RSS and PSS summed over it and its workers (RSS
counts pages a worker shares with its parent once per process; PSS splits them). The epoch is
cut short because a full one costs minutes per thousand real scenarios on a shared 2-core
machine; memory is at its full-epoch level by then (the in-memory source is all loaded first,
the streamed one keeps nothing it reads). Prints the load average before and after.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(Path(__file__).resolve().parent))
from ingest_bench import _tree_memory_bytes  # noqa: E402
from scale_data import prepare  # noqa: E402

STEPS = 25  # training steps timed per source (the first of an epoch over the whole selection)


class FirstBatches:
    """The first `steps` batches of an epoch of `loader` (the whole selection is loaded and sampled)."""

    def __init__(self, loader, steps: int) -> None:
        self.loader, self.steps = loader, steps

    def __iter__(self):
        import itertools

        return itertools.islice(iter(self.loader), self.steps)


def child(source: str, db: Path, workers: int, batch_size: int, steps: int) -> None:
    """Reads the training selection from `source`, then times `steps` training steps of the tiny model
    (2 DataLoader workers, the real sampler and engine); prints a JSON line."""
    import torch
    from rich.console import Console

    from fmae_eval.database.db import Database
    from fmae_eval.database.selection import ScenarioSelection
    from fmae_eval.distributed import Dist
    from fmae_eval.models.sizes import forecast_config
    from trainers.config import Recipe
    from trainers.data import (
        ScenarioSamples,
        pack_features,
        read_cached_features,
        select_run_ids,
        train_loader,
    )
    from trainers.engine import train_one_epoch
    from trainers.optim import build_optimizer
    from trainers.phases import build_model, phase_for

    database = Database(db)
    train_sel, val_sel = ScenarioSelection(split="train"), ScenarioSelection(split="val")
    train_ids, _ = select_run_ids(database, train_sel, val_sel)
    start = time.perf_counter()
    if source == "memory":
        samples, reader = read_cached_features(database, train_ids), None
    else:
        reader = pack_features(database, train_sel, val_sel, Console(stderr=True, quiet=True))
        samples = reader(database, train_ids)
    read_s = time.perf_counter() - start
    after_read = _status_mib("VmRSS")
    torch.manual_seed(0)
    model = build_model(forecast_config("tiny", 0.2))
    recipe = Recipe(epochs=1, batch_size=batch_size, warmup_epochs=0)
    dist = Dist(0, 1, 0, torch.device("cpu"), False)
    loader = train_loader(ScenarioSamples(samples), batch_size, dist, seed=0, workers=workers)
    loader.sampler.set_epoch(1)  # the data path alone: batches collated by the workers, no model
    start = time.perf_counter()
    loaded = sum(len(batch["scenario_id"]) for batch in FirstBatches(loader, steps))
    loader_per_s = loaded / (time.perf_counter() - start)
    loader.sampler.set_epoch(0)
    try:
        stats = train_one_epoch(model, phase_for("forecast"), FirstBatches(loader, steps), build_optimizer(model, recipe),
                                recipe, dist, 0)
    finally:
        if reader is not None:
            reader.remove()
    print(json.dumps({"scenarios_per_s": stats.scenarios_per_s, "data_wait_share": stats.data_wait_share,
                      "read_s": read_s, "scenarios": stats.scenarios, "loader_per_s": loader_per_s, "rss_after_read_mib": after_read,
                      "rss_after_steps_mib": _status_mib("VmRSS"), "peak_rss_mib": _status_mib("VmHWM")}))


def _status_mib(field: str) -> float:
    """This process's /proc/self/status figure (VmRSS now, VmHWM its peak) in MiB."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024
    return 0.0


def measure(source: str, db: Path, workers: int, batch_size: int, steps: int) -> dict:
    cmd = [sys.executable, __file__, "--child", source, str(db), str(workers), str(batch_size), str(steps)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": str(REPO)})
    peak = {"main_rss": 0, "tree_rss": 0, "tree_pss": 0}
    done = threading.Event()

    def sample() -> None:
        while not done.is_set():
            main_rss, _ = _tree_memory_bytes_single(proc.pid)
            rss, pss = _tree_memory_bytes(proc.pid)
            peak["main_rss"] = max(peak["main_rss"], main_rss)
            peak["tree_rss"] = max(peak["tree_rss"], rss)
            peak["tree_pss"] = max(peak["tree_pss"], pss)
            time.sleep(0.2)

    thread = threading.Thread(target=sample, daemon=True)
    thread.start()
    stdout, stderr = proc.communicate()
    done.set()
    thread.join()
    if proc.returncode != 0:
        raise SystemExit(f"{source} training failed:\n{stderr[-3000:]}")
    return {**json.loads(stdout.strip().splitlines()[-1]), **peak}


def _tree_memory_bytes_single(pid: int) -> tuple[int, int]:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024, 0
    except (FileNotFoundError, ProcessLookupError):
        pass
    return 0, 0


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        _, _, source, db, workers, batch_size, steps = sys.argv
        child(source, Path(db), int(workers), int(batch_size), int(steps))
        return
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=[1000, 5000, 20000])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--steps", type=int, default=STEPS)
    parser.add_argument("--shared", type=Path, default=Path(os.environ.get("FMAE_SHARED_DATA", REPO.parent / "shared" / "data")))
    parser.add_argument("--work", type=Path, default=None,
                        help="Folder of the prepared databases (kept, reused; default: a temp folder removed after).")
    args = parser.parse_args()
    mib = 2**20
    print(f"load average at start: {' '.join(f'{x:.1f}' for x in os.getloadavg())} on {os.cpu_count()} cores")
    print("size  source  features/s  read s  loader scen/s  steps scen/s  data wait  main RSS MiB: read/steps/peak  "
          "tree RSS MiB  tree PSS MiB")
    for num in args.sizes:
        base = args.work or Path(tempfile.mkdtemp(prefix="fmae-train-bench-"))
        db, info = prepare(args.shared, base / f"n{num}", num)
        for source in ("memory", "stream"):
            r = measure(source, db, args.workers, args.batch_size, args.steps)
            print(f"{num:5d}  {source:6s}  {info['scenarios'] / info['features_s']:10.0f}  {r['read_s']:6.1f}  "
                  f"{r['loader_per_s']:13.0f}  {r['scenarios_per_s']:12.1f}  {100 * r['data_wait_share']:8.1f}%  "
                  f"{r['rss_after_read_mib']:6.0f} {r['rss_after_steps_mib']:6.0f} {r['peak_rss_mib']:6.0f}  "
                  f"{r['tree_rss'] / mib:12.0f}  {r['tree_pss'] / mib:12.0f}", flush=True)
        if args.work is None:
            import shutil

            shutil.rmtree(base, ignore_errors=True)
    print(f"load average at end: {' '.join(f'{x:.1f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
