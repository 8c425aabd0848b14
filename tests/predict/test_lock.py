"""`fmae predict` holds the database only briefly: another process writes it while predict computes,
and a lock still held at the final write keeps the staged forecasts for `fmae import parts`."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from fmae_eval.cli import app
from fmae_eval.database.db import Database
from fmae_eval.predict.staging import KEPT_FILE
from tests.consistency import assert_consistent
from tests.helpers import REPO_ROOT, ingest_into, message_lines
from tests.predict.helpers import tiny_forecast_checkpoint

runner = CliRunner()
pytestmark = pytest.mark.slow  # subprocesses that pause


@pytest.fixture
def ingested(synth_dataset: Path, tmp_path: Path) -> Path:
    return ingest_into(tmp_path / "lock.duckdb", synth_dataset)


def _start_paused(where: str, tmp_path: Path, *args: str) -> tuple[subprocess.Popen, Path, Path]:
    marker, go = tmp_path / f"{where}.pid", tmp_path / f"{where}.go"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO_ROOT), os.environ.get("PYTHONPATH", "")]))
    process = subprocess.Popen([sys.executable, "-m", "tests.predict.pause_in_predict", where, str(marker), str(go),
                                *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                               cwd=REPO_ROOT)
    deadline = time.monotonic() + 120
    while not marker.exists():
        assert process.poll() is None, process.communicate()
        assert time.monotonic() < deadline
        time.sleep(0.05)
    return process, marker, go


def _staging_folders(db: Path) -> list[Path]:
    return sorted(db.parent.glob(f".{db.name}.predict-*"))


def _record_note(db: Path, note: str) -> None:
    with Database(db).writer() as con:  # fails with DatabaseLockedError if predict held the file
        con.execute("insert into ingest_errors (source_uri, scenario_id, stage, error, \"at\") "
                    "values (?, null, 'note', 'written while predict ran', current_timestamp)", [note])


def test_another_process_writes_while_predict_computes(ingested: Path, tmp_path: Path) -> None:
    process, _, go = _start_paused("stage", tmp_path, "predict", "--db", str(ingested), "--run", "cv", "--model", "cv")
    try:
        assert len(_staging_folders(ingested)) == 1  # the first chunk's forecasts are staged beside the database
        _record_note(ingested, "first")
        with Database(ingested).writer() as con:  # held for a moment: predict's next read waits for it
            con.execute("select 1")
            go.write_text("go")
            time.sleep(1.0)
            con.execute("insert into ingest_errors (source_uri, scenario_id, stage, error, \"at\") "
                        "values ('second', null, 'note', 'held', current_timestamp)")
        out, err = process.communicate(timeout=120)
    finally:
        if process.poll() is None:
            process.kill()
    assert process.returncode == 0, err
    assert "8 scenarios forecast" in out
    with Database(ingested).reader() as con:
        assert con.execute("select num_scenarios from runs where run = 'cv'").fetchall() == [(8,)]
        assert con.execute("select count(distinct scenario_id) from predictions where run = 'cv'").fetchall() == [(8,)]
        notes = con.execute("select source_uri from ingest_errors where stage = 'note' order by 1").fetchall()
    assert notes == [("first",), ("second",)]
    assert _staging_folders(ingested) == []  # removed once the run is written
    assert_consistent(ingested)


def test_a_lock_held_at_the_final_write_keeps_the_forecasts_for_import_parts(ingested: Path, tmp_path: Path) -> None:
    assert runner.invoke(app, ["predict", "--db", str(ingested), "--run", "cv", "--model", "cv"]).exit_code == 0
    process, _, go = _start_paused("commit", tmp_path, "predict", "--db", str(ingested), "--run", "cv2",
                                   "--model", "cv", "--lock-wait", "1")
    try:
        with Database(ingested).writer():
            go.write_text("go")
            out, err = process.communicate(timeout=120)
    finally:
        if process.poll() is None:
            process.kill()
    assert process.returncode == 2, err
    lines = message_lines(err)
    assert len(lines) == 1 and "still locked by another process" in lines[0], err
    [folder] = _staging_folders(ingested)
    assert str(folder) in lines[0] and "fmae import parts" in lines[0]
    assert (folder / KEPT_FILE).exists()
    with Database(ingested).reader() as con:
        assert con.execute("select run from runs").fetchall() == [("cv",)]  # nothing of cv2 was written

    result = runner.invoke(app, ["import", "parts", str(folder), "--db", str(ingested)])
    assert result.exit_code == 0, result.output
    assert "run cv2: 8 scenarios imported" in result.output
    assert not folder.exists()
    with Database(ingested).reader() as con:
        same = con.execute("""select count(*) from predictions a join predictions b using (scenario_id, mode)
                              where a.run = 'cv' and b.run = 'cv2' and a.x = b.x and a.y = b.y
                              and a.probability = b.probability""").fetchall()
        assert same == [(8,)]
    assert_consistent(ingested)


def test_a_failed_predict_removes_its_staged_forecasts(ingested: Path, tmp_path: Path) -> None:
    with Database(ingested).writer() as con:  # a scenario without its focal state: featurising fails
        victim = con.execute("select scenario_id, focal_track_id from scenarios order by 1 limit 1").fetchall()[0]
        con.execute("delete from object_states where scenario_id = ? and track_id = ? and timestep = 49", list(victim))
    checkpoint = tiny_forecast_checkpoint(tmp_path / "tiny.ckpt")
    result = runner.invoke(app, ["predict", "--db", str(ingested), "--run", "m", "--checkpoint", str(checkpoint)])
    assert result.exit_code == 2 and "cannot featurise 1 scenario" in result.output, result.output
    assert _staging_folders(ingested) == []


@pytest.mark.parametrize("signum, exit_code, how", [(signal.SIGINT, 130, "interrupted (Ctrl-C)"),
                                                    (signal.SIGTERM, 143, "stopped by SIGTERM")])
def test_a_stop_signal_mid_predict_is_one_line_and_leaves_nothing(signum, exit_code, how, ingested: Path,
                                                                   tmp_path: Path) -> None:
    """Ctrl-C or a scheduler's SIGTERM after the first chunk was staged: one line saying the run was not
    written, exit 130/143, the staging folder removed, the run of that name as it was."""
    assert runner.invoke(app, ["predict", "--db", str(ingested), "--run", "cv", "--model", "cv"]).exit_code == 0
    process, _, _ = _start_paused("stage", tmp_path, "predict", "--db", str(ingested), "--run", "cv", "--model", "cv")
    try:
        assert len(_staging_folders(ingested)) == 1
        process.send_signal(signum)
        _, err = process.communicate(timeout=120)
    finally:
        if process.poll() is None:
            process.kill()
    assert process.returncode == exit_code, err
    lines = message_lines(err)
    assert len(lines) == 1 and "Traceback" not in err, err
    assert lines[0] == (f"error: {how}: the run was not written (a run is written whole or not at all); an existing "
                        "run of that name is unchanged")
    assert _staging_folders(ingested) == []
    with Database(ingested).reader() as con:  # the first cv run, whole
        assert con.execute("select num_scenarios from runs where run = 'cv'").fetchall() == [(8,)]
        assert con.execute("select count(distinct scenario_id) from predictions where run = 'cv'").fetchall() == [(8,)]
    assert_consistent(ingested)
