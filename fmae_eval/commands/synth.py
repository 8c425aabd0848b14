"""`fmae synth`: synthetic scenarios in the exact Argoverse 2 on-disk format."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.markup import escape

from fmae_eval.commands.common import console, err_console, fail, user_errors
from fmae_eval.progress import rate_progress


def synth(
    out: Annotated[Path, typer.Option("--out", help="Folder to write <id>/scenario_<id>.parquet and map files into.",
                                      file_okay=False)],
    num: Annotated[int, typer.Option("--num", help="Number of scenarios.", min=1)],
    seed: Annotated[int, typer.Option(help="Random seed; the same seed writes the same files.")] = 0,
    map_path: Annotated[
        Optional[Path],
        typer.Option("--map", help="A real AV2 log_map_archive_*.json whose lanes the agents drive on "
                     "(default: procedural maps).", exists=True, dir_okay=False),
    ] = None,
) -> None:
    """Write synthetic motion-forecasting scenarios that the av2 API loads like real ones.

    Procedural roads (straight, curved, multi-lane, intersections with turn lanes) or the lanes
    of a real map; vehicles cruising, accelerating, braking, turning, changing lanes and parked,
    pedestrians and cyclists; a focal track observed for all 110 steps; the six AV2 cities.
    """
    from fmae_eval.synth import write_synthetic_dataset

    with user_errors(interrupted="the scenarios written so far are kept, the last may be incomplete; the same "
                     "command writes the same files again"):
        try:
            with rate_progress("scenarios", err_console) as progress:
                task = progress.add_task("synth", total=num)
                ids = write_synthetic_dataset(out, num, seed=seed, map_path=map_path,
                                              on_scenario=lambda _id: progress.advance(task))
        except ValueError as exc:
            fail(str(exc))
    console.print(f"wrote {len(ids)} scenarios to {escape(str(out))}")
