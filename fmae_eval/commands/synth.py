"""`fmae synth`: synthetic scenarios in the exact Argoverse 2 on-disk format, or a drive log in the fmae MCAP profile."""

from __future__ import annotations

import enum
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.markup import escape

from fmae_eval.commands.common import console, err_console, fail, user_errors
from fmae_eval.progress import rate_progress


class SynthFormat(str, enum.Enum):
    """`--format`: AV2 scenario folders, or one drive log as MCAP."""
    av2 = "av2"  # scenario folders (parquet + map JSON)
    mcap = "mcap"  # one drive log in the fmae profile


def synth(
    out: Annotated[Path, typer.Option("--out", help="av2: folder to write <id>/scenario_<id>.parquet and map files "
                                      "into; mcap: the log file to write (e.g. drive.mcap).")],
    num: Annotated[Optional[int], typer.Option("--num", help="av2: number of scenarios.", min=1)] = None,
    seed: Annotated[int, typer.Option(help="Random seed; the same seed writes the same files.")] = 0,
    map_path: Annotated[
        Optional[Path],
        typer.Option("--map", help="av2: a real AV2 log_map_archive_*.json whose lanes the agents drive on "
                     "(default: procedural maps).", exists=True, dir_okay=False),
    ] = None,
    output_format: Annotated[
        SynthFormat, typer.Option("--format", help="av2: scenario folders; mcap: one drive log (needs --duration).")
    ] = SynthFormat.av2,
    duration: Annotated[
        Optional[float], typer.Option("--duration", help="mcap: seconds of driving (10 frames per second).", min=0.1)
    ] = None,
    city: Annotated[Optional[str], typer.Option(help="mcap: the log's city (default: one of the six, by seed).")] = None,
) -> None:
    """Write synthetic driving data: AV2 scenarios that the av2 API loads like real ones, or a drive log.

    av2 (`--num N`): procedural roads (straight, curved, multi-lane, intersections with turn lanes)
    or the lanes of a real map; vehicles cruising, accelerating, braking, turning, changing lanes
    and parked, pedestrians and cyclists; a focal track observed for all 110 steps; the six AV2 cities.

    mcap (`--format mcap --duration SECONDS`): the ego driving laps of a procedural ring road with
    two lanes each way, among traffic in every lane, parked vehicles and pedestrians, as one MCAP
    log in the fmae profile (frames at 10 Hz, the ring's lane map, fmae metadata) that
    `fmae ingest mcap` reads.
    """
    if output_format is SynthFormat.mcap:
        if duration is None or num is not None or map_path is not None:
            fail("--format mcap takes --duration SECONDS (not --num or --map)")
        _drive(out, duration, seed, city)
        return
    if num is None or duration is not None:
        fail("--format av2 takes --num N (--duration is for --format mcap)")
    from fmae_eval import api

    with user_errors(interrupted="the scenarios written so far are kept, the last may be incomplete; the same "
                     "command writes the same files again"):
        try:
            with rate_progress("scenarios", err_console) as progress:
                task = progress.add_task("synth", total=num)
                ids = api.synth_scenarios(out, num, seed=seed, map_path=map_path,
                                              on_scenario=lambda _id: progress.advance(task))
        except ValueError as exc:
            fail(escape(str(exc)))
    console.print(f"wrote {len(ids)} scenarios to {escape(str(out))}")


def _drive(out: Path, duration: float, seed: int, city: str | None) -> None:
    from fmae_eval import api

    try:
        with rate_progress("frames", err_console) as progress:
            task = progress.add_task("synth mcap", total=round(duration * 10))
            log = api.synth_drive(out, duration, seed=seed, city=city,
                                      on_frame=lambda _k: progress.advance(task))
    except ValueError as exc:
        fail(escape(str(exc)))
    console.print(f"wrote {log.frames} frames ({log.frames / 10:.0f} s, city {escape(log.city)}, log id "
                  f"{escape(log.log_id)}, {log.lane_segments} lane segments) to {escape(str(out))}")
