"""The same files give the same tables, features and forecasts, in the same order (docs/training.md
"Same inputs, same results"); the training half is tests/trainers/test_determinism.py."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import duckdb
import pytest
import torch

from fmae_eval import api
from fmae_eval.database.db import Database
from fmae_eval.features.cache import build_features
from fmae_eval.ingest.loop import IngestConfig
from fmae_eval.models import save_checkpoint
from fmae_eval.sources.av2.discover import discover_av2
from fmae_eval.sources.av2.ingest import ingest_av2
from tests.helpers import query_rows
from tests.models.helpers import TINY_FORECAST
from trainers.phases import build_model

THREADS = 4  # more than the machine's cores, as the training tests


@pytest.fixture
def threads() -> Iterator[None]:
    before = torch.get_num_threads()
    torch.set_num_threads(THREADS)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _ingest(db: Path, root: Path) -> Path:
    """Ingests `root` with two reader processes and builds the features, in small batches (several
    transactions, several feature batches)."""
    with Database(db).writer() as con:
        summary = ingest_av2(con, discover_av2([root], None), IngestConfig(workers=2, batch_size=5))
        assert summary.failed == 0, summary.failures
        built = build_features(con)
        assert built.failed == 0 and built.built > 0
    return db


def _tables(db: Path) -> dict[str, list[tuple]]:
    """Every table's rows in storage (rowid) order, without their timestamps (when, not what)."""
    con = duckdb.connect(str(db), read_only=True)
    try:
        names = [r[0] for r in con.execute(
            "select table_name from duckdb_tables() where schema_name = 'main' order by 1").fetchall()]
        tables = {}
        for name in names:
            columns = [r[0] for r in con.execute(
                "select column_name from duckdb_columns() where schema_name = 'main' and table_name = ? "
                "and data_type not like 'TIMESTAMP%' order by column_index", [name]).fetchall()]
            listed = ", ".join(f'"{c}"' for c in columns)
            tables[name] = con.execute(f'select {listed} from "{name}" order by rowid').fetchall()
        return tables
    finally:
        con.close()


def test_ingest_and_features_of_the_same_files_are_equal_in_order(synthetic_datasets, tmp_path: Path) -> None:
    root = synthetic_datasets(train=(14, 31), val=(4, 32))
    first = _tables(_ingest(tmp_path / "a.duckdb", root))
    second = _tables(_ingest(tmp_path / "b.duckdb", root))
    assert first.keys() == second.keys()
    assert len(first["scenarios"]) == 18 and len(first["scenario_features"]) == 18
    differ = [name for name in first if first[name] != second[name]]
    assert differ == [], f"tables differ between two ingests of the same files: {differ}"


def test_two_predicts_with_one_checkpoint_are_equal(synthetic_datasets, tmp_path: Path, threads: None) -> None:
    db = _ingest(tmp_path / "fmae.duckdb", synthetic_datasets(train=(14, 31), val=(4, 32)))
    torch.manual_seed(0)
    model = build_model(TINY_FORECAST)
    checkpoint = save_checkpoint(tmp_path / "tiny.ckpt", model, "forecast", model.config, None)
    for run in ("first", "second"):
        api.predict(db, run, checkpoint=checkpoint, batch_size=7)
    forecasts = ("select * exclude (run) from predictions where run = ? "
                 "order by scenario_id, track_id, mode")
    first, second = query_rows(db, forecasts, ["first"]), query_rows(db, forecasts, ["second"])
    assert len(first) == 18 * 6
    assert first == second
