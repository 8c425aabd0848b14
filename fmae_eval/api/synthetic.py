"""Data the project makes itself: `synth_scenarios` (AV2 scenario folders) and `synth_drive` (one drive
as an MCAP log in the fmae profile); what `fmae synth` runs."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from fmae_eval.synth.drive import DriveLog


def synth_scenarios(out: str | Path, num: int, *, seed: int = 0, map_path: str | Path | None = None,
                    on_scenario: Callable[[str], None] | None = None) -> list[str]:
    """`num` synthetic AV2 scenarios written into the folder `out` (on the lanes of the real map
    `map_path`, or procedural roads); the same seed writes the same files. Returns their ids;
    raises ValueError for arguments it cannot honour."""
    from fmae_eval.synth import write_synthetic_dataset

    return write_synthetic_dataset(Path(out), num, seed=seed, map_path=None if map_path is None else Path(map_path),
                                   on_scenario=on_scenario)


def synth_drive(out: str | Path, duration_s: float, *, seed: int = 0, city: str | None = None,
                on_frame: Callable[[int], None] | None = None) -> "DriveLog":
    """A synthetic drive of `duration_s` seconds written to `out` as one MCAP log (10 Hz frames, the
    ring road's lane map, fmae metadata); raises ValueError for arguments it cannot honour."""
    from fmae_eval.synth.drive import write_synthetic_log

    return write_synthetic_log(Path(out), duration_s, seed=seed, city=city, on_frame=on_frame)
