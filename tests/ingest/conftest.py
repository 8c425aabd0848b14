"""Datasets for the ingest tests that need more than one reader chunk."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def two_chunks(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder of 2 * READ_CHUNK synthetic scenarios (copy it before changing it)."""
    from fmae_eval.ingest.run import READ_CHUNK
    from fmae_eval.synth import write_synthetic_dataset

    root = tmp_path_factory.mktemp("two_chunks") / "data"
    write_synthetic_dataset(root, 2 * READ_CHUNK, seed=5)
    return root


@pytest.fixture(scope="session")
def long_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Enough scenarios that an ingest with --workers 2 runs for a second or more (read only)."""
    from fmae_eval.synth import write_synthetic_dataset

    root = tmp_path_factory.mktemp("long_run") / "data"
    write_synthetic_dataset(root, 400, seed=6)
    return root
