"""A database from before the metric renaming keeps its history, under the leaderboard's names."""

from __future__ import annotations

from pathlib import Path

import duckdb

from fmae_eval import sql
from fmae_eval.database.schema import apply_schema
from fmae_eval.metrics import DISPLACEMENT_METRIC_COLUMNS


def test_old_train_epochs_columns_are_renamed_and_keep_their_values(tmp_path: Path) -> None:
    con = duckdb.connect(str(tmp_path / "old.duckdb"))
    try:
        # what an fmae from before migration 12 left: the training tables as they were created
        for migration in sql.migrations():
            if migration.name in ("train_runs", "train_epochs"):
                con.execute(migration.text)
        con.execute("insert into train_runs (name, phase, status, config, run_dir, num_train_scenarios, "
                    "num_val_scenarios, world_size, device, started_at, best_metric_name) values "
                    "('r', 'scratch', 'finished', '{}', 'runs/r', 1, 1, 1, 'cpu', now(), 'min_fde_6')")
        con.execute("insert into train_epochs (run_name, epoch, lr, train_loss, train_terms, val_loss, val_terms, "
                    "min_ade_1, min_fde_1, mr_1, min_ade_6, min_fde_6, mr_6, scenarios_per_s, wall_s, "
                    "data_wait_share, is_best, recorded_at) values ('r', 0, 1e-3, 1.0, map(), 1.0, map(), "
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
