"""`write_synthetic_dataset`: write N synthetic scenarios as AV2 forecasting files."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path

import pyarrow.parquet as pq

from .realmap import load_real_map
from .scenario import SynthScenario, generate_scenario


def _check_out_dir(out_dir: Path) -> None:
    if out_dir.exists() and not out_dir.is_dir():
        raise ValueError(f"{out_dir}: output path exists and is not a directory; "
                         f"pass a directory to write the scenarios into")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".fmae_synth_probe_", dir=out_dir)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise ValueError(f"{out_dir}: output directory is not writable ({e.strerror or e}); "
                         f"choose a directory you can write to") from None


def iter_scenarios(num: int, seed: int = 0, map_path: Path | None = None
                   ) -> Iterator[SynthScenario]:
    """Scenarios 0..num-1 in memory (same content as write_synthetic_dataset writes).

    The map file is validated immediately (ValueError), scenarios are generated lazily.
    """
    path = Path(map_path) if map_path is not None else None
    real_map = load_real_map(path) if path is not None else None
    return (generate_scenario(i, seed, real_map=real_map, map_path=path) for i in range(int(num)))


def write_synthetic_dataset(out_dir: Path, num: int, seed: int = 0, map_path: Path | None = None,
                            on_scenario: Callable[[str], None] | None = None) -> list[str]:
    """Writes `num` scenarios as out_dir/<scenario_id>/scenario_<scenario_id>.parquet and
    out_dir/<scenario_id>/log_map_archive_<scenario_id>.json; returns the scenario ids in order.
    on_scenario(scenario_id) is called after each scenario is written (for a progress bar).

    Same (num, seed, map_path) -> byte-identical files; scenario i does not depend on num.
    With map_path (an AV2 log_map_archive_*.json), agents are placed on that map's lanes and
    each scenario's map file is that map (with forecasting-style centerlines added).
    Raises ValueError if out_dir cannot be written or map_path is not a valid AV2 map.
    """
    if int(num) < 0:
        raise ValueError(f"number of scenarios must be >= 0, got {num}")
    out_dir = Path(out_dir)
    scenarios = iter_scenarios(int(num), seed, map_path)  # validates map_path first
    _check_out_dir(out_dir)
    ids: list[str] = []
    for scenario in scenarios:
        folder = out_dir / scenario.scenario_id
        try:
            folder.mkdir(exist_ok=True)
            # snappy + PLAIN encoding like the released files; no column statistics or
            # ARROW:schema blob (types come from the parquet logical types), for speed
            pq.write_table(scenario.table, folder / f"scenario_{scenario.scenario_id}.parquet",
                           compression="snappy", use_dictionary=False, write_statistics=False,
                           store_schema=False)
            (folder / f"log_map_archive_{scenario.scenario_id}.json").write_bytes(scenario.map_json)
        except OSError as e:
            raise ValueError(f"{folder}: cannot write scenario files ({e.strerror or e}); "
                             f"check free space and permissions of {out_dir}") from None
        ids.append(scenario.scenario_id)
        if on_scenario is not None:
            on_scenario(scenario.scenario_id)
    return ids
