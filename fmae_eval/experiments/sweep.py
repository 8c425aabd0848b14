"""`fmae experiment sweep`: train every variant of a grid, predict the validation scenarios, one table.

The variants are the cartesian product of the ``--vary NAME=V1,V2`` values (``trainers/variants.py``
says what each setting changes). Each variant is pre-trained then fine-tuned from its last
checkpoint, or trained from scratch; its final forecaster (the last epoch: no selection on the
validation scenarios) predicts the validation selection into an ordinary prediction run (the
one run store, ``fmae_eval.predict.runs.predict_run``, as `fmae predict`), and ``fmae_eval.metrics.compute_metrics`` scores it,
so the table is what `fmae metrics` prints for those runs. The constant-velocity baseline
(``fmae predict --model cv``) is row 0, for reference.

Layout: ``OUT/sweep.json`` (the settings), ``OUT/NN/pretrain``, ``OUT/NN/finetune`` or
``OUT/NN/scratch`` (ordinary run folders, ``train_runs`` rows ``<sweep>-NN-<phase>``), prediction
runs ``<sweep>-NN`` and ``<sweep>-cv``, and one ``sweep_results`` row per finished variant.

Resumable: run the same command again. A variant with a ``sweep_results`` row is not touched; a
finished run folder is not trained again; an unfinished one continues from its last committed
epoch (``--resume`` of `fmae train`; one that had committed none starts over).
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.markup import escape
from rich.table import Table
from rich.text import Text

from fmae_eval.database.db import Database
from fmae_eval.database.selection import ScenarioSelection
from fmae_eval.database.transaction import transaction
from fmae_eval.errors import FmaeError
from fmae_eval.metrics import compute_metrics
from fmae_eval.models import sizes
from fmae_eval.predict.runs import predict_run
from fmae_eval.vocabulary import METRICS, TRAINING_SETTING_BY_NAME
from trainers.config import Recipe, TrainConfig
from trainers.finetune import InitCheckpoint, read_init
from trainers.state import atomic_write_json, partial_dir, settings_differences
from trainers.training import train
from trainers.variants import (
    apply_variant,
    check_phases,
    describe,
    parse_value,
    setting,
)

SWEEP_PHASES = {"pretrain+finetune": ("pretrain", "finetune"), "scratch": ("scratch",)}
SWEEP_FILE = "sweep.json"
CV_VARIANT = "constant velocity"
TABLE_METRICS: tuple[tuple[str, str], ...] = tuple((m.sweep, m.name) for m in METRICS if m.sweep)
"""(table heading, sweep_results column = the metric's name) of each metric the sweep table shows."""


def parse_vary(texts: list[str]) -> tuple[tuple[str, tuple[Any, ...]], ...]:
    """['history-mask-ratio=0.2,0.5', 'depth=2,4'] -> (('history-mask-ratio', (0.2, 0.5)), ('depth', (2, 4))).

    Loss weights hold commas themselves: separate their values with ';' ('loss-weights=1,1,0.35;1,1,0')."""
    if not texts:
        raise ValueError("give at least one --vary NAME=V1,V2,..., e.g. --vary history-mask-ratio=0.2,0.5,0.8")
    parsed: list[tuple[str, tuple[Any, ...]]] = []
    for text in texts:
        name, sep, values = text.partition("=")
        if not sep or not values.strip():
            raise ValueError(f"--vary {text!r}: write NAME=V1,V2,..., e.g. history-mask-ratio=0.2,0.5")
        spec = setting(name)
        if spec.name in (n for n, _ in parsed):
            raise ValueError(f"--vary {spec.name} is given twice; put all its values in one --vary")
        split_on = TRAINING_SETTING_BY_NAME[spec.name].vary_separator
        items = [v for v in values.split(split_on) if v.strip()]
        typed = tuple(parse_value(spec.name, v) for v in items)
        if len(set(typed)) != len(typed):
            raise ValueError(f"--vary {text!r}: a value is listed twice")
        parsed.append((spec.name, typed))
    return tuple(parsed)


@dataclass(frozen=True)
class SweepConfig:
    """What `fmae experiment sweep` runs: the grid (`vary`), selections, phase, model size, recipes."""
    db: Database  # a Path is accepted and turned into one
    out: Path
    vary: tuple[tuple[str, tuple[Any, ...]], ...]  # parse_vary's result
    train: ScenarioSelection
    val: ScenarioSelection
    phase: str = "pretrain+finetune"
    size: str = "small"
    pretrain: Recipe = field(default_factory=Recipe)
    finetune: Recipe = field(default_factory=Recipe)
    scratch: Recipe = field(default_factory=Recipe)
    drop_path: float = sizes.PAPER_DROP_PATH
    seed: int = 0
    workers: int = 0
    bf16: bool = False
    device: str | None = None
    name: str | None = None
    predict_batch_size: int = 32

    def __post_init__(self) -> None:
        if not isinstance(self.db, Database):
            object.__setattr__(self, "db", Database(self.db))
        if self.phase not in SWEEP_PHASES:
            raise ValueError(f"--phase {self.phase!r}: choose one of {', '.join(SWEEP_PHASES)}")
        sizes.encoder_config(self.size)  # ValueError for an unknown size
        check_phases([name for name, _ in self.vary], SWEEP_PHASES[self.phase])
        for values in self.variants():  # every combination must make valid models
            self.models(values)

    @property
    def sweep_name(self) -> str:
        """The sweep's name: `name`, else the output folder's name."""
        return self.name or self.out.name

    def variants(self) -> list[dict[str, Any]]:
        """Every combination of the `vary` values, as {setting: value} dicts in grid order."""
        names = [name for name, _ in self.vary]
        return [dict(zip(names, combo)) for combo in itertools.product(*(values for _, values in self.vary))]

    def models(self, values: dict[str, Any]):
        """The first model of a variant: its pre-training model, or its scratch model."""
        if self.phase == "scratch":
            return apply_variant(sizes.forecast_config(self.size, self.drop_path), values, "scratch")
        return apply_variant(sizes.pretrain_config(self.size, self.drop_path), values, "pretrain")

    def key(self) -> dict[str, Any]:
        """What a continued sweep must share with the one it continues (JSON form)."""
        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        for transient in ("db", "out", "workers", "device", "predict_batch_size"):
            values.pop(transient)
        for unused in {"pretrain", "finetune", "scratch"} - set(SWEEP_PHASES[self.phase]):
            values.pop(unused)  # the recipes of phases this sweep does not run
        values["vary"] = [[name, list(vals)] for name, vals in self.vary]
        values = {k: dataclasses.asdict(v) if dataclasses.is_dataclass(v) else v for k, v in values.items()}
        values["sweep_name"] = self.sweep_name
        return json.loads(json.dumps(values))


def _open_sweep_folder(config: SweepConfig) -> None:
    """Create OUT with its sweep.json, or check that the existing one is this sweep's."""
    path = config.out / SWEEP_FILE
    key = config.key()
    if config.out.exists():
        if not path.exists():
            raise FmaeError(f"{config.out}: exists and is not a sweep folder (no {SWEEP_FILE}); pass another --out")
        try:
            saved = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise FmaeError(f"{path}: cannot read the sweep's settings ({exc}); restore it or pass another --out") \
                from None
        differ = settings_differences(saved, key)
        if differ:
            raise FmaeError(f"{config.out}: continuing a sweep needs its settings; these differ: {'; '.join(differ)}. "
                            "Pass another --out for a new sweep")
        return
    config.out.mkdir(parents=True)
    atomic_write_json(key, path)


def _finished_variants(config: SweepConfig) -> dict[int, dict[str, Any]]:
    with config.db.reader() as con:
        cur = con.execute("select * from sweep_results where sweep = ? order by variant_index", [config.sweep_name])
        names = [d[0] for d in cur.description]
        return {row[1]: dict(zip(names, row)) for row in cur.fetchall()}


def _store_row(config: SweepConfig, row: dict[str, Any]) -> None:
    columns = list(row)
    with config.db.writer() as con, transaction(con):
        con.execute("delete from sweep_results where sweep = ? and variant_index = ?",
                    [config.sweep_name, row["variant_index"]])
        con.execute(f"insert into sweep_results ({', '.join(columns)}, finished_at) values "
                    f"({', '.join('?' for _ in columns)}, current_timestamp)", [row[c] for c in columns])


def _score(config: SweepConfig, run: str) -> dict[str, Any]:
    with config.db.reader() as con:
        [metrics] = compute_metrics(con, [run]).to_pylist()
    return {"num_scenarios": metrics["count"], **{name: metrics[name] for _, name in TABLE_METRICS}}


def _predict(config: SweepConfig, run: str, console: Console, checkpoint: Path | None = None) -> None:
    val = config.val
    predict_run(config.db, run, checkpoint=checkpoint, cv=checkpoint is None, split=val.split, cities=val.cities,
                where=val.where, batch_size=config.predict_batch_size, console=console)


def _train_phase(config: SweepConfig, index: int, phase: str, model, recipe: Recipe, console: Console,
                 init: InitCheckpoint | None = None) -> tuple[Path, int, float]:
    """One run of a variant, trained, continued or (finished before) taken as it is: its folder, its
    epochs and the seconds spent on it in this call. ``init``: fine-tuning's checkpoint, read once."""
    out = config.out / f"{index:02d}" / phase
    run_name = f"{config.sweep_name}-{index:02d}-{phase}"
    if out.exists():
        console.print(f"{phase}: {escape(str(out))} is finished; not trained again", highlight=False)
        return out, *_finished_run(config, run_name)
    work = partial_dir(out)
    if work.exists() and not (work / "state.pt").exists():
        shutil.rmtree(work)  # stopped before its first epoch committed: nothing to keep
    try:
        run_config = TrainConfig(
            phase=phase, db=config.db, out=out, model=model, train=config.train, val=config.val, recipe=recipe,
            init=init.path if init else None, name=run_name, seed=config.seed, workers=config.workers,
            bf16=config.bf16, device=config.device, init_checkpoint=init,
        )
    except ValueError as exc:
        raise FmaeError(f"variant {index:02d} ({phase}): {exc}") from None
    start = time.perf_counter()
    result = train(run_config, resume=True, console=console)
    return result.out, result.epochs_completed, time.perf_counter() - start


def _finished_run(config: SweepConfig, run_name: str) -> tuple[int, float]:
    """Epochs and wall-clock seconds of a run finished by an earlier call, from train_runs."""
    with config.db.reader() as con:
        found = con.execute("select epochs_completed, epoch(finished_at - started_at) from train_runs where name = ?",
                            [run_name]).fetchone()
    if found is None or found[0] is None:
        raise FmaeError(f"{config.out}: the finished run {run_name} has no train_runs row in {config.db}; delete its "
                        "folder to train it again")
    return int(found[0]), float(found[1] or 0.0)


def _run_variant(config: SweepConfig, index: int, values: dict[str, Any], console: Console) -> dict[str, Any]:
    model = config.models(values)
    row: dict[str, Any] = {"sweep": config.sweep_name, "variant_index": index, "variant": describe(values),
                           "settings": json.dumps({k: list(v) if isinstance(v, tuple) else v
                                                   for k, v in values.items()}),
                           "phase": config.phase, "prediction_run": f"{config.sweep_name}-{index:02d}"}
    if config.phase == "scratch":
        out, epochs, seconds = _train_phase(config, index, "scratch", model, config.scratch, console)
        row.update(pretrain_run=None, forecast_run=f"{config.sweep_name}-{index:02d}-scratch", epochs=str(epochs))
    else:
        pre_out, pre_epochs, pre_s = _train_phase(config, index, "pretrain", model, config.pretrain, console)
        init = read_init(pre_out / "last.ckpt", config.drop_path)
        forecast = apply_variant(init.model_config, values, "finetune")
        out, epochs, fine_s = _train_phase(config, index, "finetune", forecast, config.finetune, console, init=init)
        seconds = pre_s + fine_s
        row.update(pretrain_run=f"{config.sweep_name}-{index:02d}-pretrain",
                   forecast_run=f"{config.sweep_name}-{index:02d}-finetune", epochs=f"{pre_epochs} + {epochs}")
    checkpoint = out / "last.ckpt"
    _predict(config, row["prediction_run"], console, checkpoint)
    row.update(checkpoint=str(checkpoint.resolve()), train_s=seconds, **_score(config, row["prediction_run"]))
    return row


def sweep(config: SweepConfig, console: Console | None = None) -> list[dict[str, Any]]:
    """Run (or continue) the sweep; progress on ``console`` (default stderr). Returns the table's rows
    (``sweep_results``, constant velocity first); ``results_table(rows, config)`` shows them."""
    console = console or Console(stderr=True)
    config.db.require()
    with config.db.writer():
        pass  # brings the schema up to date (sweep_results) before anything reads it
    _open_sweep_folder(config)
    finished = _finished_variants(config)
    variants = config.variants()
    done = [i for i in range(1, len(variants) + 1) if i in finished]
    if done:
        console.print(f"continuing sweep {escape(config.sweep_name)}: {len(done)} of {len(variants)} variants "
                      f"finished before", highlight=False)
    if 0 not in finished:
        console.rule("constant velocity")
        _predict(config, f"{config.sweep_name}-cv", console)
        _store_row(config, {"sweep": config.sweep_name, "variant_index": 0, "variant": CV_VARIANT, "settings": "{}",
                            "phase": "cv", "prediction_run": f"{config.sweep_name}-cv", "epochs": "0",
                            "train_s": 0.0, **_score(config, f"{config.sweep_name}-cv")})
    for index, values in enumerate(variants, start=1):
        if index in finished:
            continue
        console.rule(escape(f"variant {index}/{len(variants)}: {describe(values)}"))
        try:
            row = _run_variant(config, index, values, console)
        except BaseException:
            console.print(f"[yellow]sweep stopped[/] in variant {index}: finished variants are kept (sweep_results, "
                          f"{escape(str(config.out))}); run the same command again to continue", highlight=False,
                          soft_wrap=True)
            raise
        _store_row(config, row)
    rows = list(_finished_variants(config).values())
    return [r for r in rows if r["variant_index"] <= len(variants)]


def results_table(rows: list[dict[str, Any]], config: SweepConfig) -> Table:
    """The results as a rich Table: a row per variant (the constant-velocity baseline first), metrics, epochs, time."""
    names = [name for name, _ in config.vary]
    table = Table(title=escape(f"sweep {config.sweep_name} ({config.phase}, {config.size} model; validation: "
                               f"{config.val.describe()})"))
    for name in names:
        table.add_column(name, no_wrap=True)
    for label, _ in TABLE_METRICS:
        table.add_column(label, justify="right")
    table.add_column("epochs", justify="right")
    table.add_column("time", justify="right")
    for row in rows:
        settings = json.loads(row["settings"]) if isinstance(row["settings"], str) else row["settings"]
        if row["variant_index"] == 0:
            cells = [CV_VARIANT] + ["" for _ in names[1:]]
        else:
            cells = [describe({n: settings[n]}).split("=", 1)[1] for n in names]
        metrics = ["-" if row[col] is None else f"{row[col]:.3f}" for _, col in TABLE_METRICS]
        table.add_row(*(Text(c) for c in cells), *metrics, str(row["epochs"]), f"{row['train_s']:.0f} s" if row["train_s"] else "-")
    return table
