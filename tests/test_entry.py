"""`fmae` and `python -m fmae_eval` end their process without the interpreter's teardown
(`fmae_eval.__main__.run`), and nothing a finished command leaves to the end is lost on the way:
the exit status, buffered output, threads still working, `atexit` functions."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.helpers import REPO_ROOT

ENV = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}  # stdout buffered, as a user's is
ENV["PYTHONPATH"] = os.pathsep.join([str(REPO_ROOT), os.environ.get("PYTHONPATH", "")])

# a process that ends through _leave(code) with work still pending: output in stdout's buffer (a
# pipe: block-buffered), a non-daemon thread that writes a file a moment later, an atexit function
CHILD = """
import atexit, sys, threading, time
from pathlib import Path
from fmae_eval.__main__ import _leave
folder = Path(sys.argv[1])
code = eval(sys.argv[2])
atexit.register(lambda: (folder / "atexit").write_text("ran"))
def late():
    time.sleep(0.3)
    (folder / "thread").write_text("done")
threading.Thread(target=late).start()
sys.stdout.write("buffered, no newline")
_leave(code)
(folder / "after").write_text("_leave returned")
"""


def leave(tmp_path: Path, code: str, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", CHILD, str(tmp_path), code], capture_output=True, text=True,
                          env=ENV, timeout=60, **kwargs)


@pytest.mark.parametrize(("code", "status", "stderr"), [("None", 0, ""), ("0", 0, ""), ("3", 3, ""),
                                                          ("'error: a message'", 1, "error: a message\n")])
def test_status_output_threads_and_atexit_survive(tmp_path: Path, code: str, status: int, stderr: str) -> None:
    done = leave(tmp_path, code)
    assert (done.returncode, done.stderr) == (status, stderr)
    assert done.stdout == "buffered, no newline"
    assert (tmp_path / "thread").read_text() == "done"  # joined, as the interpreter joins them
    assert (tmp_path / "atexit").read_text() == "ran"
    assert not (tmp_path / "after").exists()


def test_a_closed_stdout_pipe_ends_quietly(tmp_path: Path) -> None:
    """`fmae ... | head` where head left early: no "Exception ignored ... BrokenPipeError" (and status
    120) from flushing stdout at the end, as a plain interpreter exit gives."""
    read, write = os.pipe()
    os.close(read)
    try:
        done = subprocess.run([sys.executable, "-c", CHILD, str(tmp_path), "0"], stdout=write,
                              stderr=subprocess.PIPE, text=True, env=ENV, timeout=60)
    finally:
        os.close(write)
    assert (done.returncode, done.stderr) == (0, "")


def _cli(entry: str, *args: str) -> subprocess.CompletedProcess:
    code = f"import sys\nsys.argv = ['fmae', *sys.argv[1:]]\nfrom fmae_eval.__main__ import {entry}\nsys.exit({entry}())"
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, env=ENV,
                          cwd=REPO_ROOT, timeout=120)


@pytest.mark.parametrize("args", [("--version",), ("metrics", "--db", "/nonexistent/fmae.duckdb")])
def test_the_cli_ends_as_it_did(args: tuple[str, ...]) -> None:
    """The same status, stdout and stderr through `run` as through `main` and the interpreter's exit,
    for a command that succeeds and one that fails."""
    fast, plain = _cli("run", *args), _cli("main", *args)
    assert (fast.returncode, fast.stdout, fast.stderr) == (plain.returncode, plain.stdout, plain.stderr)
    assert fast.stdout or fast.stderr


def test_the_console_script_and_module_use_run() -> None:
    from importlib.metadata import entry_points

    scripts = {e.name: e.value for e in entry_points(group="console_scripts")}
    assert scripts.get("fmae") == "fmae_eval.__main__:run"
    assert (REPO_ROOT / "fmae_eval" / "__main__.py").read_text().rstrip().endswith('if __name__ == "__main__":\n    run()')
