"""A small synthetic database with cached features, built once per session and copied per test."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from tests.helpers import ingest_into
from tests.trainers.helpers import NUM_TRAIN, NUM_VAL


@pytest.fixture(scope="session")
def synth_root(synthetic_datasets) -> Path:
    return synthetic_datasets(train=(NUM_TRAIN, 21), val=(NUM_VAL, 22))


@pytest.fixture(scope="session")
def _feature_db_template(synth_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return ingest_into(tmp_path_factory.mktemp("trainer_db") / "fmae.duckdb", synth_root, features=True)


@pytest.fixture
def feature_db(_feature_db_template: Path, tmp_path: Path) -> Path:
    """A fresh copy of the synthetic database: 8 train and 3 val scenarios, features built."""
    db = tmp_path / "fmae.duckdb"
    shutil.copyfile(_feature_db_template, db)
    return db
