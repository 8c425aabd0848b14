"""`fmae ingest av2|mcap|ros2|womd`: Argoverse 2 scenario files, MCAP drive logs, ROS 2 bags and Waymo Open
Motion Dataset files into the raw tables."""

from __future__ import annotations

import contextlib
import signal
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Optional

import typer
from rich.markup import escape

from fmae_eval.commands.common import console, err_console, fail, user_errors
from fmae_eval.commands.options import DbOption, RayAddressOption, RayCpusOption
from fmae_eval.defaults import INGEST_MEMORY_LIMIT, MCAP_MAP_TOPIC, MCAP_OBJECTS_TOPIC, WOMD_CITY
from fmae_eval.progress import rate_progress
from fmae_eval.stopping import EXIT_BY_SIGNAL_BASE, WorkStopped

if TYPE_CHECKING:
    from fmae_eval.api.steps import IngestSummary

# `--engine ray` (docs/cluster.md): the options of every ingest command that has the Ray engine
EngineOption = Annotated[str, typer.Option(help="Where the inputs are read: local (this machine) or ray (Ray tasks; "
                                           "needs the ray extra, see docs/cluster.md); the database is written here either way.")]

app = typer.Typer(help="Read driving data into the raw DuckDB tables.", no_args_is_help=True,
                  rich_markup_mode="markdown")

EXIT_SOME_FAILED = 1
SHOWN_FAILURES = 5


def print_summary(summary: "IngestSummary", db: Path, seconds: float, what: str = "scenarios") -> None:
    """Prints the ingest's counts and rate, its notes and the first failures, and how to list them all."""
    rate = f" in {seconds:.1f} s ({summary.ingested / seconds:.0f} {what}/s)" if summary.ingested and seconds else ""
    if summary.frames and seconds:
        rate += f", {summary.frames} frames ({summary.frames / seconds:.0f} frames/s)"
    label = "ingested" if what == "scenarios" else f"{what} ingested"
    parts = [f"[green]{summary.ingested} {label}[/]{rate}"]
    if summary.inference_only:
        parts.append(f"{summary.inference_only} without a future (inference only)")
    if summary.no_focal:
        parts.append(f"{summary.no_focal} windows without an eligible focal track (not written)")
    if summary.skipped_present:
        parts.append(f"{summary.skipped_present} already present (use --replace to re-ingest)")
    if summary.failed:
        stages = ", ".join(f"{n} {stage}" for stage, n in sorted(summary.failures_by_stage().items()))
        parts.append(f"[red]{summary.failed} failed[/] ({stages})")
    console.print(" · ".join(parts))
    for note in summary.notes:
        err_console.print(f"  {escape(note)}", highlight=False, soft_wrap=True)
    for failure in summary.failures[:SHOWN_FAILURES]:
        err_console.print(
            f"  [red]✗[/] {escape(failure.source_uri)}: {escape(failure.error)}", highlight=False, soft_wrap=True
        )
    if summary.failed:
        more = f" ({summary.failed - SHOWN_FAILURES} more)" if summary.failed > SHOWN_FAILURES else ""
        err_console.print(
            f"  all failures{more}: fmae sql \"select * from ingest_errors\" --db {escape(str(db))}", highlight=False
        )


@app.command("av2")
def av2(
    paths: Annotated[
        list[Path],
        typer.Argument(
            help="Scenario folders (`scenario_<id>.parquet` + `log_map_archive_<id>.json`), split folders of them, "
            "or an AV2 root holding `train/ val/ test/`.",
            show_default=False,
        ),
    ],
    db: DbOption,
    split: Annotated[
        Optional[str],
        typer.Option(help="Split name for every scenario; default: the enclosing train/val/test folder, else 'unsplit'."),
    ] = None,
    replace: Annotated[bool, typer.Option("--replace", help="Re-ingest scenarios already in the database.")] = False,
    workers: Annotated[int, typer.Option(help="Reader processes; 0 = one per CPU core.", min=0)] = 0,
    batch_size: Annotated[int, typer.Option(help="Scenarios per write transaction.", min=1)] = 256,
    memory_limit: Annotated[
        str, typer.Option(help="DuckDB's buffer pool during ingest (e.g. 128MB, 1GB); memory stays flat at about this plus the readers.")
    ] = INGEST_MEMORY_LIMIT,
    shard: Annotated[Optional[str], typer.Option(help="I/N: only shard I (0..N-1) of the inputs, split by scenario id; "
                                                 "ingest each shard into its own --db, then `fmae merge`.")] = None,
    engine: EngineOption = "local",
    ray_address: RayAddressOption = None,
    ray_cpus: RayCpusOption = 0,
) -> None:
    """Ingest Argoverse 2 motion-forecasting scenarios into DuckDB.

    Each scenario lands whole or not at all; one already present is skipped unless --replace.
    Bad input (unreadable parquet, missing or malformed map, missing columns, no focal track,
    focal track not observed at the current step, non-finite values, duplicate rows) never stops
    the run: each case is recorded in the ingest_errors table with the file and a reason.

    Ctrl-C (or SIGTERM) stops the run after the batch being written; the scenarios committed
    are kept, and running the same command again goes on from there.

    Exit codes: 0 every scenario ingested or already present; 1 some scenarios failed (see
    ingest_errors); 2 nothing matched, the database could not be opened, or it could not be
    written (a full disk); 130 interrupted (Ctrl-C); 143 stopped by SIGTERM.
    """
    from fmae_eval import api

    _run_and_report(db, "scenarios", "ingest av2", "scenarios", lambda found, advance: api.ingest(
        paths, db, split=split, replace=replace, workers=workers, batch_size=batch_size, memory_limit=memory_limit,
        shard=shard, engine=engine, ray_address=ray_address, ray_cpus=ray_cpus, on_start=found, on_progress=advance))


def _run_and_report(db: Path, unit: str, description: str, what: str,
                    ingest: Callable[[Callable, Callable], "IngestSummary"]) -> None:
    """Every ingest command's run: `ingest(found, advance)` under the progress bar, Ctrl-C and
    SIGTERM as one line, then the summary and the exit code."""
    try:
        with user_errors(), _progress_once_found(unit, description) as (found, advance):
            summary = ingest(found, advance)
    except WorkStopped as stopped:  # the ingest's IngestStopped
        fail(escape(str(stopped)), stopped.exit_code)
    except KeyboardInterrupt:  # before the ingest itself began
        fail(f"interrupted (Ctrl-C) before any {what.removesuffix('s')} was written",
             EXIT_BY_SIGNAL_BASE + signal.SIGINT)
    print_summary(summary, db, summary.seconds, what=what)
    if summary.failed:
        raise typer.Exit(EXIT_SOME_FAILED)


@contextlib.contextmanager
def _progress_once_found(unit: str, description: str):
    """(found(total), advance(n)): the bar appears once the options are checked and the inputs found."""
    progress = rate_progress(unit, err_console)
    tasks = []

    def found(total: int | None) -> None:
        progress.start()
        tasks.append(progress.add_task(description, total=total))

    try:
        yield found, lambda n: progress.advance(tasks[0], n)
    finally:
        if tasks:
            progress.stop()


@app.command("mcap")
def mcap(
    logs: Annotated[
        list[Path],
        typer.Argument(help="MCAP drive logs (`.mcap`) in the fmae profile, or folders of them.", show_default=False),
    ],
    db: DbOption,
    split: Annotated[Optional[str], typer.Option(help="Split name of every window (default: 'unsplit').")] = None,
    stride: Annotated[
        int, typer.Option(help="10 Hz steps from one window's start to the next (50 = 5 s; 110 = no overlap).", min=1)
    ] = 50,
    focal: Annotated[
        str,
        typer.Option(help="Focal track of each window: auto (a moving vehicle observed at all its steps, the "
                     "closest to the ego at step 49; see the README) or a track id."),
    ] = "auto",
    city: Annotated[Optional[str], typer.Option(help="City of every window (default: the log's fmae metadata).")] = None,
    objects_topic: Annotated[str, typer.Option(help="Topic of the tracked-object frames.")] = MCAP_OBJECTS_TOPIC,
    map_topic: Annotated[str, typer.Option(help="Topic of the lane map.")] = MCAP_MAP_TOPIC,
    map_file: Annotated[
        Optional[Path],
        typer.Option("--map", help="A Lanelet2 OSM map for every window, for logs that carry no map (the map topic "
                     "is then not read).", dir_okay=False),
    ] = None,
    map_origin: Annotated[
        Optional[str], typer.Option(help="LAT,LON origin of a Lanelet2 map whose nodes have no local_x/local_y tags "
                                    "(UTM around it).")
    ] = None,
    replace: Annotated[bool, typer.Option("--replace", help="Re-ingest windows already in the database.")] = False,
    batch_size: Annotated[int, typer.Option(help="Windows per write transaction.", min=1)] = 64,
    memory_limit: Annotated[
        str, typer.Option(help="DuckDB's buffer pool during ingest (e.g. 128MB, 1GB).")
    ] = INGEST_MEMORY_LIMIT,
    engine: EngineOption = "local",
    ray_address: RayAddressOption = None,
    ray_cpus: RayCpusOption = 0,
) -> None:
    """Ingest MCAP drive logs: each log is cut into scenario windows that land beside AV2 scenarios.

    Frames are aligned to 10 Hz (the nearest frame within 30 ms of each step; a step without one is
    unobserved). Windows are 110 steps (50 history + 60 future) every --stride steps, plus one
    inference-only window of the log's last 50 steps. Each window's map is the log's lane map
    cropped to 200 m around its focal track. A window is one scenario (source 'mcap'): the
    same tables, checks, ingest_errors rows and batches as `fmae ingest av2`; its id comes from
    the log id and the window's start, so ingesting a log again skips what is there.

    A damaged log (truncated, corrupt, log times going back, a schema fmae does not read) keeps
    every window before the damage and is named with where it stopped, in ingest_errors.

    Exit codes as `fmae ingest av2`: 0 all windows ingested or present; 1 some windows or logs
    failed; 2 nothing to read or the database could not be used; 130 Ctrl-C; 143 SIGTERM.
    """
    from fmae_eval import api

    _run_and_report(db, "frames", "ingest mcap", "windows", lambda found, advance: api.ingest_mcap(
        logs, db, split=split, stride=stride, focal=focal, city=city, objects_topic=objects_topic,
        map_topic=map_topic, map_path=map_file, map_origin=map_origin, replace=replace, batch_size=batch_size,
        memory_limit=memory_limit, engine=engine, ray_address=ray_address, ray_cpus=ray_cpus, on_start=found,
        on_progress=advance))


@app.command("ros2")
def ros2(
    bags: Annotated[
        list[Path],
        typer.Argument(help="ROS 2 bags: `.mcap` or `.db3` files, rosbag2 folders (metadata.yaml + their files), or "
                       "folders of them.", show_default=False),
    ],
    map_file: Annotated[
        Path, typer.Option("--map", help="The Lanelet2 OSM map of the drive (as Autoware loads it).", dir_okay=False,
                           show_default=False)
    ],
    db: DbOption,
    map_origin: Annotated[
        Optional[str], typer.Option(help="LAT,LON origin of a map whose nodes have no local_x/local_y tags (UTM "
                                    "around it); e.g. 35.6812,139.7671.")
    ] = None,
    objects_topic: Annotated[
        str, typer.Option(help="Topic of autoware_perception_msgs/TrackedObjects (or autoware_auto's).")
    ] = "/perception/object_recognition/tracking/objects",
    ego_topic: Annotated[str, typer.Option(help="Topic of the ego's nav_msgs/Odometry (track AV).")
                         ] = "/localization/kinematic_state",
    map_frame: Annotated[str, typer.Option(help="The frame positions must be in (header.frame_id).")] = "map",
    city: Annotated[Optional[str], typer.Option(help="City of every window (default: the map file's name).")] = None,
    split: Annotated[Optional[str], typer.Option(help="Split name of every window (default: 'unsplit').")] = None,
    stride: Annotated[
        int, typer.Option(help="10 Hz steps from one window's start to the next (50 = 5 s; 110 = no overlap).", min=1)
    ] = 50,
    focal: Annotated[
        str, typer.Option(help="Focal track of each window: auto (as `fmae ingest mcap`) or a track id (an object's "
                          "UUID, 8-4-4-4-12 hex).")
    ] = "auto",
    replace: Annotated[bool, typer.Option("--replace", help="Re-ingest windows already in the database.")] = False,
    batch_size: Annotated[int, typer.Option(help="Windows per write transaction.", min=1)] = 64,
    memory_limit: Annotated[
        str, typer.Option(help="DuckDB's buffer pool during ingest (e.g. 128MB, 1GB).")
    ] = INGEST_MEMORY_LIMIT,
    engine: EngineOption = "local",
    ray_address: RayAddressOption = None,
    ray_cpus: RayCpusOption = 0,
) -> None:
    """Ingest ROS 2 drive logs (Autoware perception bags) with their Lanelet2 map, as `fmae ingest mcap` does.

    Tracked objects become tracks named by their UUID, the odometry the track AV; every message is
    decoded from the definition the bag stores (ros2msg or ros2idl; the shipped Autoware ones for a
    .db3 bag without). Frame time is header.stamp. Windows, focal tracks, categories, map crop,
    ids, ingest_errors and exit codes are those of `fmae ingest mcap` (source 'ros2').

    Exit codes: 0 all windows ingested or present; 1 some windows or bags failed; 2 nothing to
    read, an unusable map, or the database could not be used; 130 Ctrl-C; 143 SIGTERM.
    """
    from fmae_eval import api

    _run_and_report(db, "frames", "ingest ros2", "windows", lambda found, advance: api.ingest_ros2(
        bags, db, map_path=map_file, map_origin=map_origin, split=split, stride=stride, focal=focal, city=city,
        objects_topic=objects_topic, ego_topic=ego_topic, map_frame=map_frame, replace=replace,
        batch_size=batch_size, memory_limit=memory_limit, engine=engine, ray_address=ray_address, ray_cpus=ray_cpus,
        on_start=found, on_progress=advance))


@app.command("womd")
def womd(
    files: Annotated[
        list[Path],
        typer.Argument(help="Waymo Open Motion Dataset scenario files (TFRecord files of `Scenario` protos, e.g. "
                       "`training.tfrecord-00000-of-01000`), or folders of them.", show_default=False),
    ],
    db: DbOption,
    split: Annotated[
        Optional[str],
        typer.Option(help="Split name for every scenario; default: the file name's training/validation/testing as "
                     "train/val/test, else 'unsplit'."),
    ] = None,
    city: Annotated[str, typer.Option(help="City of every scenario (WOMD does not say).")] = WOMD_CITY,
    replace: Annotated[bool, typer.Option("--replace", help="Re-ingest scenarios already in the database.")] = False,
    batch_size: Annotated[int, typer.Option(help="Scenarios per write transaction.", min=1)] = 256,
    memory_limit: Annotated[
        str, typer.Option(help="DuckDB's buffer pool during ingest (e.g. 128MB, 1GB).")
    ] = INGEST_MEMORY_LIMIT,
) -> None:
    """Ingest Waymo Open Motion Dataset scenarios (read without TensorFlow) beside AV2 scenarios.

    Each record is one scenario (source 'womd', 91 steps at 10 Hz: 11 history, the current step 10,
    and 80 future): its tracks' valid states become object_states (the SDC is track AV), the
    first of tracks_to_predict the focal track and all of them scored, its lane centres lane
    segments (boundaries from the road lines and edges they name). The same tables, checks and
    batches as `fmae ingest av2`; a record that cannot be used (a CRC that fails, a truncated
    file, a proto that does not parse, a scenario fmae cannot use) is one ingest_errors row naming
    the file and the record, and never part of a scenario.

    Exit codes as `fmae ingest av2`: 0 every scenario ingested or already present; 1 some records
    failed; 2 nothing to read or the database could not be used; 130 Ctrl-C; 143 SIGTERM.
    """
    from fmae_eval import api

    options = {"split": split, "city": city, "replace": replace, "batch_size": batch_size,
               "memory_limit": memory_limit}
    _run_and_report(db, "scenarios", "ingest womd", "scenarios", lambda found, advance: api.ingest_source(
        "womd", files, db, options, on_start=found, on_progress=advance))
