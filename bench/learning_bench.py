"""Does training learn? `python bench/learning_bench.py [--train 3000 --val 500 --epochs 3 ...]`.

Writes synthetic AV2 scenarios (`fmae synth`, train and held-out val from different seeds),
ingests them, builds their features, then runs `fmae experiment pretrain-vs-scratch`: masked
pre-training + fine-tuning against training from scratch, on the same data and recipe, with
the constant-velocity baseline on the same held-out scenarios. Prints the table, each epoch's
data-wait share (time waiting for batches / step time) and a verdict: both forecasters must
beat constant velocity on minADE6 and minFDE6. Exit code 1 if they do not.

The data and database are kept in --work, so a second run with other training options
reuses them (delete the folder to start over).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from rich.console import Console  # noqa: E402

from fmae_eval.database.db import connect  # noqa: E402
from fmae_eval.database.selection import ScenarioSelection  # noqa: E402


def prepare(work: Path, num_train: int, num_val: int, console: Console) -> Path:
    """Synthetic scenarios -> ingest -> features, once per --work folder."""
    from fmae_eval.features.cache import build_features
    from fmae_eval.ingest.loop import IngestConfig
    from fmae_eval.sources.av2.discover import discover_av2
    from fmae_eval.sources.av2.ingest import ingest_av2
    from fmae_eval.synth import write_synthetic_dataset

    db = work / "fmae.duckdb"
    marker = work / "prepared.json"
    wanted = {"train": num_train, "val": num_val}
    if marker.exists() and json.loads(marker.read_text()) == wanted:
        console.print(f"reusing {db}")
        return db
    if db.exists():
        raise SystemExit(f"{work} holds a database of other sizes; delete the folder or pick another --work")
    start = time.perf_counter()
    write_synthetic_dataset(work / "av2" / "train", num_train, seed=1)
    write_synthetic_dataset(work / "av2" / "val", num_val, seed=2)
    console.print(f"synth: {num_train + num_val} scenarios in {time.perf_counter() - start:.0f} s")
    con = connect(db)
    try:
        start = time.perf_counter()
        summary = ingest_av2(con, discover_av2([work / "av2"]), IngestConfig())
        console.print(f"ingest: {summary.ingested} scenarios ({summary.failed} failed) in "
                      f"{time.perf_counter() - start:.0f} s")
        start = time.perf_counter()
        built = build_features(con)
        console.print(f"features: {built.built} built ({built.failed} failed) in {time.perf_counter() - start:.0f} s")
    finally:
        con.close()
    marker.write_text(json.dumps(wanted))
    return db


def data_wait(db: Path, prefix: str) -> list[tuple]:
    con = connect(db, read_only=True)
    try:
        return con.execute(
            "select run_name, epoch, round(data_wait_share, 4), round(scenarios_per_s, 1), round(wall_s, 1) "
            "from train_epochs where run_name like ? order by run_name, epoch", [f"{prefix}-%"]).fetchall()
    finally:
        con.close()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=Path("/tmp/fmae_learning_bench"))
    parser.add_argument("--train", type=int, default=3000, help="synthetic training scenarios")
    parser.add_argument("--val", type=int, default=500, help="held-out synthetic scenarios")
    parser.add_argument("--size", default="small", help="model size: tiny, small or paper")
    parser.add_argument("--pretrain-epochs", type=int, default=3)
    parser.add_argument("--epochs", type=int, default=3, help="fine-tuning and scratch epochs")
    parser.add_argument("--scratch-epochs", type=int, default=None, help="default: --epochs")
    parser.add_argument("--warmup-epochs", type=int, default=1)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--workers", type=int, default=0)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    from fmae_eval.experiments.pretrain_vs_scratch import (
        ExperimentConfig,
        pretrain_vs_scratch,
        results_table,
    )
    from trainers.config import Recipe

    console = Console()
    args.work.mkdir(parents=True, exist_ok=True)
    db = prepare(args.work, args.train, args.val, console)

    def recipe(epochs: int) -> Recipe:
        return Recipe(epochs=epochs, batch_size=args.batch_size, lr=args.lr,
                      warmup_epochs=min(args.warmup_epochs, epochs))

    name = f"exp-{time.strftime('%Y%m%d-%H%M%S')}"
    config = ExperimentConfig(
        db=db, out=args.work / name, train=ScenarioSelection(split="train"), val=ScenarioSelection(split="val"),
        size=args.size, pretrain=recipe(args.pretrain_epochs), finetune=recipe(args.epochs),
        scratch=recipe(args.scratch_epochs or args.epochs), seed=args.seed, workers=args.workers,
    )
    start = time.perf_counter()
    results = pretrain_vs_scratch(config, console=console)
    console.print(results_table(results["rows"], config))
    console.print(f"experiment took {time.perf_counter() - start:.0f} s; results in {config.out / 'results.json'}")

    console.print("run, epoch, data_wait_share, scenarios/s, wall s:")
    for row in data_wait(db, name):
        console.print("  " + ", ".join(str(v) for v in row), highlight=False)

    rows = {r["method"]: r for r in results["rows"]}
    cv = rows["constant velocity"]
    ok = True
    for method in ("scratch", "pretrain + finetune"):
        for metric in ("minADE6", "minFDE6"):
            better = rows[method][metric] < cv[metric]
            ok &= better
            console.print(f"{method} {metric} {rows[method][metric]:.3f} vs constant velocity {cv[metric]:.3f}: "
                          f"{'beats it' if better else 'does NOT beat it'}")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
