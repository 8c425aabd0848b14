"""Forecasts staged on disk while they are computed, then written to the database in one short transaction.

`fmae predict` reads the database through short read-only connections and appends each chunk's
forecasts here as a Parquet part; only the final `store_staged` opens the file for writing. A
staging folder sits beside the database (same filesystem, so every torchrun rank of a node --
or of several nodes sharing the folder -- sees it):

    .<db name>.predict-<pid>-<random>/
        part-<rank>-<n>.parquet   prediction rows (PREDICTION_COLUMNS), whole scenarios per part
        run.json                  the run's RunInfo and the scenarios already rejected: written when
                                  every part is in, so a folder with it is complete
        KEPT                      present when fmae kept the folder on purpose (see below)

It is removed when the run is written, and on any failure -- except when the final write
could not get the database (held by another process past the wait): then it is kept, marked
KEPT, and `fmae import parts FOLDER --db DB` writes it later. A folder left by a process that
was killed (no KEPT, its owner's pid gone) is removed by the next predict on that database.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from fmae_eval.database.db import Database
from fmae_eval.database.scratch import make_folder, remove_orphans
from fmae_eval.errors import FmaeError
from fmae_eval.failures import IngestFailure
from fmae_eval.files import UnreadableFile, check_regular, read_regular
from fmae_eval.predict.store import PART_SCHEMA, PREDICTION_COLUMNS, RunInfo

RUN_FILE = "run.json"
RUN_FILE_LIMIT = 256 * 1024 * 1024  # the rejections of millions of scenarios fit
KEPT_FILE = "KEPT"
PART_GLOB = "part-*.parquet"


def _prefix(db: Database) -> str:
    return f".{db.path.name}.predict-"


def remove_stale_staging(db: Database) -> list[Path]:
    """Removes the staging folders beside `db` whose predict was killed (owner gone, not KEPT)."""
    return remove_orphans(db.path.parent, _prefix(db), keep=lambda folder: (folder / KEPT_FILE).exists())


class Staging:
    """One run's staging folder; see the module docstring."""

    def __init__(self, folder: Path) -> None:
        self.folder = Path(folder)
        self._parts = 0

    @classmethod
    def create(cls, db: Database) -> "Staging":
        """A new staging folder beside `db`, after removing stale ones."""
        remove_stale_staging(db)
        return cls(make_folder(db.path.parent, _prefix(db), "predict stages its forecasts in"))

    def add(self, rows: pa.Table, rank: int = 0) -> None:
        """One chunk's prediction rows (whole scenarios), as the next part of `rank`."""
        if rows.num_rows == 0:
            return
        path = self.folder / f"part-{rank:05d}-{self._parts:06d}.parquet"
        tmp = path.with_name("." + path.name + ".tmp")
        pq.write_table(rows.select(list(PREDICTION_COLUMNS)).cast(PART_SCHEMA), tmp)
        os.replace(tmp, path)  # a part is whole or absent
        self._parts += 1

    def finish(self, info: RunInfo, rejected: Sequence[IngestFailure]) -> None:
        """Marks the folder complete: every part is in; the run and its rejections are recorded."""
        record = {"info": asdict(info), "rejected": [asdict(f) for f in rejected]}
        tmp = self.folder / f".{RUN_FILE}.tmp"
        tmp.write_text(json.dumps(record))
        os.replace(tmp, self.folder / RUN_FILE)

    def parts(self) -> list[Path]:
        """The Parquet parts written so far, sorted."""
        return sorted(self.folder.glob(PART_GLOB))

    def keep(self) -> None:
        """Marks the folder KEPT, so it is not removed as stale (for `fmae import parts`)."""
        (self.folder / KEPT_FILE).write_text("kept by fmae predict: write it with `fmae import parts`\n")

    def remove(self) -> None:
        """Deletes the folder and everything in it."""
        shutil.rmtree(self.folder, ignore_errors=True)


def read_complete(folder: Path) -> tuple[RunInfo, list[IngestFailure], list[Path]]:
    """The run, its rejections and its parts from a complete staging folder; FmaeError otherwise."""
    folder = Path(folder)
    record_path = folder / RUN_FILE
    if not folder.is_dir():
        raise FmaeError(f"{folder}: no such folder; pass a folder that fmae predict staged its forecasts in")
    if not record_path.exists():  # a FIFO or a folder of that name is refused as such below
        raise FmaeError(f"{folder}: no {RUN_FILE}, so its forecasts are incomplete (the predict that wrote them "
                        "did not finish); run the predict again")
    try:
        record = json.loads(read_regular(record_path, RUN_FILE_LIMIT, f"a {RUN_FILE}"))
        info = RunInfo(**record["info"])
        rejected = [IngestFailure(**f) for f in record["rejected"]]
    except UnreadableFile as exc:
        raise FmaeError(f"{exc}") from None
    except (ValueError, TypeError, KeyError) as exc:
        raise FmaeError(f"{record_path}: not a run record fmae wrote ({exc}); run the predict again") from None
    parts = sorted(folder.glob(PART_GLOB))
    for part in parts:
        try:
            check_regular(part)
        except UnreadableFile as exc:
            raise FmaeError(f"{exc}") from None
    return info, rejected, parts
