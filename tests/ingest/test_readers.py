"""Reader processes: whatever goes wrong with one scenario, in any reader and any stage, is that
scenario's error row; the other scenarios of its chunk land."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from fmae_eval.cli import app
from fmae_eval.database.db import connect
from fmae_eval.sources.av2 import readers
from fmae_eval.sources.av2 import scenario as av2
from tests.ingest.test_bad_input import lane_id_beyond_bigint, lane_of_single_waypoints

runner = CliRunner()


def _ingest(data: Path, db: Path, workers: int) -> tuple[int, list[tuple], int]:
    result = runner.invoke(app, ["ingest", "av2", str(data), "--db", str(db), "--workers", str(workers)])
    con = connect(db, read_only=True)
    try:
        errors = con.execute("select scenario_id, stage, error, source_uri from ingest_errors order by 1").fetchall()
        landed = con.execute("select count(*) from scenarios").fetchall()[0][0]
    finally:
        con.close()
    assert "Traceback" not in result.output, result.output
    return result.exit_code, errors, landed


@pytest.mark.parametrize("workers", [2, 1])
def test_odd_maps_in_a_chunk_of_good_scenarios(two_chunks: Path, tmp_path: Path, workers: int) -> None:
    data = tmp_path / "data"
    shutil.copytree(two_chunks, data)
    dirs = sorted(data.iterdir())  # discovery order: dirs[:READ_CHUNK] are the first reader chunk
    lane_of_single_waypoints(dirs[3])
    lane_id_beyond_bigint(dirs[7])
    code, errors, landed = _ingest(data, tmp_path / "d.duckdb", workers)
    assert code == 1
    assert [(e[0], e[1]) for e in errors] == sorted([(dirs[3].name, "validate"), (dirs[7].name, "validate")])
    assert all(Path(e[3]).name.startswith("log_map_archive_") for e in errors)
    assert landed == 2 * readers.READ_CHUNK - 2


@pytest.mark.parametrize("workers", [2, 1])
def test_unforeseen_failure_building_a_chunk(two_chunks: Path, tmp_path: Path, monkeypatch, workers: int) -> None:
    """An exception nobody foresaw while a chunk's tables are built (here: the object_states table)."""
    doomed = sorted(p.name for p in two_chunks.iterdir())[5]
    states_table = av2._states_table

    def breaks_on_doomed(parts):
        if any(p.source.scenario_id == doomed for p in parts):
            raise RuntimeError("unforeseen")
        return states_table(parts)

    monkeypatch.setattr(av2, "_states_table", breaks_on_doomed)  # inherited by the forked readers
    code, errors, landed = _ingest(two_chunks, tmp_path / "d.duckdb", workers)
    assert code == 1
    assert [e[:3] for e in errors] == [(doomed, "read_tracks", "RuntimeError: unforeseen")]
    assert landed == 2 * readers.READ_CHUNK - 1


@pytest.mark.parametrize("workers", [2, 1])
def test_unforeseen_failure_reading_a_chunk(two_chunks: Path, tmp_path: Path, monkeypatch, workers: int) -> None:
    """A reader task that raises (a bug in reading, not bad input) fails only the scenario that made it raise."""
    doomed = sorted(p.name for p in two_chunks.iterdir())[readers.READ_CHUNK + 2]
    read_chunk = readers.read_av2_chunk

    def raises_on_doomed(sources):
        if any(s.scenario_id == doomed for s in sources):
            raise KeyError("unforeseen")
        return read_chunk(sources)

    monkeypatch.setattr(readers, "read_av2_chunk", raises_on_doomed)
    code, errors, landed = _ingest(two_chunks, tmp_path / "d.duckdb", workers)
    assert code == 1
    assert [e[:2] for e in errors] == [(doomed, "read_tracks")] and "KeyError" in errors[0][2]
    assert landed == 2 * readers.READ_CHUNK - 1
