"""Faults during training (issue 10): each keeps committed work, says how to continue, and leaves the
database consistent (`assert_consistent`, fmae check's invariants) before and after continuing."""

from __future__ import annotations

import errno
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path

import pytest
from typer.testing import CliRunner

import trainers.history
import trainers.training
from fmae_eval.cli import app
from fmae_eval.database.db import Database
from fmae_eval.errors import FmaeError
from tests.consistency import assert_consistent
from tests.trainers.helpers import rows, tiny_config
from trainers.config import Recipe
from trainers.state import partial_dir
from trainers.training import RunKeptError, train

pytestmark = pytest.mark.slow  # subprocesses (torchrun, kills)

REPO = Path(__file__).resolve().parents[2]
runner = CliRunner()
EPOCH_SQL = "select epoch, train_loss, is_best from train_epochs where run_name = ? order by epoch"


@pytest.fixture
def db(feature_db: Path) -> Path:
    """The synthetic database with its features (consistent, unlike a bare scenarios table)."""
    return feature_db


@contextmanager
def lock_holder(db: Path) -> Iterator[subprocess.Popen]:
    """Another process (a DuckDB shell, a notebook) with the database open until the block ends."""
    code = "import duckdb, sys, time; con = duckdb.connect(sys.argv[1]); print('held', flush=True); time.sleep(600)"
    proc = subprocess.Popen([sys.executable, "-c", code, str(db)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "held"
        yield proc
    finally:
        proc.kill()
        proc.wait()
        proc.stdout.close()


def test_a_lock_held_to_the_end_keeps_the_run_and_resume_records_it(db: Path, tmp_path: Path,
                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(trainers.history, "LOCK_RETRY_S", 0.2)
    monkeypatch.setattr(trainers.history, "FINAL_LOCK_RETRY_S", 0.5)
    out = tmp_path / "runs" / "locked"
    config = tiny_config(db, out, epochs=2)
    with ExitStack() as stack:
        def lock_after_first(epoch: int) -> None:
            if epoch == 0:  # epoch 1's row and the finished row meet a held database
                stack.enter_context(lock_holder(db))

        with pytest.raises(RunKeptError) as failure:
            train(config, on_epoch_end=lock_after_first)
    message = str(failure.value)
    assert "locked by another process" in message
    assert f"the run is kept at {partial_dir(out)} after epoch 2 of 2 (state.pt)" in message
    assert message.endswith("continue it with the same command and --resume") and "\n" not in message
    assert not out.exists() and (partial_dir(out) / "state.pt").exists()
    assert rows(db, "select status from train_runs where name = 'locked'") == [("running",)]
    assert [r[0] for r in rows(db, EPOCH_SQL, ["locked"])] == [0]  # epoch 1 stayed buffered (in state.pt)
    assert_consistent(db)

    resumed = train(config, resume=True)
    assert resumed.epochs_completed == 2 and resumed.history == []
    assert rows(db, "select status, epochs_completed, run_dir from train_runs where name = 'locked'") == [
        ("finished", 2, str(out.resolve()))]
    whole = train(tiny_config(db, tmp_path / "runs" / "whole", epochs=2))
    assert rows(db, EPOCH_SQL, ["locked"]) == rows(db, EPOCH_SQL, ["whole"])
    assert whole.epochs_completed == 2
    assert_consistent(db)


def test_a_run_its_time_budget_stopped_resumes_to_the_same_end(db: Path, tmp_path: Path,
                                                               monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(trainers.history, "FINAL_LOCK_RETRY_S", 0.3)
    out = tmp_path / "budget"
    config = tiny_config(db, out, epochs=5, recipe=Recipe(epochs=5, batch_size=8, warmup_epochs=1, time_budget_s=0.0))
    with ExitStack() as stack:
        with pytest.raises(RunKeptError, match="after epoch 1 of 5"):
            train(config, on_epoch_end=lambda epoch: stack.enter_context(lock_holder(db)))
    resumed = train(config, resume=True)  # the budget was spent: it records the run, training nothing more
    assert (resumed.epochs_completed, resumed.stop_reason, resumed.history) == (1, "time budget", [])
    assert rows(db, "select status, epochs_completed, stop_reason from train_runs") == [("finished", 1, "time budget")]
    assert_consistent(db)


def test_a_full_disk_at_a_checkpoint_keeps_the_committed_epochs(db: Path, tmp_path: Path,
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    real_save = trainers.training.save_checkpoint

    def disk_fills_in_epoch_2(path, model, kind, config, version, train_run):
        if train_run["epoch"] == 1:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
        return real_save(path, model, kind, config, version, train_run)

    monkeypatch.setattr(trainers.training, "save_checkpoint", disk_fills_in_epoch_2)
    out = tmp_path / "runs" / "full"
    args = ["train", "scratch", "--db", str(db), "--out", str(out), "--size", "tiny", "--batch-size", "4",
            "--warmup-epochs", "0", "--epochs", "2"]
    result = runner.invoke(app, args)
    assert result.exit_code == 2, result.output
    errors = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and result.stdout == ""
    assert "last.ckpt: cannot be written (the disk is full; free some space)" in errors[0]
    assert f"kept at {partial_dir(out)} after epoch 1 of 2 (state.pt); continue it with the same command and " \
           "--resume" in errors[0]
    kept = partial_dir(out)
    assert sorted(p.name for p in kept.iterdir()) == ["best.ckpt", "config.json", "last.ckpt", "state.pt"]
    assert rows(db, "select status from train_runs") == [("running",)]
    assert [r[0] for r in rows(db, EPOCH_SQL, ["full"])] == [0]
    assert_consistent(db)

    monkeypatch.setattr(trainers.training, "save_checkpoint", real_save)
    resumed = runner.invoke(app, [*args, "--resume"])
    assert resumed.exit_code == 0, resumed.output
    assert rows(db, "select status, epochs_completed from train_runs") == [("finished", 2)]
    assert [r[0] for r in rows(db, EPOCH_SQL, ["full"])] == [0, 1]
    assert_consistent(db)


class _FillsUp:
    """A file whose writes fail with ENOSPC once `room` bytes are in it, as a full disk's do: the real
    file object's `write` is the only thing replaced, so torch.save meets the OSError in its own
    writer and raises its RuntimeError ("unexpected pos ..."), exactly as it does on a full tmpfs."""

    def __init__(self, handle, room: int) -> None:
        self._handle, self._room = handle, room

    def write(self, data) -> int:
        if len(data) > self._room:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self._room -= len(data)
        return self._handle.write(data)

    def __getattr__(self, name: str):
        return getattr(self._handle, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self._handle.close()


def test_a_full_disk_at_the_state_write_is_one_line_and_keeps_the_run(db: Path, tmp_path: Path,
                                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    """Issue 22 #19: torch raises RuntimeError, not OSError, when the disk fills during state.pt's
    write (an 80-line traceback). Simulated at the lowest Python call: the file object's write
    (see _FillsUp), on the second epoch's state.pt; the checkpoints before it are written for real."""
    import fmae_eval.models.checkpoint as checkpoint

    opened = {"state": 0}

    def open_filling_up(path, mode="r", *args, **kwargs):
        handle = open(path, mode, *args, **kwargs)
        if Path(path).name.startswith(".state.pt.") and "w" in mode:
            opened["state"] += 1
            if opened["state"] == 2:
                return _FillsUp(handle, room=4096)
        return handle

    monkeypatch.setattr(checkpoint, "open", open_filling_up, raising=False)
    out = tmp_path / "runs" / "full_state"
    args = ["train", "scratch", "--db", str(db), "--out", str(out), "--size", "tiny", "--batch-size", "4",
            "--warmup-epochs", "0", "--epochs", "2"]
    result = runner.invoke(app, args)
    assert result.exit_code == 2, result.output
    assert opened["state"] == 2 and "Traceback" not in result.output and "RuntimeError" not in result.output
    errors = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and result.stdout == ""
    kept = partial_dir(out)
    assert errors == [f"error: {kept / 'state.pt'}: cannot be written (the disk is full; free some space); the run "
                      f"is kept at {kept} after epoch 1 of 2 (state.pt); continue it with the same command and "
                      "--resume"], result.stderr
    assert sorted(p.name for p in kept.iterdir()) == ["best.ckpt", "config.json", "last.ckpt", "state.pt"]
    assert trainers.training.load_training_state(kept / "state.pt", "scratch", 1)["epoch"] == 0
    assert_consistent(db)

    monkeypatch.undo()
    resumed = runner.invoke(app, [*args, "--resume"])
    assert resumed.exit_code == 0, resumed.output
    assert rows(db, "select status, epochs_completed from train_runs") == [("finished", 2)]
    assert_consistent(db)


# Inside a user and mount namespace (no root needed where unprivileged namespaces are allowed): a
# tmpfs of TMPFS_SIZE for the run folder, the training on it, the kept folder listed, then the
# tmpfs enlarged and the run resumed. The tiny model's files after epoch 1 take about 436 KiB
# (config.json 4, two checkpoints of 84, state.pt of 264, in 4 KiB pages), so 612 KiB leaves
# room for epoch 2's checkpoints (each written beside the old one, then renamed over it) and not
# for its state.pt: the disk fills up exactly there, as in issue 22 #19.
TMPFS_SIZE = "612k"
ON_A_SMALL_TMPFS = """
runs=$1; shift
mount -t tmpfs -o size=$TMPFS_SIZE tmpfs "$runs" || exit 97
"$@" > "$OUT/first.out" 2> "$OUT/first.err"; echo $? > "$OUT/first.rc"
ls -A "$runs/.small.partial" > "$OUT/kept.txt" 2>&1
mount -o remount,size=64m "$runs"
"$@" --resume > "$OUT/resumed.out" 2> "$OUT/resumed.err"; echo $? > "$OUT/resumed.rc"
"""


def _unshare_mounts(tmp_path: Path) -> bool:
    probe = tmp_path / "probe"
    probe.mkdir()
    try:
        return subprocess.run(["unshare", "-rm", "sh", "-c", 'mount -t tmpfs -o size=64k tmpfs "$1"', "sh",
                               str(probe)], capture_output=True, timeout=60).returncode == 0
    except (OSError, subprocess.SubprocessError):
        return False


def test_a_full_tmpfs_at_the_state_write_is_one_line_and_the_run_resumes(db: Path, tmp_path: Path) -> None:
    """Issue 22 #19 on a real full filesystem: torch.save's RuntimeError at state.pt is one line naming
    the file, the run folder is kept with epoch 1's state, and --resume finishes the run."""
    if not _unshare_mounts(tmp_path):
        pytest.skip("cannot mount a tmpfs here (`unshare -rm` with unprivileged user namespaces, or root)")
    runs, out = tmp_path / "runs", tmp_path / "out"
    runs.mkdir()
    out.mkdir()
    env = dict(os.environ, OUT=str(out), TMPFS_SIZE=TMPFS_SIZE, OMP_NUM_THREADS="1", COLUMNS="200",
               PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
    command = [sys.executable, "-m", "fmae_eval", "train", "scratch", "--db", str(db), "--out", str(runs / "small"),
               "--size", "tiny", "--batch-size", "4", "--warmup-epochs", "0", "--epochs", "2"]
    done = subprocess.run(["unshare", "-rm", "sh", "-c", ON_A_SMALL_TMPFS, "sh", str(runs), *command], env=env,
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    first_err = (out / "first.err").read_text()
    assert (out / "first.rc").read_text().strip() == "2", first_err
    errors = [line for line in first_err.splitlines() if line.startswith("error:")]
    kept = runs / ".small.partial"
    assert errors == [f"error: {kept / 'state.pt'}: cannot be written (the disk is full; free some space); the run "
                      f"is kept at {kept} after epoch 1 of 2 (state.pt); continue it with the same command and "
                      "--resume"], first_err
    assert "Traceback" not in first_err and "RuntimeError" not in first_err
    assert (out / "kept.txt").read_text().split() == ["best.ckpt", "config.json", "last.ckpt", "state.pt"]
    assert (out / "resumed.rc").read_text().strip() == "0", (out / "resumed.err").read_text()
    assert rows(db, "select status, epochs_completed from train_runs") == [("finished", 2)]
    assert_consistent(db)


def test_a_failure_before_the_first_commit_leaves_nothing(db: Path, tmp_path: Path,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    def no_space(path, *args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))

    monkeypatch.setattr(trainers.training, "save_checkpoint", no_space)
    out = tmp_path / "first"
    with pytest.raises(FmaeError, match="the disk is full") as failure:
        train(tiny_config(db, out))
    assert not isinstance(failure.value, RunKeptError)
    assert not out.exists() and not partial_dir(out).exists()
    assert rows(db, "select count(*) from train_runs") == [(0,)]
    assert_consistent(db)


def test_a_run_name_a_live_training_holds_is_refused(db: Path, tmp_path: Path) -> None:
    first = tiny_config(db, tmp_path / "a" / "model", epochs=2)

    def stop(epoch: int) -> None:
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(first, on_epoch_end=stop)
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"])
    try:
        with Database(db).writer() as con:  # the first run, as if a live process still trained it
            con.execute("update train_runs set holder_pid = ? where name = 'model'", [live.pid])
        second = tiny_config(db, tmp_path / "b" / "model", epochs=1)
        first_work = str(partial_dir(first.out).resolve())
        with pytest.raises(FmaeError, match=rf"a training named 'model' is running \(PID {live.pid} on .*, run folder "
                                            rf"{first_work}\); pass --name to record this run under another name"):
            train(second)
        assert not second.out.exists() and not partial_dir(second.out).exists()
        assert rows(db, "select run_dir, status from train_runs") == [(first_work, "running")]
        assert [r[0] for r in rows(db, EPOCH_SQL, ["model"])] == [0]
        assert_consistent(db)

        resumed = train(first, resume=True)  # the same run folder may continue
        assert resumed.epochs_completed == 2
        assert [r[0] for r in rows(db, EPOCH_SQL, ["model"])] == [0, 1]
        with pytest.raises(FmaeError, match="a finished run named 'model'"):
            train(second)
        other = train(tiny_config(db, second.out, epochs=1, name="model-b"))
        assert other.epochs_completed == 1
    finally:
        live.kill()
        live.wait()
    assert_consistent(db)


def _block_and_kill(args: list[str], block_epoch: int, marker: Path) -> int:
    """Start `fmae ARGS` in a process that stops before epoch ``block_epoch``; kill -9 it there; its PID."""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-m", "tests.trainers.block_in_epoch", str(block_epoch), str(marker),
                             *args], cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 180
    while not marker.exists():
        if proc.poll() is not None:
            raise AssertionError(f"training ended before epoch {block_epoch}: {proc.stderr.read().decode()[-2000:]}")
        assert time.monotonic() < deadline, "training did not reach the epoch"
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    proc.stderr.close()
    return proc.pid


@pytest.mark.parametrize("block_epoch", [0, 1], ids=["in-the-first-epoch", "after-an-epoch-committed"])
def test_a_killed_training_is_reported_by_check_and_resumes(feature_db: Path, tmp_path: Path,
                                                           block_epoch: int) -> None:
    out = tmp_path / "runs" / "killed"
    args = ["train", "scratch", "--db", str(feature_db), "--out", str(out), "--size", "tiny", "--epochs", "2",
            "--batch-size", "4", "--warmup-epochs", "0"]
    pid = _block_and_kill(args, block_epoch, tmp_path / "blocked")
    assert (partial_dir(out) / "state.pt").exists() == (block_epoch == 1)
    assert rows(feature_db, "select status, holder_pid from train_runs") == [("running", pid)]

    check = runner.invoke(app, ["check", "--db", str(feature_db)])
    assert check.exit_code == 1
    assert (f"running_trainings: training killed: marked running but PID {pid} is gone; continue it with the same "
            "command and --resume") in check.stdout

    resumed = runner.invoke(app, [*args, "--resume"])
    assert resumed.exit_code == 0, resumed.output
    assert rows(feature_db, "select status, epochs_completed from train_runs") == [("finished", 2)]
    assert [r[0] for r in rows(feature_db, EPOCH_SQL, ["killed"])] == [0, 1]
    assert (out / "best.ckpt").exists() and not partial_dir(out).exists()
    assert runner.invoke(app, ["check", "--db", str(feature_db)]).exit_code == 0
    assert_consistent(feature_db)
