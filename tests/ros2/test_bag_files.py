"""The files a ROS 2 bag names (issue 22, items 3 and 12): a rosbag2 metadata.yaml may list only
regular files inside its own folder, links resolved; a metadata.yaml or a map that is a FIFO, a
device or too large is refused. Each bad bag is one ingest_errors row naming the bag and the path,
the good bag beside them is ingested, and nothing blocks (every command runs with a timeout)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from fmae_eval.files import METADATA_SIZE_LIMIT_BYTES
from fmae_eval.synth.ros2 import write_lanelet2, write_metadata
from tests.consistency import assert_consistent
from tests.helpers import query_rows, run_fmae
from tests.mcap.helpers import road_frames, road_lanes
from tests.ros2.helpers import lane_dicts, write_frames_bag

FRAMES = 300



def _bag(folder: Path, listed: list[str] | None = None) -> Path:
    """A rosbag2 folder holding a good `<name>_0.mcap`, its metadata.yaml listing `listed` (default: that file)."""
    folder.mkdir()
    own = f"{folder.name}_0.mcap"
    write_frames_bag(road_frames(FRAMES), folder / own)
    write_metadata(folder, listed if listed is not None else [own])
    return folder


@pytest.fixture
def road_map(tmp_path: Path) -> Path:
    osm = tmp_path / "road.osm"
    write_lanelet2(lane_dicts(road_lanes()), osm)
    return osm


def test_a_bag_names_only_regular_files_in_its_folder(tmp_path: Path, road_map: Path) -> None:
    bags = tmp_path / "bags"
    bags.mkdir()
    write_frames_bag(road_frames(FRAMES), tmp_path / "plain.mcap")  # a good log, outside every bag
    good = _bag(bags / "good")
    parent = _bag(bags / "parent", ["../../plain.mcap"])
    absolute = _bag(bags / "absolute", ["/etc/hostname"])
    linked = _bag(bags / "linked", ["inside.mcap"])
    (linked / "inside.mcap").symlink_to(tmp_path / "plain.mcap")  # a link that leaves the folder
    piped = _bag(bags / "piped", ["piped_0.mcap", "fifo.mcap"])
    os.mkfifo(piped / "fifo.mcap")
    nested = _bag(bags / "nested", [["piped_0.mcap"]])  # an entry that is not a file name
    db = tmp_path / "bags.duckdb"
    done = run_fmae("ingest", "ros2", *(str(b) for b in (good, parent, absolute, linked, piped, nested)),
                    "--map", str(road_map), "--db", str(db), "--city", "austin", timeout_s=180)
    assert done.returncode == 1, done.stderr
    errors = dict(query_rows(db, "select source_uri, error from ingest_errors"))
    assert set(errors) == {str(b) for b in (parent, absolute, linked, piped, nested)}, errors
    for bag, named in ((parent, "../../plain.mcap"), (absolute, "/etc/hostname"), (linked, "inside.mcap")):
        assert f"metadata.yaml of {bag} lists {named}" in errors[str(bag)] and "outside the bag's folder" in errors[
            str(bag)], errors[str(bag)]
    assert str(piped / "fifo.mcap") in errors[str(piped)] and "a FIFO" in errors[str(piped)], errors[str(piped)]
    assert "where a list of file names is expected" in errors[str(nested)], errors[str(nested)]
    assert all("\n" not in e for e in errors.values())
    uris = [s for (s,) in query_rows(db, "select source_uri from scenarios")]
    assert uris and all(s.startswith(f"{good}#") for s in uris), uris  # the good bag still landed, alone
    assert_consistent(db)


@pytest.mark.parametrize("kind", ["fifo", "device", "too large"])
def test_a_metadata_yaml_that_is_not_a_small_regular_file_is_refused(tmp_path: Path, road_map: Path,
                                                                      kind: str) -> None:
    bag = _bag(tmp_path / "bag")
    metadata = bag / "metadata.yaml"
    metadata.unlink()
    if kind == "fifo":
        os.mkfifo(metadata)
    elif kind == "device":
        metadata.symlink_to("/dev/zero")
    else:
        with open(metadata, "wb") as stream:
            stream.truncate(METADATA_SIZE_LIMIT_BYTES + 1)  # sparse: no disk, only the size
    db = tmp_path / "meta.duckdb"
    done = run_fmae("ingest", "ros2", str(bag), "--map", str(road_map), "--db", str(db), "--city", "austin")
    assert done.returncode == 1, done.stderr
    (uri, error), = query_rows(db, "select source_uri, error from ingest_errors")
    assert uri == str(bag) and f"metadata.yaml of {bag} cannot be read" in error, error
    assert {"fifo": "a FIFO", "device": "a character device", "too large": "larger than 1 MiB"}[kind] in error
    assert_consistent(db)


@pytest.mark.parametrize("kind", ["fifo", "device"])
def test_a_lanelet2_map_that_is_not_a_regular_file_is_one_line(tmp_path: Path, kind: str) -> None:
    bag = write_frames_bag(road_frames(FRAMES), tmp_path / "drive.mcap")
    osm = tmp_path / "map.osm"
    if kind == "fifo":
        os.mkfifo(osm)
    else:
        osm.symlink_to("/dev/zero")
    done = run_fmae("ingest", "ros2", str(bag), "--map", str(osm), "--db", str(tmp_path / "m.duckdb"),
                    "--city", "austin")
    assert done.returncode == 2, done.stderr
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "not a readable Lanelet2 OSM file" in lines[0] and "not a regular file" in lines[0], lines
