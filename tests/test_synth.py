"""Tests for fmae_eval.synth (synthetic AV2 scenarios)."""

from __future__ import annotations

import json
import uuid
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from fmae_eval.synth import (
    CITIES,
    generate_scenario,
    iter_scenarios,
    write_synthetic_dataset,
)


def _files(root: Path, sid: str) -> tuple[Path, Path]:
    return root / sid / f"scenario_{sid}.parquet", root / sid / f"log_map_archive_{sid}.json"


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> tuple[Path, list[str]]:
    root = tmp_path_factory.mktemp("synth")
    seen: list[str] = []
    ids = write_synthetic_dataset(root, 8, seed=3, on_scenario=seen.append)
    assert seen == ids
    return root, ids


@pytest.fixture(scope="module")
def mix():
    """30 scenarios in memory (tables + behaviour labels)."""
    return [generate_scenario(i, seed=11) for i in range(30)]


def _arrays(table) -> dict[str, np.ndarray]:
    return {c: table.column(c).to_numpy(zero_copy_only=False) for c in table.column_names}


def test_layout_ids_and_av2_loaders(dataset):
    from av2.datasets.motion_forecasting.scenario_serialization import (
        load_argoverse_scenario_parquet,
    )
    from av2.geometry.interpolate import compute_midpoint_line
    from av2.map.map_api import ArgoverseStaticMap

    root, ids = dataset
    assert len(ids) == len(set(ids)) == 8
    assert sorted(p.name for p in root.iterdir()) == sorted(ids)
    for n, sid in enumerate(ids):
        assert uuid.UUID(sid).version == 4 and str(uuid.UUID(sid)) == sid
        scen_path, map_path = _files(root, sid)
        sc = load_argoverse_scenario_parquet(scen_path)
        assert sc.scenario_id == sid and len(sc.timestamps_ns) == 110
        assert sc.city_name in CITIES
        focal = next(t for t in sc.tracks if t.track_id == sc.focal_track_id)
        assert focal.category.value == 3 and len(focal.object_states) == 110
        am = ArgoverseStaticMap.from_json(map_path)
        assert am.log_id == sid
        assert 10 <= len(am.vector_lane_segments) <= 250
        near = am.get_nearby_lane_segments(np.array(focal.object_states[49].position), 50.0)
        assert near, "no lane near the focal agent"
        for ls in am.get_scenario_lane_segments() if n < 3 else near:
            assert len(ls.left_lane_boundary.xyz) >= 2 and len(ls.right_lane_boundary.xyz) >= 2
            c, width = compute_midpoint_line(ls.left_lane_boundary.xyz, ls.right_lane_boundary.xyz,
                                             num_interp_pts=20)
            assert np.isfinite(c).all() and 1.2 < width < 6.0
        assert am.vector_drivable_areas


def test_map_json_structure(dataset):
    root, ids = dataset
    counts = set()
    for sid in ids:
        data = json.loads(_files(root, sid)[1].read_text())
        assert list(data) == ["drivable_areas", "lane_segments", "pedestrian_crossings"]
        lanes = data["lane_segments"]
        for key, ls in lanes.items():
            assert key == str(ls["id"])
            assert {"centerline", "left_lane_boundary", "right_lane_boundary", "lane_type",
                    "is_intersection", "left_lane_mark_type", "right_lane_mark_type",
                    "successors", "predecessors", "left_neighbor_id",
                    "right_neighbor_id"} <= set(ls)
            for nb in ("left_neighbor_id", "right_neighbor_id"):
                assert ls[nb] is None or str(ls[nb]) in lanes
            for s in ls["successors"]:
                assert ls["id"] in lanes[str(s)]["predecessors"]
            counts.add((len(ls["left_lane_boundary"]), len(ls["right_lane_boundary"])))
        types = {ls["lane_type"] for ls in lanes.values()}
        assert "VEHICLE" in types
    assert len(counts) > 5, "boundary point counts should vary like AV2's"


def test_schema_matches_real_parquet(dataset, real_scenario_dir):
    real = pq.read_table(next(real_scenario_dir.glob("scenario_*.parquet")))
    root, ids = dataset
    for sid in ids[:3]:
        t = pq.read_table(_files(root, sid)[0])
        assert t.schema.names == real.schema.names
        assert [f.type for f in t.schema] == [f.type for f in real.schema]
        for tab in (t, real):
            a = _arrays(tab)
            for c in ("scenario_id", "start_timestamp", "end_timestamp", "num_timestamps",
                      "focal_track_id", "city", "map_id", "slice_id"):
                assert len(set(a[c].tolist())) == 1, c
            assert (a["observed"] == (a["timestep"] < 50)).all()
            assert a["num_timestamps"][0] == 110
            assert (a["end_timestamp"][0] - a["start_timestamp"][0]) == pytest.approx(10.9e9)


def test_deterministic(tmp_path, dataset):
    a = write_synthetic_dataset(tmp_path / "a", 3, seed=3)
    assert a == dataset[1][:3]  # scenario i does not depend on how many are written
    for sid in a:
        for f_new, f_old in zip(_files(tmp_path / "a", sid), _files(dataset[0], sid)):
            assert f_new.read_bytes() == f_old.read_bytes()
    assert write_synthetic_dataset(tmp_path / "b", 3, seed=4) != a


def test_tracks_and_categories(mix):
    for sc in mix:
        a = _arrays(sc.table)
        tid, ts, cat = a["track_id"], a["timestep"], a["object_category"]
        keys = list(zip(tid.tolist(), ts.tolist()))
        assert keys == sorted(keys) and len(set(keys)) == len(keys)
        tracks = sorted(set(tid.tolist()))
        assert 15 <= len(tracks) <= 80
        assert "AV" in tracks and all(t == "AV" or t.isdigit() for t in tracks)
        focal = a["focal_track_id"][0]
        assert set(tid[cat == 3].tolist()) == {focal}
        f = tid == focal
        assert ts[f].tolist() == list(range(110))
        fx, fy = a["position_x"][f], a["position_y"][f]
        assert np.hypot(fx[-1] - fx[0], fy[-1] - fy[0]) > 5.0  # the focal agent moves
        for t in tracks:
            m = tid == t
            c = set(cat[m].tolist())
            assert len(c) == 1 and len(set(a["object_type"][m].tolist())) == 1
            steps = ts[m]
            assert (np.diff(steps) == 1).all()
            if c & {1, 2, 3}:
                assert len(steps) == 110
            else:
                assert len(steps) < 110
        d = np.hypot(a["position_x"] - fx[49], a["position_y"] - fy[49])
        assert np.mean(d < 100) > 0.9 and d.max() < 300
    cats = np.concatenate([_arrays(sc.table)["object_category"] for sc in mix])
    assert {0, 1, 2, 3} <= set(cats.tolist())


def test_city_spread(mix):
    assert {sc.city for sc in mix} == set(CITIES)
    assert {"austin", "dearborn", "miami", "pittsburgh", "palo-alto",
            "washington-dc"} == set(CITIES)
    layouts = {sc.layout for sc in mix}
    assert {"straight", "curve", "intersection4"} <= layouts


def test_kinematics(mix):
    for sc in mix:
        a = _arrays(sc.table)
        for c in ("position_x", "position_y", "heading", "velocity_x", "velocity_y"):
            assert np.isfinite(a[c]).all()
        assert np.abs(a["heading"]).max() <= np.pi + 1e-9
        assert np.hypot(a["position_x"], a["position_y"]).max() > 50  # a city frame
        tid = a["track_id"]
        order = np.flatnonzero(np.r_[True, tid[1:] != tid[:-1], True])
        errs = []
        for i0, i1 in zip(order[:-1], order[1:]):
            x, y = a["position_x"][i0:i1], a["position_y"][i0:i1]
            vx, vy = a["velocity_x"][i0:i1], a["velocity_y"][i0:i1]
            speed = np.hypot(vx, vy)
            assert speed.max() < 40.0
            if i1 - i0 < 3:
                continue
            e = np.hypot(np.gradient(x, 0.1) - vx, np.gradient(y, 0.1) - vy)
            errs.append(e)
            assert e.max() < 1.5
            moving = speed > 3.0
            if moving.any():
                dh = np.angle(np.exp(1j * (np.arctan2(vy, vx) - a["heading"][i0:i1])))
                assert np.abs(dh[moving]).max() < 0.3
            if i1 - i0 >= 20:  # comfortable-ish accelerations (braking + turning < ~5 m/s^2)
                acc = np.hypot(np.diff(vx), np.diff(vy)) / 0.1
                assert np.percentile(acc, 95) < 10.0
        assert np.median(np.concatenate(errs)) < 0.2


def _heading_change(h: np.ndarray) -> float:
    return float(np.unwrap(h)[-1] - np.unwrap(h)[0])


def test_behaviour_mix_and_labels(mix):
    behaviours, types = set(), set()
    for sc in mix:
        a = _arrays(sc.table)
        for lab in sc.labels:
            behaviours.add(lab.behaviour)
            types.add(lab.object_type)
            if lab.category == 0:
                continue
            m = a["track_id"] == lab.track_id
            vx, vy = a["velocity_x"][m], a["velocity_y"][m]
            speed = np.hypot(vx, vy)
            dh = _heading_change(a["heading"][m])
            disp = np.hypot(np.ptp(a["position_x"][m]), np.ptp(a["position_y"][m]))
            if lab.behaviour == "turn_left":
                assert np.deg2rad(40) < dh < np.deg2rad(140), (sc.scenario_id, lab)
            elif lab.behaviour == "turn_right":
                assert -np.deg2rad(140) < dh < -np.deg2rad(40), (sc.scenario_id, lab)
            elif lab.behaviour == "brake_stop":
                assert speed[-5:].max() < 0.6 and speed.max() > 2.0, (sc.scenario_id, lab)
            elif lab.behaviour in ("parked", "static", "stopped"):
                assert disp < 0.6, (sc.scenario_id, lab)
    assert {"turn_left", "turn_right", "brake_stop", "lane_change_left", "lane_change_right",
            "parked", "cruise", "accelerate", "stopped", "walk", "cross"} <= behaviours
    assert {"vehicle", "pedestrian", "cyclist", "bus", "static"} <= types


def test_real_map_mode(tmp_path, real_map_files):
    from av2.datasets.motion_forecasting.scenario_serialization import (
        load_argoverse_scenario_parquet,
    )
    from av2.geometry.interpolate import compute_midpoint_line
    from av2.map.map_api import ArgoverseStaticMap
    from scipy.spatial import cKDTree

    map_file = real_map_files[0]
    real = ArgoverseStaticMap.from_json(map_file)
    centers = cKDTree(np.vstack([compute_midpoint_line(ls.left_lane_boundary.xyz,
                                                       ls.right_lane_boundary.xyz, 60)[0][:, :2]
                                 for ls in real.vector_lane_segments.values()]))
    ids = write_synthetic_dataset(tmp_path, 4, seed=5, map_path=map_file)
    labels = {sc.scenario_id: sc.labels for sc in iter_scenarios(4, 5, map_file)}
    assert list(labels) == ids
    for sid in ids:
        scen_path, map_path = _files(tmp_path, sid)
        sc = load_argoverse_scenario_parquet(scen_path)
        assert sc.city_name == "pittsburgh"  # from the map's file name (PIT)
        am = ArgoverseStaticMap.from_json(map_path)
        assert set(am.vector_lane_segments) == set(real.vector_lane_segments)
        by_id = {t.track_id: t for t in sc.tracks}
        for lab in labels[sid]:
            if lab.object_type not in ("vehicle", "bus") or lab.behaviour == "parked":
                continue
            xy = np.array([s.position for s in by_id[lab.track_id].object_states])
            d = centers.query(xy)[0]
            assert np.mean(d < 3.0) >= 0.9, (sid, lab)


def test_errors(tmp_path):
    blocker = tmp_path / "file.txt"
    blocker.write_text("x")
    with pytest.raises(ValueError, match="file.txt"):
        write_synthetic_dataset(blocker / "out", 1)
    with pytest.raises(ValueError, match="file.txt"):
        write_synthetic_dataset(blocker, 1)
    with pytest.raises(ValueError, match="missing.json"):
        write_synthetic_dataset(tmp_path / "o1", 1, map_path=tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="bad.json"):
        write_synthetic_dataset(tmp_path / "o2", 1, map_path=bad)
    bad.write_text(json.dumps({"drivable_areas": {}}))
    with pytest.raises(ValueError, match="lane_segments"):
        write_synthetic_dataset(tmp_path / "o3", 1, map_path=bad)
    with pytest.raises(ValueError):
        write_synthetic_dataset(tmp_path / "o4", -1)
    assert write_synthetic_dataset(tmp_path / "o5", 0) == []


def test_bad_map_is_rejected_before_writing(tmp_path):
    bad = tmp_path / "log_map_archive_x.json"
    bad.write_text(json.dumps({"lane_segments": {"1": {"id": 1}}}))
    with pytest.raises(ValueError, match="log_map_archive_x.json"):
        write_synthetic_dataset(tmp_path / "out", 2, map_path=bad)
    assert not (tmp_path / "out").exists()
