"""A database from before the metric renaming keeps its history, under the leaderboard's names."""

from __future__ import annotations

import shutil
from pathlib import Path

import duckdb

from fmae_eval.db import apply_schema
from fmae_eval.metrics import DISPLACEMENT_METRIC_COLUMNS
from fmae_eval.paths import schemas_dir


def test_old_train_epochs_columns_are_renamed_and_keep_their_values(tmp_path: Path) -> None:
    old = tmp_path / "schemas"
    old.mkdir()
    for name in ("010_train_runs.sql", "011_train_epochs.sql"):
        shutil.copy(schemas_dir() / name, old / name)
    con = duckdb.connect(str(tmp_path / "old.duckdb"))
    try:
        apply_schema(con, old)
        con.execute("insert into train_runs (name, phase, status, config, run_dir, num_train_scenarios, "
                    "num_val_scenarios, world_size, device, started_at, best_metric_name) values "
                    "('r', 'scratch', 'finished', '{}', 'runs/r', 1, 1, 1, 'cpu', now(), 'min_fde_6')")
        con.execute("insert into train_epochs values ('r', 0, 1e-3, 1.0, map(), 1.0, map(), "
                    "1.0, 2.0, 0.0, 0.5, 1.5, 1.0, 10.0, 1.0, 0.1, true, now())")
        assert 12 in apply_schema(con)
        columns = [r[0] for r in con.execute("describe train_epochs").fetchall()]
        assert [c for c in columns if c in DISPLACEMENT_METRIC_COLUMNS] == list(DISPLACEMENT_METRIC_COLUMNS)
        assert con.execute(f"select {', '.join(DISPLACEMENT_METRIC_COLUMNS)} from train_epochs").fetchall() == [
            (1.0, 2.0, 0.0, 0.5, 1.5, 1.0)
        ]
        assert con.execute("select best_metric_name from train_runs").fetchall() == [("minFDE6",)]
    finally:
        con.close()
