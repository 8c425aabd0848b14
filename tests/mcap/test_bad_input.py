"""Bad logs: each gives one ingest_errors row (a one-line reason naming the log and the byte offset or
log time), never a partial window, and every window that ended before the damage is ingested."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from fmae_eval.check import check_database
from fmae_eval.cli import app
from fmae_eval.database.db import connect
from fmae_eval.sources.mcap import profile
from tests.mcap.helpers import STEP_NS, T0_NS, road_frames, road_lanes, write_road_log

runner = CliRunner()
FULL_STEPS = 110


def _ingest(tmp_path: Path, log: Path, *args: str, db_name: str = "bad.duckdb"):
    db = tmp_path / db_name
    result = runner.invoke(app, ["ingest", "mcap", str(log), "--db", str(db), *args])
    return result, db


def _rows(db: Path, sql: str) -> list[tuple]:
    con = connect(db, read_only=True)
    try:
        return con.execute(sql).fetchall()
    finally:
        con.close()


def _errors(db: Path) -> list[tuple]:
    return _rows(db, "select source_uri, scenario_id, stage, error from ingest_errors order by error")


def _assert_whole(db: Path) -> None:
    """Every window in the tables is whole: counts as its scenarios row says, fmae check clean."""
    con = connect(db, read_only=True)
    try:
        violations, _ = check_database(con)
        assert violations == []
    finally:
        con.close()


def _log_failure(db: Path, log: Path) -> str:
    errors = [e for e in _errors(db) if e[1] is None]
    assert len(errors) == 1, _errors(db)
    assert errors[0][0] == str(log)
    assert "\n" not in errors[0][3]
    return errors[0][3]


def test_truncated_log_keeps_the_windows_before_the_damage(tmp_path: Path) -> None:
    log = write_road_log(tmp_path / "cut.mcap", road_frames(400))
    data = log.read_bytes()
    log.write_bytes(data[: len(data) * 6 // 10])
    result, db = _ingest(tmp_path, log)
    assert result.exit_code == 1, result.output
    error = _log_failure(db, log)
    assert "truncated or corrupt at byte offset" in error and str(len(data) * 6 // 10) not in error
    windows = _rows(db, "select num_timesteps, end_timestamp_ns from scenarios order by end_timestamp_ns")
    assert len(windows) >= 2 and all(n == FULL_STEPS for n, _ in windows)  # no history-only window of a cut log
    assert f"{log}" in result.output and "truncated" in result.output
    _assert_whole(db)
    # the frames that were read end after the last window: no complete window was left out
    last_end = windows[-1][1]
    assert (last_end - T0_NS) // STEP_NS + 1 + 50 > 400 * 6 // 10 - 64 - 110


def test_corrupt_chunk_stops_the_log_there(tmp_path: Path) -> None:
    from mcap.reader import make_reader

    log = write_road_log(tmp_path / "corrupt.mcap", road_frames(400))
    with open(log, "rb") as stream:
        chunks = make_reader(stream).get_summary().chunk_indexes
    middle = chunks[len(chunks) // 2].chunk_start_offset
    data = bytearray(log.read_bytes())
    data[middle + 200 : middle + 264] = bytes(64)  # inside the chunk's compressed records
    log.write_bytes(bytes(data))
    result, db = _ingest(tmp_path, log)
    assert result.exit_code == 1
    error = _log_failure(db, log)
    assert f"truncated or corrupt at byte offset {middle} (CRCValidationError" in error
    assert 1 <= len(_rows(db, "select * from scenarios")) < 6
    _assert_whole(db)


def test_log_without_the_objects_topic(tmp_path: Path) -> None:
    log = write_road_log(tmp_path / "other.mcap", road_frames(200), objects_topic="/perception/objects")
    result, db = _ingest(tmp_path, log)
    assert result.exit_code == 1
    error = _log_failure(db, log)
    assert "no tracked objects on topic /fmae/objects" in error and "/perception/objects" in error
    assert "--objects-topic" in error
    result, _ = _ingest(tmp_path, log, "--objects-topic", "/perception/objects", db_name="other.duckdb")
    assert result.exit_code == 0, result.output


def test_log_without_a_map(tmp_path: Path) -> None:
    log = write_road_log(tmp_path / "nomap.mcap", road_frames(200), with_map=False)
    result, db = _ingest(tmp_path, log)
    assert result.exit_code == 1
    assert "no map" in _log_failure(db, log)
    assert _rows(db, "select count(*) from scenarios") == [(0,)]


def _plain_log(path: Path, schema_name: str, frames: list[bytes], times: list[int], with_map: bool = True) -> Path:
    """A log written with the plain mcap Writer: `frames` as they are, on /fmae/objects."""
    from mcap.writer import Writer

    with open(path, "wb") as stream:
        writer = Writer(stream, chunk_size=8192)
        writer.start(profile="fmae", library="test")
        objects = writer.register_schema(schema_name, "jsonschema", profile.schema_text(profile.OBJECTS_SCHEMA))
        map_schema = writer.register_schema(profile.MAP_SCHEMA, "jsonschema", profile.schema_text(profile.MAP_SCHEMA))
        objects_channel = writer.register_channel("/fmae/objects", "json", objects)
        map_channel = writer.register_channel("/fmae/map", "json", map_schema)
        writer.add_metadata("fmae", profile.metadata("austin", path.stem))
        if with_map:
            writer.add_message(map_channel, log_time=times[0], publish_time=times[0],
                               data=profile.encode(profile.LaneMap(road_lanes())))
        for data, t in zip(frames, times):
            writer.add_message(objects_channel, log_time=t, publish_time=t, data=data)
        writer.finish()
    return path


def test_unknown_schema_on_the_objects_topic(tmp_path: Path) -> None:
    frames = road_frames(200)
    log = _plain_log(tmp_path / "schema.mcap", "autoware_perception_msgs/msg/TrackedObjects",
                     [profile.encode(f) for f in frames], [f.timestamp_ns for f in frames])
    result, db = _ingest(tmp_path, log)
    assert result.exit_code == 1
    error = _log_failure(db, log)
    assert "topic /fmae/objects has schema autoware_perception_msgs/msg/TrackedObjects" in error
    assert profile.OBJECTS_SCHEMA in error


def test_log_time_going_back_beyond_the_buffer(tmp_path: Path) -> None:
    frames = road_frames(400)
    times = [f.timestamp_ns for f in frames]
    times[300:] = [t - 200 * STEP_NS for t in times[300:]]  # 20 s back after 30 s
    log = _plain_log(tmp_path / "back.mcap", profile.OBJECTS_SCHEMA, [profile.encode(f) for f in frames], times)
    result, db = _ingest(tmp_path, log)
    assert result.exit_code == 1
    error = _log_failure(db, log)
    assert f"log time goes back to {times[300]} ns at byte offset" in error
    windows = _rows(db, "select num_timesteps from scenarios")
    assert len(windows) == 4 and {n for n, in windows} == {FULL_STEPS}  # 0, 50, 100, 150: steps 0..299 were fine
    _assert_whole(db)


def test_small_disorder_is_sorted(tmp_path: Path) -> None:
    frames = road_frames(200)
    order = list(range(200))
    for k in range(10, 190, 20):
        order[k], order[k + 3] = order[k + 3], order[k]
    log = _plain_log(tmp_path / "shuffled.mcap", profile.OBJECTS_SCHEMA, [profile.encode(frames[k]) for k in order],
                     [frames[k].timestamp_ns for k in order])
    result, db = _ingest(tmp_path, log)
    assert result.exit_code == 0, result.output
    assert _rows(db, "select count(*) from scenarios") == [(3,)]  # 0..109, 50..159 and the history-only 150..199


def test_duplicate_track_ids_fail_the_windows_over_that_frame(tmp_path: Path) -> None:
    frames = road_frames(300)
    bad = frames[120]
    bad.track_id[2] = bad.track_id[1]
    log = write_road_log(tmp_path / "dup.mcap", frames)
    result, db = _ingest(tmp_path, log)
    assert result.exit_code == 1
    errors = _errors(db)
    assert len(errors) == 2  # windows 50..159 and 100..209 hold step 120
    for source_uri, scenario_id, stage, error in errors:
        assert source_uri.startswith(f"{log}#/fmae/objects@") and scenario_id is not None and stage == "validate"
        assert f"log time {bad.timestamp_ns} ns" in error and "track id 11 appears twice" in error
    ingested = {r[0] for r in _rows(db, "select scenario_id from scenarios")}
    assert not ingested & {e[1] for e in errors} and len(ingested) == 3  # 0, 150 and the history-only window
    assert _rows(db, "select count(*) from object_states where scenario_id in "
                     f"({', '.join(repr(e[1]) for e in errors)})") == [(0,)]
    _assert_whole(db)


def test_non_finite_values(tmp_path: Path) -> None:
    frames = road_frames(200)
    encoded = [profile.encode(f) for f in frames]
    raw = json.loads(encoded[60])
    raw["position_y"][3] = float("nan")
    encoded[60] = json.dumps(raw).encode()  # Python's json writes NaN
    log = _plain_log(tmp_path / "nan.mcap", profile.OBJECTS_SCHEMA, encoded, [f.timestamp_ns for f in frames])
    result, db = _ingest(tmp_path, log)
    assert result.exit_code == 1
    errors = _errors(db)
    assert errors and all("non-finite position_y (nan) for track 13" in e[3] for e in errors)
    assert all(f"log time {frames[60].timestamp_ns} ns" in e[3] for e in errors)
    _assert_whole(db)


def test_frame_rate_far_from_10_hz(tmp_path: Path) -> None:
    log = write_road_log(tmp_path / "fast.mcap", road_frames(400, step_ns=STEP_NS // 2))
    result, db = _ingest(tmp_path, log)
    assert result.exit_code == 1
    error = _log_failure(db, log)
    assert "frames come every 50.0 ms (20.00 Hz" in error and "needs 10 Hz" in error


def test_log_shorter_than_50_steps(tmp_path: Path) -> None:
    log = write_road_log(tmp_path / "short.mcap", road_frames(30))
    result, db = _ingest(tmp_path, log)
    assert result.exit_code == 1
    assert "the log is 30 steps long at 10 Hz (30 frames); a window needs at least 50" in _log_failure(db, log)


def test_not_an_mcap_file(tmp_path: Path) -> None:
    log = tmp_path / "text.mcap"
    log.write_text("not a log")
    result, db = _ingest(tmp_path, log)
    assert result.exit_code == 1
    assert "not an MCAP file" in _log_failure(db, log)


@pytest.mark.parametrize("jitter_ms", [12, 25])
def test_jittered_frames_align_to_the_nearest_step(tmp_path: Path, jitter_ms: int) -> None:
    frames = road_frames(160)
    times = [f.timestamp_ns + (jitter_ms if k % 2 else -jitter_ms) * 1_000_000 for k, f in enumerate(frames)]
    log = _plain_log(tmp_path / "jitter.mcap", profile.OBJECTS_SCHEMA, [profile.encode(f) for f in frames], times)
    result, db = _ingest(tmp_path, log)
    assert result.exit_code == 0, result.output
    assert _rows(db, "select num_timesteps from scenarios order by start_timestamp_ns") == [(110,), (110,), (50,)]
    assert _rows(db, "select min(start_timestamp_ns) from scenarios") == [(frames[0].timestamp_ns,)]


@pytest.mark.parametrize("late_step", [150, 0])
def test_log_times_beyond_bigint_stop_the_log_in_one_line(tmp_path: Path, late_step: int) -> None:
    """Issue 22 #17: log times at or past 2^63 ns (an unsigned 64-bit clock) were an OverflowError
    in the rate check; the log now stops at the first such message, its earlier windows kept."""
    log = write_road_log(tmp_path / "late.mcap", road_frames(300, t0_ns=2**63 - late_step * STEP_NS))
    result, db = _ingest(tmp_path, log)
    assert result.exit_code == 1, result.output
    assert "Traceback" not in result.output and not isinstance(result.exception, OverflowError)
    error = _log_failure(db, log)
    assert f"its time {2**63} ns is outside 0..2^63-1 ns" in error
    assert _rows(db, "select count(*) from scenarios") == [(1 if late_step == 150 else 0,)]  # steps 0..109 fit
    _assert_whole(db)
