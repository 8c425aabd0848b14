"""Datasets for the ingest tests that need more than one reader chunk."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def two_chunks(synthetic_datasets) -> Path:
    """A folder of 2 * READ_CHUNK synthetic scenarios (copy it before changing it)."""
    from fmae_eval.sources.av2.readers import READ_CHUNK

    return synthetic_datasets(flat=(2 * READ_CHUNK, 5))


@pytest.fixture(scope="session")
def long_run(synthetic_datasets) -> Path:
    """Enough scenarios that an ingest with --workers 2 runs for a second or more (read only)."""
    return synthetic_datasets(flat=(240, 6))
