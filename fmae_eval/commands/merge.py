"""`fmae merge`: part databases (ingested with --shard I/N) into one."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape

from fmae_eval.commands.common import console, err_console, user_errors
from fmae_eval.commands.options import DbOption

EXIT_SOME_REFUSED = 1


def merge(
    parts: Annotated[list[Path], typer.Argument(help="The part databases, e.g. parts/shard-*.duckdb.", dir_okay=False,
                                                show_default=False)],
    db: DbOption,
) -> None:
    """Merge part databases into --db (created if new), one transaction per part.

    For sharded ingest: run `fmae ingest av2 DATA --shard I/N --db part-I.duckdb` as N independent
    jobs (any scheduler: a Slurm array, a Kubernetes indexed job), then merge the parts. Each part
    is attached read-only; its scenarios, their rows, features and errors (ingest_errors,
    feature_errors) are copied in one transaction. A part holding a scenario --db already has is
    refused whole, with one line (exit code 1); a part merged before is skipped, so the same
    command can be run again. Prediction runs and training histories are not copied: predict and
    train on the merged database.
    """
    from fmae_eval import api

    with user_errors():
        results = api.merge(parts, db)
    for result in results:
        line = escape(result.message)
        if result.status == "refused":
            err_console.print(f"[red]refused[/] {line}", highlight=False, soft_wrap=True)
        else:
            console.print(line, highlight=False, soft_wrap=True)
    merged = sum(r.scenarios for r in results)
    refused = sum(r.status == "refused" for r in results)
    console.print(f"{merged} scenarios merged from {sum(r.status == 'merged' for r in results)} part(s) into "
                  f"{escape(str(db))}" + (f"; {refused} part(s) refused" if refused else ""), highlight=False)
    if refused:
        raise typer.Exit(EXIT_SOME_REFUSED)
