"""Databases for the feature tests: the real scenario and the synthetic dataset, ingested once."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.helpers import ingest_into


@pytest.fixture(scope="session")
def real_db(real_scenario_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A database holding only the real AV2 scenario (split 'val')."""
    return ingest_into(tmp_path_factory.mktemp("features_real") / "real.duckdb", real_scenario_dir, split="val")


@pytest.fixture(scope="session")
def synth_db(synth_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A database holding the 8 synthetic scenarios (train 6, val 2)."""
    return ingest_into(tmp_path_factory.mktemp("features_synth") / "synth.duckdb", synth_dataset)
