"""Datasets for the ingest tests that need more than one reader chunk."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[2]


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
    write_synthetic_dataset(root, 240, seed=6)
    return root


def start_fmae(*args: str) -> subprocess.Popen:
    """`fmae ARGS...` as a subprocess of this checkout, its output piped (text)."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO_ROOT), os.environ.get("PYTHONPATH", "")]))
    return subprocess.Popen([sys.executable, "-m", "fmae_eval", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, cwd=REPO_ROOT)


def message_lines(stderr: str) -> list[str]:
    """stderr without the progress bar's lines."""
    return [line for line in stderr.splitlines() if line.strip() and "scenarios/s" not in line]
