"""`make demo`: the whole pipeline on data the tool generates itself.

Each step is a real `fmae` command, printed before it runs, so the demo doubles as a tour:
synthetic Argoverse 2 scenarios over the six cities and a synthetic drive log -> ingest ->
masked-autoencoder pre-training, fine-tuning and training from scratch on the same budget ->
forecasts of both models, of constant velocity and of their ensemble -> metrics by city -> the
multi-agent task (every scored track jointly) -> figures and the HTML report. Outputs stay in ./out/demo (replaced on every run) for you to explore afterwards.
The sizes below keep it to about ten minutes on two CPU cores.
"""

from __future__ import annotations

import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

from rich.console import Console

from fmae_eval.database.db import Database
from fmae_eval.processes import child_environment

console = Console(soft_wrap=True)

OUT = Path("out") / "demo"
TRAIN_SCENARIOS = 2000
VAL_SCENARIOS = 400
LOG_SECONDS = 120  # a two-minute synthetic drive log, cut into scenario windows
SIZE = "small"
RUN_BUDGET_S = 110  # wall-clock budget of each of the three trainings (each stops after the epoch that passes it)
MULTI_AGENT_BUDGET_S = 120  # the multi-agent fine-tuning's budget (about four epochs here)
EPOCHS = 8  # at most, per training
BATCH_SIZE = 32
WIDE = "120"  # columns for the steps' progress bars when the demo's output is not a terminal


def _shown(arg: str) -> str:
    """An argument as a user would type it (SQL with single quotes goes in double quotes)."""
    if "'" in arg and not any(c in arg for c in '"$`\\'):
        return f'"{arg}"'
    return shlex.quote(arg)


def fmae(*args: str) -> None:
    """Prints and runs `fmae *args` in a subprocess; exits with its code if it fails."""
    console.print(f"\n$ fmae {' '.join(_shown(a) for a in args)}", style="bold cyan", highlight=False, markup=False)
    env = child_environment()  # a step dies with the demo, however the demo ends
    if not sys.stdout.isatty():
        env.setdefault("COLUMNS", WIDE)  # rich lays the bars out for 80 columns otherwise
    completed = subprocess.run([sys.executable, "-m", "fmae_eval", *args], env=env)
    if completed.returncode != 0:
        console.print(f"[bold red]demo step failed with exit code {completed.returncode}[/]")
        raise SystemExit(completed.returncode)


def main() -> None:
    """`make demo`: the whole pipeline in ./out/demo, from synthetic data to the report."""
    start = time.perf_counter()
    if OUT.exists():
        shutil.rmtree(OUT)
    OUT.mkdir(parents=True)
    data, log, db = OUT / "av2", OUT / "drive.mcap", OUT / "fmae.duckdb"
    figures, experiment = OUT / "figures", OUT / "experiment"
    console.rule("[bold]fmae demo: synthetic AV2 scenarios and a drive log -> DuckDB -> pre-train, fine-tune, "
                 "scratch -> forecasts -> SQL metrics -> figures and report")

    fmae("synth", "--out", str(data / "train"), "--num", str(TRAIN_SCENARIOS), "--seed", "1")
    fmae("synth", "--out", str(data / "val"), "--num", str(VAL_SCENARIOS), "--seed", "2")
    fmae("synth", "--format", "mcap", "--duration", str(LOG_SECONDS), "--out", str(log), "--seed", "3")
    fmae("ingest", "av2", str(data), "--db", str(db))
    fmae("ingest", "mcap", str(log), "--db", str(db), "--split", "log")
    fmae("sql", "--query", "scenarios_by_split_city", "--db", str(db))
    fmae("sql", "--query", "object_type_counts", "--db", str(db))

    # features are built by the first training that needs them
    fmae("experiment", "pretrain-vs-scratch", "--db", str(db), "--out", str(experiment), "--size", SIZE,
         "--pretrain-epochs", str(EPOCHS), "--finetune-epochs", str(EPOCHS), "--warmup-epochs", "1",
         "--batch-size", str(BATCH_SIZE), "--time-budget-s", str(RUN_BUDGET_S))

    evaluated = "split = 'val' or source = 'mcap'"  # the validation scenarios and the log's windows
    fmae("predict", "--db", str(db), "--model", "cv", "--run", "cv", "--where", evaluated)
    fmae("predict", "--db", str(db), "--checkpoint", str(experiment / "scratch" / "best.ckpt"), "--run", "scratch",
         "--where", evaluated)
    fmae("predict", "--db", str(db), "--checkpoint", str(experiment / "finetune" / "best.ckpt"), "--run",
         "pretrain+finetune", "--where", evaluated)
    # the two models' forecasts merged into one run (probability-weighted k-means of the endpoints)
    fmae("ensemble", "--db", str(db), "--run", "scratch", "--run", "pretrain+finetune", "--out-run", "ensemble")
    runs = ["--run", "cv", "--run", "scratch", "--run", "pretrain+finetune", "--run", "ensemble"]
    fmae("metrics", "--db", str(db), *runs)
    fmae("metrics", "--db", str(db), *runs, "--by", "city")
    fmae("metrics", "--db", str(db), *runs, "--by", "source")

    # the multi-agent task: every scored track forecast jointly, from the same pre-trained encoder
    fmae("train", "finetune", "--task", "multi-agent", "--db", str(db), "--out", str(experiment / "multi-agent"),
         "--init", str(experiment / "pretrain" / "last.ckpt"), "--split", "train", "--val-split", "val",
         "--epochs", str(EPOCHS), "--warmup-epochs", "1", "--batch-size", str(BATCH_SIZE),
         "--time-budget-s", str(MULTI_AGENT_BUDGET_S))
    fmae("predict", "--db", str(db), "--model", "cv", "--task", "multi-agent", "--run", "cv-multi-agent",
         "--split", "val")
    fmae("predict", "--db", str(db), "--checkpoint", str(experiment / "multi-agent" / "best.ckpt"),
         "--run", "multi-agent", "--split", "val")
    fmae("metrics", "--db", str(db), "--task", "multi-agent", "--run", "cv-multi-agent", "--run", "multi-agent",
         "--by", "city")

    worst = ("select scenario_id from scenario_metrics where run = 'pretrain+finetune' "
             "order by minFDE6 desc limit 1")
    fmae("viz", "metrics", "--db", str(db), *runs, "--by", "city", "--out", str(figures / "metrics_by_city.png"))
    fmae("viz", "worst", "--db", str(db), "--run", "pretrain+finetune", "-n", "12",
         "--out", str(figures / "worst.png"))
    fmae("viz", "training", "--db", str(db), "--train-run", "experiment-finetune", "--train-run",
         "experiment-scratch", "--out", str(figures / "training.png"))
    fmae("viz", "reconstruct", "--db", str(db), "--checkpoint", str(experiment / "pretrain" / "last.ckpt"),
         "--scenario", _first_val_scenario(db), "--out", str(figures / "reconstruction.png"))
    fmae("report", "--db", str(db), *runs, "--out", str(OUT / "report.html"))
    fmae("check", "--db", str(db))

    console.rule(f"[bold green]done in {time.perf_counter() - start:.0f} s")
    console.print(f"database:  {db.resolve()}", markup=False)
    console.print(f"report:    {(OUT / 'report.html').resolve()}  (open it in a browser)", markup=False)
    console.print(f"figures:   {figures.resolve()}", markup=False)
    console.print(f"runs:      {experiment.resolve()}  (pretrain/, finetune/, scratch/, multi-agent/, results.json)", markup=False)
    console.print("try:", markup=False)
    for query in (
        "select city, count(*) as windows from scenarios where source = 'mcap' group by city",
        "select run, s.city, round(avg(minFDE6), 2) as minFDE6 from scenario_metrics join scenarios s "
        "using (scenario_id) group by all order by all",
        worst,
    ):
        console.print(f'  .venv/bin/fmae sql "{query}" --db {db}', markup=False)  # the queries hold no "


def _first_val_scenario(db: Path) -> str:
    with Database(db).reader() as con:
        return con.execute("select min(scenario_id) from scenarios where split = 'val'").fetchall()[0][0]


if __name__ == "__main__":
    main()
