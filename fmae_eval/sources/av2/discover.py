"""Finding AV2 scenario files under the paths a user gives `fmae ingest av2`."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from fmae_eval.errors import FmaeError
from fmae_eval.failures import IngestFailure
from fmae_eval.files import display_path
from fmae_eval.ingest.tables import UNSPLIT

AV2_SPLIT_NAMES = ("train", "val", "test")
SCENARIO_PREFIX = "scenario_"
MAP_PREFIX = "log_map_archive_"
EXPECTED_LAYOUT = (
    "expected <dir>/scenario_<id>.parquet with log_map_archive_<id>.json beside it, "
    "a split folder of such dirs, or an AV2 root with train/ val/ test/"
)


@dataclass(frozen=True)
class ScenarioSource:
    """One scenario on disk: its tracks file, its map file (None if absent) and split."""

    scenario_id: str
    parquet_path: Path
    map_path: Path | None
    split: str


def _map_for(parquet: Path, scenario_id: str) -> Path | None:
    exact = parquet.parent / f"{MAP_PREFIX}{scenario_id}.json"
    if exact.exists():
        return exact
    others = sorted(parquet.parent.glob(f"{MAP_PREFIX}*.json"))
    return others[0] if len(others) == 1 else None


def _split_for(parquet: Path, root: Path, split: str | None) -> str:
    """The nearest folder named train/val/test from the file's folder up to `root` (included), else
    "unsplit"; walked on the path's parts (a Path per level costs more than the rest of discovery)."""
    if split is not None:
        return split
    parts, root_parts = parquet.parent.parts, root.parts
    for depth in range(len(parts), 0, -1):
        if parts[depth - 1] in AV2_SPLIT_NAMES:
            return parts[depth - 1]
        if parts[:depth] == root_parts:
            break
    return UNSPLIT


def _parquets_under(path: Path) -> list[Path]:
    if path.is_file():
        return [path]
    found: list[Path] = []
    for pattern in ("scenario_*.parquet", "*/scenario_*.parquet", "*/*/scenario_*.parquet"):
        found.extend(path.glob(pattern))
    return sorted(found)


def discover_av2(paths: list[Path], split: str | None = None) -> list[ScenarioSource]:
    """All scenarios under `paths` (scenario dirs, split dirs, AV2 roots or parquet files).

    The split is `split` when given, else the nearest enclosing folder named train/val/test,
    else "unsplit". Raises FmaeError when a path does not exist or nothing matched.
    """
    sources: list[ScenarioSource] = []
    for path in paths:
        if not path.exists():
            raise FmaeError(f"{path}: no such file or folder; {EXPECTED_LAYOUT}")
        path = Path(os.path.abspath(path))
        parquets = _parquets_under(path)
        if not parquets:
            raise FmaeError(f"{path}: no scenario_<id>.parquet found; {EXPECTED_LAYOUT}")
        root = path if path.is_dir() else path.parent
        for parquet in parquets:
            name = parquet.name
            if not (name.startswith(SCENARIO_PREFIX) and name.endswith(".parquet")):
                raise FmaeError(f"{parquet}: not an AV2 scenario file; {EXPECTED_LAYOUT}")
            scenario_id = name[len(SCENARIO_PREFIX) : -len(".parquet")]
            sources.append(
                ScenarioSource(scenario_id, parquet, _map_for(parquet, scenario_id), _split_for(parquet, root, split))
            )
    return sources


def _is_text(path: Path) -> bool:
    try:
        str(path).encode("utf-8")
    except UnicodeEncodeError:  # the OS gave bytes that are not UTF-8 (decoded as surrogates)
        return False
    return True


def unusable_name(source: ScenarioSource) -> IngestFailure | None:
    """A discover failure when a path of the scenario is not UTF-8 text, which the database's
    text columns (source_uri, map_uri, scenario_id) cannot hold; None when it is usable."""
    for path in (source.parquet_path, source.map_path):
        if path is not None and not _is_text(path):
            return IngestFailure(
                display_path(source.parquet_path),
                display_path(source.scenario_id),
                "discover",
                f"the path {display_path(path)} is not valid UTF-8 (shown with \\x escapes); rename it",
            )
    return None
