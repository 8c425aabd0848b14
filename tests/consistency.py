"""`assert_consistent`: what every fault-injection test checks after the fault (fmae check's invariants)."""

from __future__ import annotations

from pathlib import Path

from fmae_eval.check import check_database
from fmae_eval.database.db import Database


def assert_consistent(db: Path) -> None:
    with Database(db).reader() as con:
        violations, _ = check_database(con)
    assert not violations, "\n".join(v.line() for v in violations)
