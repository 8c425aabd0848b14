"""The split discovery gives each scenario: the nearest train/val/test folder from the scenario's own folder up
to the path given (included), never one above it (a scenario folder or file given alone is "unsplit");
`--split` wins; else "unsplit"."""

from __future__ import annotations

from pathlib import Path

import pytest

from fmae_eval.sources.av2.discover import discover_av2


def _scenario(folder: Path, scenario_id: str) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    parquet = folder / f"scenario_{scenario_id}.parquet"
    parquet.write_bytes(b"")  # discovery reads names only
    (folder / f"log_map_archive_{scenario_id}.json").write_bytes(b"{}")
    return parquet


@pytest.mark.parametrize("given, expected", [
    ("av2", {"a": "train", "b": "val", "c": "unsplit"}),  # an AV2 root: the split folders below it
    ("av2/train", {"a": "train"}),  # a split folder given: its own name counts
    ("av2/train/a", {"a": "unsplit"}),  # a scenario folder given: the split folder above it is not looked at
    ("av2/val/b/scenario_b.parquet", {"b": "unsplit"}),  # a file given: its folder is the root
])
def test_split_is_the_nearest_split_folder_up_to_the_path_given(tmp_path: Path, given: str,
                                                               expected: dict[str, str]) -> None:
    _scenario(tmp_path / "av2" / "train" / "a", "a")
    _scenario(tmp_path / "av2" / "val" / "b", "b")
    _scenario(tmp_path / "av2" / "other" / "c", "c")
    found = {s.scenario_id: s.split for s in discover_av2([tmp_path / given])}
    assert found == expected


def test_a_split_folder_above_the_path_given_is_not_the_split(tmp_path: Path) -> None:
    """The walk stops at the path given: `train/` above it says nothing of what the user pointed at."""
    _scenario(tmp_path / "train" / "mine" / "x", "x")
    _scenario(tmp_path / "train" / "mine" / "nested" / "y", "y")
    found = {s.scenario_id: s.split for s in discover_av2([tmp_path / "train" / "mine"])}
    assert found == {"x": "unsplit", "y": "unsplit"}
    assert {s.split for s in discover_av2([tmp_path / "train" / "mine"], split="chosen")} == {"chosen"}
