"""The run's history in DuckDB: ``train_runs`` (one row per run) and ``train_epochs``.

Only rank 0 writes, and only with the database opened briefly (one write
connection per epoch, closed at once): training reads its features into memory
at the start, so no process of the run holds the file meanwhile. If another
process holds it, a write is retried for a while; epochs that still cannot be
written stay buffered and go with the next write. The run folder's ``state.pt``
keeps every committed epoch's row as well, so a run that stops before its rows
reach the database (a lock held to the end, a crash) writes them on ``--resume``.

A run name is one run at a time: a row marked running is taken over only by a
``--resume`` of the same run folder, or once the process recorded as its holder
is gone.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import duckdb

from fmae_eval.database.db import Database, DatabaseLockedError
from fmae_eval.database.holders import holder_gone, this_holder
from fmae_eval.database.transaction import transaction
from fmae_eval.errors import FmaeError
from fmae_eval.metrics import DISPLACEMENT_METRIC_COLUMNS

LOCK_RETRY_S = 30.0  # how long one write waits for another process to release the database
FINAL_LOCK_RETRY_S = 120.0  # the run's last write (its buffered epochs and its finished row)
RETRY_PAUSE_S = 0.5

_RUN_COLUMNS = (
    "name", "phase", "status", "config", "run_dir", "init_checkpoint", "init_format", "transfer_loaded",
    "transfer_left_at_init", "transfer_ignored", "num_train_scenarios", "num_val_scenarios", "world_size",
    "device", "feature_version", "started_at",
)


class RunNameTakenError(FmaeError):
    """Another live training records its history under the same run name."""


def _with_write_connection(db: Database, work: Callable[[duckdb.DuckDBPyConnection], None], wait_s: float) -> None:
    """``work`` in one transaction of a write connection, waiting up to ``wait_s`` for a lock held elsewhere."""
    deadline = time.monotonic() + wait_s
    while True:
        try:
            con = db.connect(read_only=False)
        except DatabaseLockedError:
            if time.monotonic() > deadline:
                raise
            time.sleep(RETRY_PAUSE_S)
            continue
        try:
            with transaction(con):
                work(con)
        finally:
            con.close()
        return


@dataclass
class History:
    """Rank 0's writer for one run. ``start`` before the first epoch, ``epoch`` after each, then ``finish``."""

    db: Database
    name: str
    pending: list[list[Any]] = field(default_factory=list)
    started: bool = False  # this writer inserted or took over the run's row

    def __post_init__(self) -> None:
        if not isinstance(self.db, Database):
            self.db = Database(self.db)

    def start(self, run: dict[str, Any], resume_from_epoch: int | None,
              committed: Sequence[dict[str, Any]] | None = None) -> str | None:
        """Insert (or, resuming, update) the run's row; drop epoch rows the resumed run will redo.

        ``committed``: resuming, the rows of the epochs the run folder holds (from its state); those
        the database lacks are written. Returns the run folder of an abandoned run of the same name
        whose row this one replaced, else None. Raises `RunNameTakenError` when a live process
        trains under this name.
        """
        values = [run.get(c) for c in _RUN_COLUMNS[4:-1]]
        holder = list(this_holder())  # rank 0, which writes the history
        replaced: list[str] = []

        def write(con: duckdb.DuckDBPyConnection) -> None:
            present = con.execute("select status, run_dir, holder_pid, holder_host from train_runs where name = ?",
                                  [self.name]).fetchall()
            if present and present[0][0] == "finished":
                raise FmaeError(
                    f"{self.db}: a finished run named {self.name!r} is already recorded in train_runs; pass another "
                    f"--name, or delete it (delete from train_epochs where run_name = '{self.name}'; "
                    f"delete from train_runs where name = '{self.name}')"
                )
            if present:
                _, other_dir, pid, host = present[0]
                same_folder = resume_from_epoch is not None and other_dir == run["run_dir"]
                if not same_folder:
                    self._refuse_if_held(other_dir, pid, host, resume_from_epoch is not None)
                    # a run of this name that died: its rows give way to this run's
                    con.execute("delete from train_epochs where run_name = ?", [self.name])
                    con.execute("delete from train_runs where name = ?", [self.name])
                    if other_dir != run["run_dir"]:
                        replaced.append(other_dir)
                    present = []
            if present:
                con.execute(
                    "update train_runs set status = 'running', config = ?, run_dir = ?, init_checkpoint = ?, "
                    "init_format = ?, transfer_loaded = ?, transfer_left_at_init = ?, transfer_ignored = ?, "
                    "num_train_scenarios = ?, num_val_scenarios = ?, world_size = ?, device = ?, "
                    "feature_version = ?, finished_at = null, holder_pid = ?, holder_host = ? where name = ?",
                    [run["config"], *values, *holder, self.name],
                )
                con.execute("delete from train_epochs where run_name = ? and epoch >= ?",
                            [self.name, resume_from_epoch])
            else:
                con.execute(
                    f"insert into train_runs ({', '.join(_RUN_COLUMNS)}, holder_pid, holder_host) values "
                    f"(?, ?, 'running', ?, {', '.join('?' * len(values))}, current_timestamp, ?, ?)",
                    [self.name, run["phase"], run["config"], *values, *holder],
                )
            if committed:
                recorded = {r[0] for r in con.execute("select epoch from train_epochs where run_name = ?",
                                                      [self.name]).fetchall()}
                for row in sorted(committed, key=lambda r: r["epoch"]):
                    if row["epoch"] not in recorded and (resume_from_epoch is None or row["epoch"] < resume_from_epoch):
                        _insert_epoch(con, epoch_values(self.name, row))

        _with_write_connection(self.db, write, LOCK_RETRY_S)
        self.started = True
        return replaced[0] if replaced else None

    def _refuse_if_held(self, other_dir: str, pid: int | None, host: str | None, resuming: bool) -> None:
        if holder_gone(pid, host) or (pid, host) == this_holder():  # this process's earlier training has ended
            return
        if resuming:
            advice = "wait for it to finish or stop it, then resume"
        else:
            advice = "pass --name to record this run under another name"
        raise RunNameTakenError(
            f"{self.db}: a training named {self.name!r} is running (PID {pid} on {host}, run folder {other_dir}); "
            f"{advice}")

    def epoch(self, row: dict[str, Any]) -> bool:
        """Record one epoch; returns False if the database stayed busy (the row stays buffered)."""
        self.pending.append(epoch_values(self.name, row))
        try:
            self._flush(LOCK_RETRY_S)
        except DatabaseLockedError:
            return False
        return True

    def finish(self, run: dict[str, Any]) -> None:
        """Mark the run finished with its final checkpoint paths; buffered epochs go first.

        Raises `DatabaseLockedError` if another process holds the database throughout
        ``FINAL_LOCK_RETRY_S``; the run stays recorded as running, its epochs buffered.
        """

        def write(con: duckdb.DuckDBPyConnection) -> None:
            con.execute(
                "update train_runs set status = 'finished', finished_at = current_timestamp, run_dir = ?, "
                "last_checkpoint = ?, best_checkpoint = ?, best_epoch = ?, best_metric_name = ?, best_metric = ?, "
                "epochs_completed = ?, stop_reason = ? where name = ?",
                [run["run_dir"], run["last_checkpoint"], run["best_checkpoint"], run["best_epoch"],
                 run["best_metric_name"], run["best_metric"], run["epochs_completed"], run["stop_reason"], self.name],
            )

        self._flush(FINAL_LOCK_RETRY_S, then=write)

    def discard(self) -> None:
        """Remove every trace of the run (a fresh run that failed before its first epoch committed)."""
        self.pending.clear()
        if not self.started:
            return

        def write(con: duckdb.DuckDBPyConnection) -> None:
            con.execute("delete from train_epochs where run_name = ?", [self.name])
            con.execute("delete from train_runs where name = ?", [self.name])

        _with_write_connection(self.db, write, LOCK_RETRY_S)

    def _flush(self, wait_s: float, then: Callable[[duckdb.DuckDBPyConnection], None] | None = None) -> None:
        rows = list(self.pending)

        def write(con: duckdb.DuckDBPyConnection) -> None:
            for values in rows:
                _insert_epoch(con, values)
            if then is not None:
                then(con)

        _with_write_connection(self.db, write, wait_s)
        self.pending.clear()


def plain_epoch_row(row: dict[str, Any]) -> dict[str, Any]:
    """An epoch's row with plain Python values (it is stored in ``state.pt`` and read back weights-only)."""
    return {
        "epoch": int(row["epoch"]), "lr": float(row["lr"]),
        "train": {k: float(v) for k, v in row["train"].items()},
        "val": {k: float(v) for k, v in row["val"].items()},
        "scenarios_per_s": float(row["scenarios_per_s"]), "wall_s": float(row["wall_s"]),
        "data_wait_share": float(row["data_wait_share"]), "is_best": bool(row["is_best"]),
    }


def epoch_values(name: str, row: dict[str, Any]) -> list[Any]:
    """The ``train_epochs`` values of one epoch's row, in `_insert_epoch`'s order."""
    train_terms = {k: v for k, v in row["train"].items() if k != "loss"}
    val = dict(row["val"])
    val_loss = val.pop("val_loss")
    metrics = [val.pop(m, None) for m in DISPLACEMENT_METRIC_COLUMNS]
    val_terms = {k.removeprefix("val_"): v for k, v in val.items()}
    return [
        name, row["epoch"], row["lr"], row["train"]["loss"], list(train_terms), list(train_terms.values()),
        val_loss, list(val_terms), list(val_terms.values()), *metrics, row["scenarios_per_s"], row["wall_s"],
        row["data_wait_share"], row["is_best"],
    ]


def _insert_epoch(con: duckdb.DuckDBPyConnection, values: list[Any]) -> None:
    run_name, epoch = values[0], values[1]
    con.execute("delete from train_epochs where run_name = ? and epoch = ?", [run_name, epoch])
    metrics = DISPLACEMENT_METRIC_COLUMNS
    con.execute(
        "insert into train_epochs (run_name, epoch, lr, train_loss, train_terms, val_loss, val_terms, "
        f"{', '.join(metrics)}, scenarios_per_s, wall_s, data_wait_share, is_best, recorded_at) values "
        "(?, ?, ?, ?, map(?::varchar[], ?::double[]), ?, map(?::varchar[], ?::double[]), "
        f"{', '.join('?' * len(metrics))}, ?, ?, ?, ?, current_timestamp)",
        values,
    )
    if values[-1]:  # a new best: earlier epochs are no longer it
        con.execute("update train_epochs set is_best = false where run_name = ? and epoch != ?", [run_name, epoch])
