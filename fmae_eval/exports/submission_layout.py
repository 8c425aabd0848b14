"""What a submission layout is: how a task's challenge submission files are read and written.

fmae_eval/exports/submission.py LAYOUTS holds one per `Task.submission_layout`: the two Argoverse 2
layouts it defines itself, and any other from the module `fmae_eval/exports/NAME_submission.py` of
its name, whose `LAYOUT` is the layout (WOMD's: fmae_eval/exports/womd_submission.py). A task of a new
submission format adds that module and names it in its `Task`; nothing else is edited.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import duckdb
import pyarrow as pa


@dataclass(frozen=True)
class SubmissionProblem:
    """A scenario left out of an imported submission and why (scenario_id None: rows without one)."""
    scenario_id: str | None  # None: rows without a scenario id (the reason names them)
    reason: str


def no_rules(row: dict) -> str | None:
    """A layout without check rows (one of its own file format)."""
    return None


def no_modes(row: dict) -> Sequence[int]:
    """A layout without check rows numbers no modes from them."""
    return ()


@dataclass(frozen=True)
class SubmissionLayout:
    """How a task's submission files are laid out (`Task.submission_layout` names one of LAYOUTS).

    read / write: the import's reader of a file (its prediction rows and a problem per scenario left
    out; nothing written) and the export's writer of a run (atomically; the scenarios written). The
    fields after them are those of av2's ChallengeSubmission parquet, the two AV2 layouts' format."""

    read: Callable[[duckdb.DuckDBPyConnection, Path, str], tuple[pa.Table, list[SubmissionProblem]]]
    write: Callable[[duckdb.DuckDBPyConnection, str, Path, str], int]
    check_sql: str = ""  # one row per submitted scenario with every check of the import (reads staged_submission)
    problem: Callable[[dict], str | None] = no_rules  # the layout's own rules over a check row (tracks, worlds)
    modes: Callable[[dict], Sequence[int]] = no_modes  # a valid scenario's kept rows -> the mode of each
    order: str = ""  # the export's row order (of the task's predictions table)
