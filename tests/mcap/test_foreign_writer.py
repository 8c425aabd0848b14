"""The profile is enough for a foreign writer: a log written with the plain mcap Writer, the schema files
from schemas/mcap/ and the standard library's json (no fmae code) ingests, with the documented rules."""

from __future__ import annotations

import json
from pathlib import Path

from mcap.writer import Writer

from fmae_eval import api
from fmae_eval.database.db import connect

REPO = Path(__file__).resolve().parents[2]
T0_NS = 1_700_000_000_000_000_000
# track: (start x, y, speed m/s, type); the AV drives in the right lane
TRACKS = {"AV": (0.0, -1.75, 8.0, "vehicle"), "near": (15.0, -1.75, 9.0, "vehicle"),
          "oncoming": (200.0, 1.75, -9.0, "vehicle"), "parked": (30.0, -5.0, 0.0, "vehicle"),
          "walker": (35.0, -7.0, 1.3, "pedestrian"), "late": (80.0, 1.75, 7.0, "vehicle")}


def _frame(k: int) -> dict:
    t = k / 10
    ids = [i for i in TRACKS if i != "late" or k >= 30]  # "late" appears at step 30
    return {
        "timestamp_ns": T0_NS + k * 100_000_000,
        "track_id": ids,
        "object_type": [TRACKS[i][3] for i in ids],
        "position_x": [TRACKS[i][0] + TRACKS[i][2] * t for i in ids],
        "position_y": [TRACKS[i][1] for i in ids],
        "heading": [0.0 if TRACKS[i][2] >= 0 else 3.141592653589793 for i in ids],
        "velocity_x": [TRACKS[i][2] for i in ids],
        "velocity_y": [0.0 for _ in ids],
    }


def _lane(lane_id: int, x0: float, y_right: float) -> dict:
    return {"id": lane_id, "is_intersection": False, "lane_type": "VEHICLE",
            "left_lane_boundary": [{"x": x0, "y": y_right + 3.5, "z": 0.0}, {"x": x0 + 50, "y": y_right + 3.5, "z": 0.0}],
            "right_lane_boundary": [{"x": x0, "y": y_right, "z": 0.0}, {"x": x0 + 50, "y": y_right, "z": 0.0}],
            "left_lane_mark_type": "DASHED_WHITE", "right_lane_mark_type": "SOLID_WHITE",
            "successors": [lane_id + 1], "predecessors": [lane_id - 1],
            "left_neighbor_id": None, "right_neighbor_id": None}


def _write(path: Path, num_frames: int) -> None:
    with open(path, "wb") as stream:
        writer = Writer(stream)
        writer.start(profile="", library="someone else's stack")
        objects_schema = writer.register_schema("fmae.TrackedObjects", "jsonschema",
                                                (REPO / "schemas/mcap/fmae.TrackedObjects.json").read_bytes())
        map_schema = writer.register_schema("fmae.LaneMap", "jsonschema",
                                            (REPO / "schemas/mcap/fmae.LaneMap.json").read_bytes())
        objects = writer.register_channel("/fmae/objects", "json", objects_schema)
        lane_map = writer.register_channel("/fmae/map", "json", map_schema)
        writer.add_metadata("fmae", {"profile_version": "1", "city": "pittsburgh", "log_id": "foreign-1"})
        lanes = [_lane(100 + j, -100.0 + 50 * j, -3.5) for j in range(12)] + \
                [_lane(200 + j, -100.0 + 50 * j, 0.0) for j in range(12)]
        writer.add_message(lane_map, log_time=T0_NS, publish_time=T0_NS,
                           data=json.dumps({"lane_segments": lanes}).encode())
        for k in range(num_frames):
            frame = _frame(k)
            writer.add_message(objects, log_time=frame["timestamp_ns"], publish_time=frame["timestamp_ns"],
                               data=json.dumps(frame).encode())
        writer.finish()


def test_a_log_from_the_plain_mcap_writer_ingests(tmp_path: Path) -> None:
    log = tmp_path / "foreign.mcap"
    _write(log, 130)
    summary = api.ingest_mcap([log], tmp_path / "f.duckdb")
    assert summary.failed == 0 and summary.ingested == 2 and summary.inference_only == 1
    con = connect(tmp_path / "f.duckdb", read_only=True)
    try:
        scenarios = con.execute("select city, focal_track_id, source, num_timesteps, num_tracks, num_lane_segments "
                                "from scenarios order by start_timestamp_ns").fetchall()
        categories = dict(con.execute(
            "select o.track_id, any_value(o.object_category) from object_states o join scenarios s "
            "using (scenario_id) where s.num_timesteps = 110 group by 1").fetchall())
        at_49 = [r[0] for r in con.execute(
            "select o.track_id from object_states o join scenarios s using (scenario_id) "
            "where s.num_timesteps = 110 and o.timestep = 49 order by o.row_index").fetchall()]
        truth = con.execute("select count(*) from focal_ground_truth").fetchall()[0][0]
    finally:
        con.close()
    # the focal rule: a moving vehicle seen at every step, not the ego, closest to the ego at step 49
    # the map cropped to 200 m of the focal track's x from 15 to 113 m: lanes starting at -100 .. 300 m, both sides
    assert scenarios[0] == ("pittsburgh", "near", "mcap", 110, 6, 18)
    # steps 80..129: at its step 49 the oncoming car (19.6 m) is closer to the AV than "near" (27.9 m)
    assert scenarios[1][:4] == ("pittsburgh", "oncoming", "mcap", 50)
    # the categories rule (no categories in the log): focal 3; moving type seen throughout 2; seen at 49 1
    assert categories == {"near": 3, "AV": 2, "oncoming": 2, "walker": 2, "parked": 2, "late": 1}
    assert at_49 == ["AV", "near", "oncoming", "parked", "walker", "late"]  # the frame's order at step 49
    assert truth == 1  # the full window has ground truth, the history-only one none


def test_the_ego_named_in_the_metadata_is_never_the_focal_track(tmp_path: Path) -> None:
    from fmae_eval.sources.mcap import profile
    from tests.mcap.helpers import road_frames, road_lanes

    frames = road_frames(110)
    for frame in frames:  # the recording vehicle is "11" here; "AV" is just another car
        frame.track_id[:2] = ["ego", "AV"]
    log = tmp_path / "ego.mcap"
    with open(log, "wb") as stream:
        writer = profile.ProfileWriter(stream, city="austin", log_id="ego", ego_track_id="ego")
        writer.write_map(road_lanes(), log_time_ns=frames[0].timestamp_ns)
        for frame in frames:
            writer.write_frame(frame)
        writer.finish()
    assert api.ingest_mcap([log], tmp_path / "e.duckdb").ingested == 2
    con = connect(tmp_path / "e.duckdb", read_only=True)
    try:
        focal = con.execute("select focal_track_id from scenarios order by start_timestamp_ns").fetchall()
    finally:
        con.close()
    assert focal[0] == ("AV",)  # closest to the ego at step 49 (19.9 m), the ego itself excluded
