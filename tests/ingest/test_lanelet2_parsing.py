"""Lanelet2 maps whose elements do not parse (issue 22 #16, and #20's map where one node lacks its
local coordinates): each is one FmaeError line naming the file and the element, never a
ValueError or TypeError traceback, and `fmae ingest ros2` exits 2 with that line."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Callable
from pathlib import Path

import pytest
from typer.testing import CliRunner

from fmae_eval.cli import app
from fmae_eval.errors import FmaeError
from fmae_eval.ingest.lanelet2 import read_lanelet2
from fmae_eval.synth.ros2 import write_lanelet2
from tests.mcap.helpers import road_frames, road_lanes
from tests.ros2.helpers import lane_dicts, write_frames_bag

runner = CliRunner()


def _first(root: ET.Element, path: str) -> ET.Element:
    found = root.find(path)
    assert found is not None, path
    return found


def _local_x(root: ET.Element) -> ET.Element:
    return _first(root, "node/tag[@k='local_x']")


def _bad_local_x(root: ET.Element) -> str:
    _local_x(root).set("v", "12,5")
    return f"node {_first(root, 'node').get('id')} has local_x='12,5', not a number"


def _nan_local_y(root: ET.Element) -> str:
    _first(root, "node/tag[@k='local_y']").set("v", "nan")
    return f"node {_first(root, 'node').get('id')} has local_y='nan', not a finite number"


def _node_without_id(root: ET.Element) -> str:
    del root.findall("node")[2].attrib["id"]
    return "node #3 (in file order) has no id"


def _node_id_not_integer(root: ET.Element) -> str:
    _first(root, "node").set("id", "n1")
    return "node #1 (in file order) has id='n1', not an integer"


def _way_id_not_integer(root: ET.Element) -> str:
    _first(root, "way").set("id", "1.5")
    return "way #1 (in file order) has id='1.5', not an integer"


def _nd_without_ref(root: ET.Element) -> str:
    way = _first(root, "way")
    del _first(way, "nd").attrib["ref"]
    return f"way {way.get('id')}'s node reference #1 has no ref"


def _member_without_ref(root: ET.Element) -> str:
    relation = _first(root, "relation")
    del _first(relation, "member[@role='left']").attrib["ref"]
    return f"lanelet {relation.get('id')}'s left member has no ref"


def _lanelet_id_not_integer(root: ET.Element) -> str:
    _first(root, "relation").set("id", "L7")
    return "lanelet #1 (relation in file order) has id='L7', not an integer"


def _one_node_without_local_x(root: ET.Element) -> str:
    node = root.findall("node")[4]
    node.remove(_first(node, "tag[@k='local_x']"))
    total = len(root.findall("node"))
    return (f"1 of its {total} nodes (node {node.get('id')} first) have no local_x/local_y tags while the others "
            "have them")


BREAKS: dict[str, Callable[[ET.Element], str]] = {
    "non-numeric local_x": _bad_local_x, "non-finite local_y": _nan_local_y, "node without id": _node_without_id,
    "non-integer node id": _node_id_not_integer, "non-integer way id": _way_id_not_integer,
    "nd without ref": _nd_without_ref, "member without ref": _member_without_ref,
    "non-integer lanelet id": _lanelet_id_not_integer, "one node without local_x": _one_node_without_local_x,
}


def _broken_map(tmp_path: Path, name: str) -> tuple[Path, str]:
    good = tmp_path / "road.osm"
    write_lanelet2(lane_dicts(road_lanes()), good)
    tree = ET.parse(good)
    expected = BREAKS[name](tree.getroot())
    path = tmp_path / "broken.osm"
    tree.write(path)
    return path, expected


@pytest.mark.parametrize("name", list(BREAKS))
def test_an_element_that_does_not_parse_is_one_line(tmp_path: Path, name: str) -> None:
    path, expected = _broken_map(tmp_path, name)
    with pytest.raises(FmaeError) as failure:
        read_lanelet2(path)
    message = str(failure.value)
    assert message.startswith(f"{path}: {expected}") and "\n" not in message, message


def test_one_node_without_local_x_with_an_origin_is_projected(tmp_path: Path) -> None:
    """The mixed map still reads with --map-origin (every node's lat/lon projected), as before."""
    path, _ = _broken_map(tmp_path, "one node without local_x")
    assert len(read_lanelet2(path, (0.0, 0.0)).lanes) == len(road_lanes())


@pytest.mark.parametrize("name", ["member without ref", "non-numeric local_x"])
def test_ingest_ros2_with_such_a_map_exits_2_in_one_line(tmp_path: Path, name: str) -> None:
    path, expected = _broken_map(tmp_path, name)
    bag = write_frames_bag(road_frames(120), tmp_path / "road.mcap")
    result = runner.invoke(app, ["ingest", "ros2", str(bag), "--map", str(path), "--db", str(tmp_path / "x.duckdb"),
                                 "--city", "austin"])
    assert result.exit_code == 2, result.output
    assert f"{path}: {expected}" in result.output and "Traceback" not in result.output
    assert result.exception is None or isinstance(result.exception, SystemExit)
