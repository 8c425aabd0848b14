"""A synthetic drive log through the whole pipeline with the CLI: synth, ingest (re-ingest a no-op),
predict, metrics by city and by source beside AV2 scenarios, check."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import pytest
from typer.testing import CliRunner

from fmae_eval.cli import app
from fmae_eval.database.db import connect
from fmae_eval.ingest.logs.windows import window_scenario_id

runner = CliRunner()
DURATION_S = 40  # 400 steps: full windows from steps 0, 50, ..., 250, and the history-only one at 350


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("drive") / "drive.mcap"
    result = runner.invoke(app, ["synth", "--format", "mcap", "--duration", str(DURATION_S), "--seed", "3",
                                 "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert "wrote 400 frames" in result.stdout and "synth-drive-3" in result.stdout
    return out


def _sql(db: Path, query: str) -> list[tuple]:
    con = connect(db, read_only=True)
    try:
        return con.execute(query).fetchall()
    finally:
        con.close()


def test_synth_refuses_mixed_options(tmp_path: Path) -> None:
    result = runner.invoke(app, ["synth", "--format", "mcap", "--num", "3", "--out", str(tmp_path / "x.mcap")])
    assert result.exit_code == 2 and "--format mcap takes --duration" in result.stderr
    result = runner.invoke(app, ["synth", "--out", str(tmp_path / "d")])
    assert result.exit_code == 2 and "--format av2 takes --num" in result.stderr


def test_a_log_goes_through_ingest_predict_and_metrics(drive: Path, synth_dataset: Path, tmp_path: Path) -> None:
    db = tmp_path / "p.duckdb"
    assert runner.invoke(app, ["ingest", "av2", str(synth_dataset / "val"), "--db", str(db)]).exit_code == 0
    result = runner.invoke(app, ["ingest", "mcap", str(drive), "--db", str(db), "--split", "val"])
    assert result.exit_code == 0, result.output
    assert "windows ingested" in result.stdout and "frames/s" in result.stdout
    windows = _sql(db, "select scenario_id, start_timestamp_ns, num_timesteps, split, source, source_uri, city "
                       "from scenarios where source = 'mcap' order by start_timestamp_ns")
    no_focal = 7 - len(windows)
    assert len(windows) >= 5 and (no_focal == 0 or f"{no_focal} windows without an eligible focal" in result.stdout)
    for scenario_id, start_ns, steps, split, _source, source_uri, _city in windows:
        assert scenario_id == window_scenario_id("synth-drive-3", start_ns, steps)
        assert source_uri == f"{drive}#/fmae/objects@{start_ns}" and split == "val"
    assert windows[-1][2] == 50 and "1 without a future (inference only)" in result.stdout

    again = runner.invoke(app, ["ingest", "mcap", str(drive), "--db", str(db)])
    assert again.exit_code == 0 and f"{len(windows)} already present" in again.stdout
    assert len(_sql(db, "select * from scenarios where source = 'mcap'")) == len(windows)
    replaced = runner.invoke(app, ["ingest", "mcap", str(drive), "--db", str(db), "--replace", "--split", "val"])
    assert replaced.exit_code == 0 and f"{len(windows)} windows ingested" in replaced.stdout

    assert runner.invoke(app, ["predict", "--db", str(db), "--run", "cv", "--model", "cv"]).exit_code == 0
    by_city = runner.invoke(app, ["metrics", "--db", str(db), "--run", "cv", "--by", "city", "--format", "csv"])
    assert by_city.exit_code == 0, by_city.output
    assert windows[0][6] in by_city.stdout
    by_source = runner.invoke(app, ["metrics", "--db", str(db), "--run", "cv", "--by", "source", "--format", "csv"])
    assert by_source.exit_code == 0, by_source.output
    lines = list(csv.reader(io.StringIO(by_source.stdout)))
    rows = {line[1]: line[2] for line in lines[1:]}
    assert rows == {"av2": "2", "mcap": str(len(windows) - 1)}  # the history-only window has no ground truth
    assert runner.invoke(app, ["check", "--db", str(db)]).exit_code == 0


def test_ctrl_c_keeps_the_committed_windows_and_a_rerun_goes_on(tmp_path: Path) -> None:
    import os
    import signal

    from fmae_eval import api
    from fmae_eval.ingest.loop import IngestStopped
    from tests.mcap.helpers import road_frames, write_road_log

    drive = write_road_log(tmp_path / "long.mcap", road_frames(1200))  # 22 full windows and the history-only one: two chunks
    db = tmp_path / "stop.duckdb"
    calls = []

    def interrupt(frames: int) -> None:
        calls.append(frames)
        if len(calls) == 1:
            os.kill(os.getpid(), signal.SIGINT)

    with pytest.raises(IngestStopped) as stopped:
        api.ingest_mcap([drive], db, batch_size=2, on_progress=interrupt)
    assert stopped.value.exit_code == 130 and "committed by this run are kept" in str(stopped.value)
    kept = _sql(db, "select count(*) from scenarios")[0][0]
    assert kept == 16
    assert runner.invoke(app, ["check", "--db", str(db)]).exit_code == 0
    rerun = api.ingest_mcap([drive], db)
    assert rerun.skipped_present == kept and rerun.failed == 0 and rerun.ingested == 23 - kept
