"""Databases for the MCAP export tests (the helpers that build them are in tests/mcap/helpers.py)."""

from __future__ import annotations

from pathlib import Path

import pytest

from fmae_eval.database.db import connect
from tests.mcap.helpers import ingest


@pytest.fixture(scope="module")
def real_db(real_scenario_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return ingest([real_scenario_dir], tmp_path_factory.mktemp("real") / "fmae.duckdb", split="val")


@pytest.fixture(scope="module")
def synth_db(synth_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The synthetic dataset, its cities made one (a log is in one city; synth draws them at random)."""
    db = ingest([synth_dataset], tmp_path_factory.mktemp("synth") / "fmae.duckdb")
    con = connect(db)
    try:
        con.execute("update scenarios set city = 'pittsburgh'")
    finally:
        con.close()
    return db
