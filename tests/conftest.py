"""Shared fixtures: the real AV2 data (found through FMAE_SHARED_DATA only) and synthetic datasets.

Every test that needs real data asks for `shared_data` (or `real_scenario_dir`, `real_map_files`),
which skip with the reason when the folder is absent; every test that needs synthetic AV2 files
asks for `synthetic_datasets` (or `synth_dataset`, the small default), which writes each distinct
dataset once per session. Helpers that are not fixtures live in the helpers modules.
"""

from __future__ import annotations

import os
import shutil
import signal
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from tests.costs import read_costly
from tests.helpers import REAL_SCENARIO_ID


@pytest.fixture(scope="session", autouse=True)
def ctrl_c_reaches_the_tests() -> Iterator[None]:
    """SIGINT with Python's usual handler (KeyboardInterrupt) for the session, as a terminal's foreground
    command has it. The tests of Ctrl-C send SIGINT to their own process; a shell's background job (`pytest
    ... &`, `make test-fast &` from a script, nohup) starts Python, and every xdist worker it spawns, with
    SIGINT ignored, which fmae rightly keeps ignored (fmae_eval/stopping.py), so those tests saw no signal
    and failed ("DID NOT RAISE") whenever the suite was started that way."""
    changed = threading.current_thread() is threading.main_thread() and signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    if changed:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    if changed:
        signal.signal(signal.SIGINT, signal.SIG_IGN)


def _shared_data() -> Path | None:
    value = os.environ.get("FMAE_SHARED_DATA")
    if not value:
        return None
    path = Path(value)
    return path if (path / "av2").is_dir() else None


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The real Argoverse 2 data folder; tests using it skip when FMAE_SHARED_DATA is unset or absent."""
    path = _shared_data()
    if path is None:
        pytest.skip(
            "real AV2 data not found: set FMAE_SHARED_DATA to the folder holding av2/ "
            "(make test sets it to ../shared/data)"
        )
    return path


@pytest.fixture(scope="session")
def real_scenario_dir(shared_data: Path) -> Path:
    return shared_data / "av2" / "forecasting" / REAL_SCENARIO_ID


@pytest.fixture(scope="session")
def real_map_files(shared_data: Path) -> list[Path]:
    """The two real Pittsburgh maps (log_map_archive JSON, no tracks)."""
    files = sorted((shared_data / "av2" / "maps").glob("log_map_archive_*.json"))
    if not files:
        pytest.skip(f"no real AV2 map under {shared_data / 'av2' / 'maps'}")
    return files


@pytest.fixture(scope="session")
def synthetic_datasets(tmp_path_factory: pytest.TempPathFactory) -> Callable[..., Path]:
    """`make(train=(count, seed), val=(count, seed), ...)`: an AV2-layout root with one folder per
    split; `make(flat=(count, seed))`: one folder of scenarios. Each distinct request is written
    once per session; treat it as read-only (copy it before changing files)."""
    from fmae_eval.synth import write_synthetic_dataset

    made: dict[tuple, Path] = {}

    def make(**splits: tuple[int, int]) -> Path:
        key = tuple(sorted(splits.items()))
        if key not in made:
            root = tmp_path_factory.mktemp("synth_" + "_".join(f"{name}{n}" for name, (n, _) in key))
            for name, (count, seed) in key:
                write_synthetic_dataset(root if name == "flat" else root / name, count, seed=seed)
            made[key] = root
        return made[key]

    return make


@pytest.fixture(scope="session")
def synth_dataset(synthetic_datasets: Callable[..., Path]) -> Path:
    """The small default: train/ (6 scenarios) and val/ (2)."""
    return synthetic_datasets(train=(6, 11), val=(2, 12))


@pytest.fixture
def scenario_copy(synth_dataset: Path, tmp_path: Path):
    """Copies the first synthetic training scenario into a fresh folder; returns (dir, scenario_id)."""

    def make(dest_name: str = "case") -> tuple[Path, str]:
        source = sorted((synth_dataset / "train").iterdir())[0]
        dest = tmp_path / dest_name / source.name
        shutil.copytree(source, dest)
        return dest, source.name

    return make


def _cpu_seconds() -> float:
    """This process's CPU time plus that of its finished children (the `fmae` subprocesses)."""
    import resource

    own = resource.getrusage(resource.RUSAGE_SELF)
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None):
    """With FMAE_TEST_CPU_LOG=FILE, appends each test's CPU seconds (setup, call and teardown, its
    subprocesses included) and its id to FILE: a ranking of what the suite costs that the machine's
    load does not distort, as wall-clock durations are (`make test-fast` and its 3-minute goal)."""
    log = os.environ.get("FMAE_TEST_CPU_LOG")
    start = _cpu_seconds() if log else 0.0
    yield
    if log:
        with open(log, "a", encoding="utf-8") as out:
            out.write(f"{_cpu_seconds() - start:.3f}\t{item.nodeid}\n")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """The tests listed in tests/costly.txt (the most CPU, tests/costs.py) are marked slow."""
    listed = read_costly()
    for item in items:
        if item.nodeid in listed:
            item.add_marker(pytest.mark.slow)
