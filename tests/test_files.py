"""fmae_eval/files.py: inputs read only as regular files of a bounded size, DuckDB files told by their
header, and the leftovers of dead writers removed by the next writer (issue 22, items 12, 5 and 13)."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import duckdb
import pytest

from fmae_eval.files import (
    UnreadableFile,
    atomic_write,
    check_regular,
    is_duckdb_file,
    open_regular,
    owned_prefix,
    read_regular,
    remove_orphans,
)
from tests.helpers import REPO_ROOT


def _dead_pid() -> int:
    return max(int(p.name) for p in Path("/proc").glob("[0-9]*")) + 10_000  # beyond any live pid


@pytest.fixture
def fifo(tmp_path: Path) -> Path:
    path = tmp_path / "pipe.json"
    os.mkfifo(path)
    return path


def _in_subprocess(code: str, timeout_s: float = 30.0) -> subprocess.CompletedProcess:
    """`code` run by this checkout's Python; a hang (a FIFO opened for reading, say) fails the test."""
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT))
    try:
        return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True,
                              timeout=timeout_s, env=env, cwd=REPO_ROOT)
    except subprocess.TimeoutExpired:
        pytest.fail(f"still running after {timeout_s} s (hung): {code}")


def test_a_fifo_is_refused_without_blocking(fifo: Path) -> None:
    done = _in_subprocess(f"""
        from fmae_eval.files import UnreadableFile, open_regular, read_regular
        for read in (lambda: open_regular({str(fifo)!r}), lambda: read_regular({str(fifo)!r}, 100)):
            try:
                read()
            except UnreadableFile as exc:
                print(exc)
        """)
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert len(lines) == 2 and all(str(fifo) in line and "a FIFO" in line and "not a regular file" in line
                                   for line in lines), lines


@pytest.mark.parametrize("device", ["/dev/zero", "/dev/null"])
def test_a_device_behind_a_link_is_refused(tmp_path: Path, device: str) -> None:
    link = tmp_path / "log_map_archive_x.json"
    link.symlink_to(device)
    with pytest.raises(UnreadableFile, match="character device, not a regular file"):
        check_regular(link)
    with pytest.raises(UnreadableFile):
        read_regular(link, 1 << 20)


def test_a_folder_is_refused_and_a_missing_file_is_the_usual_oserror(tmp_path: Path) -> None:
    with pytest.raises(UnreadableFile, match="a folder, not a regular file"):
        read_regular(tmp_path, 10)
    with pytest.raises(FileNotFoundError):
        read_regular(tmp_path / "absent", 10)


def test_sizes_over_the_limit_are_refused_before_and_while_reading(tmp_path: Path) -> None:
    path = tmp_path / "big.json"
    path.write_bytes(b"x" * 101)
    with pytest.raises(UnreadableFile, match="larger than 100 bytes, the limit for a test file"):
        read_regular(path, 100, "a test file")
    assert read_regular(path, 101) == b"x" * 101
    assert open_regular(path).read() == b"x" * 101
    proc_file = Path("/proc/self/status")  # a regular file whose size the system gives as 0
    if proc_file.exists():
        with pytest.raises(UnreadableFile, match="larger than 10 bytes"):
            read_regular(proc_file, 10)


def test_duckdb_files_are_told_by_their_header(tmp_path: Path, fifo: Path) -> None:
    db = tmp_path / "part-1.parquet"  # the name says nothing
    duckdb.connect(str(db)).close()
    text = tmp_path / "notes.txt"
    text.write_text("DUCK at the start is not enough\n")
    assert is_duckdb_file(db)
    assert not is_duckdb_file(text) and not is_duckdb_file(tmp_path / "absent") and not is_duckdb_file(tmp_path)
    done = _in_subprocess(f"from fmae_eval.files import is_duckdb_file; print(is_duckdb_file({str(fifo)!r}))")
    assert done.stdout.strip() == "False", done.stderr


def test_orphans_of_dead_owners_on_this_host_are_removed(tmp_path: Path) -> None:
    dead, host = _dead_pid(), socket.gethostname()
    mine = tmp_path / f"{owned_prefix('.out.partial-')}abc"
    legacy = tmp_path / f".out.partial-{dead}"  # as fmae named them before the host was in the name
    orphan = tmp_path / f".out.partial-{dead}@{host}+abc"
    elsewhere = tmp_path / f".out.partial-{dead}@another-host.example+abc"
    other = tmp_path / ".out.partial-notes"
    tmp_orphan = tmp_path / f".out.{dead}@{host}+x1_y.tmp"
    for folder in (mine, legacy, orphan, elsewhere, other):
        folder.mkdir()
        (folder / "data_0.parquet").write_bytes(b"x")
    tmp_orphan.write_bytes(b"x")
    assert remove_orphans(tmp_path, ".out.partial-") == sorted([legacy, orphan])
    assert mine.exists() and elsewhere.exists() and other.exists()
    assert remove_orphans(tmp_path, ".out.", ".tmp") == [tmp_orphan]
    assert remove_orphans(tmp_path / "absent", ".out.") == []


def test_atomic_write_names_its_file_after_itself_and_removes_a_dead_writers(tmp_path: Path) -> None:
    out = tmp_path / "metrics.csv"
    dead = tmp_path / f".metrics.csv.{_dead_pid()}@{socket.gethostname()}+k1ll3d.tmp"
    dead.write_bytes(b"half")
    alive = tmp_path / f"{owned_prefix('.metrics.csv.')}w0rk.tmp"
    alive.write_bytes(b"someone writing")
    seen = []
    atomic_write(out, lambda tmp: (seen.append(Path(tmp).name), Path(tmp).write_text("a\n")))
    assert out.read_text() == "a\n"
    assert seen[0].startswith(owned_prefix(".metrics.csv.")) and seen[0].endswith(".tmp")
    assert not dead.exists() and alive.exists()
