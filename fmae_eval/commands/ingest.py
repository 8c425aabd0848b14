"""`fmae ingest av2`: Argoverse 2 scenario files into the raw DuckDB tables."""

from __future__ import annotations

import signal
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.markup import escape

from fmae_eval.commands.common import console, err_console, fail, user_errors
from fmae_eval.commands.options import DbOption
from fmae_eval.ingest.run import IngestConfig, IngestStopped, IngestSummary
from fmae_eval.progress import rate_progress
from fmae_eval.stopping import EXIT_BY_SIGNAL_BASE

app = typer.Typer(help="Read driving data into the raw DuckDB tables.", no_args_is_help=True,
                  rich_markup_mode="markdown")

EXIT_SOME_FAILED = 1
SHOWN_FAILURES = 5


def print_summary(summary: IngestSummary, db: Path, seconds: float) -> None:
    rate = f" in {seconds:.1f} s ({summary.ingested / seconds:.0f} scenarios/s)" if summary.ingested and seconds else ""
    parts = [f"[green]{summary.ingested} ingested[/]{rate}"]
    if summary.skipped_present:
        parts.append(f"{summary.skipped_present} already present (use --replace to re-ingest)")
    if summary.failed:
        stages = ", ".join(f"{n} {stage}" for stage, n in sorted(summary.failures_by_stage().items()))
        parts.append(f"[red]{summary.failed} failed[/] ({stages})")
    console.print(" · ".join(parts))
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
    ] = IngestConfig.memory_limit,
    shard: Annotated[Optional[str], typer.Option(help="I/N: only shard I (0..N-1) of the inputs, split by scenario id; "
                                                 "ingest each shard into its own --db, then `fmae merge`.")] = None,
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
    try:
        summary = _run(paths, db, split, replace, workers, batch_size, memory_limit, shard)
    except IngestStopped as stopped:
        fail(escape(str(stopped)), stopped.exit_code)
    except KeyboardInterrupt:  # before the ingest itself began
        fail("interrupted (Ctrl-C) before any scenario was written", EXIT_BY_SIGNAL_BASE + signal.SIGINT)
    print_summary(summary, db, summary.seconds)
    if summary.failed:
        raise typer.Exit(EXIT_SOME_FAILED)


def _run(paths: list[Path], db: Path, split: Optional[str], replace: bool, workers: int, batch_size: int,
         memory_limit: str, shard: Optional[str] = None) -> IngestSummary:
    from fmae_eval import api

    progress = rate_progress("scenarios", err_console)
    tasks = []

    def found(total: int) -> None:  # the bar appears once the options are checked and the scenarios found
        progress.start()
        tasks.append(progress.add_task("ingest av2", total=total))

    with user_errors():
        try:
            return api.ingest(paths, db, split=split, replace=replace, workers=workers, batch_size=batch_size,
                              memory_limit=memory_limit, on_start=found, shard=shard,
                              on_progress=lambda n: progress.advance(tasks[0], n))
        finally:
            if tasks:
                progress.stop()
