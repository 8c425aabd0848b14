"""Ctrl-C during `fmae features build`: the batch being written lands, the build stops with one
line saying what was kept, and nothing is recorded as a failure."""

from __future__ import annotations

import os
import shutil
import signal
from pathlib import Path

import pytest

from fmae_eval.database.db import connect
from fmae_eval.features.cache import (
    FeatureBuildConfig,
    FeatureBuildStopped,
    build_features,
)
from tests.consistency import assert_consistent
from tests.helpers import StopLostInQuery

pytestmark = pytest.mark.slow  # subprocesses and signals


class _InterruptedOnCommit:
    """A connection on which Ctrl-C lands during the first commit (just as it completes)."""

    def __init__(self, con) -> None:
        self._con, self.commits = con, 0

    def execute(self, sql: str, *args):
        result = self._con.execute(sql, *args)
        if sql == "commit":
            self.commits += 1
            if self.commits == 1:
                os.kill(os.getpid(), signal.SIGINT)
        return result

    def __getattr__(self, name: str):
        return getattr(self._con, name)


def test_ctrl_c_on_a_commit_keeps_that_batch_and_stops(synth_db: Path, tmp_path: Path) -> None:
    db = tmp_path / "f.duckdb"
    shutil.copy(synth_db, db)
    con = connect(db)
    with pytest.raises(FeatureBuildStopped) as stopped:
        build_features(_InterruptedOnCommit(con), None, None, FeatureBuildConfig(batch_size=3))
    assert stopped.value.exit_code == 130
    assert str(stopped.value).startswith("interrupted (Ctrl-C): the features of 3 scenarios")
    assert con.execute("select count(*) from scenario_features").fetchall() == [(3,)]
    assert con.execute("select count(*) from feature_errors").fetchall() == [(0,)]
    # the build's DuckDB settings (few checkpoints) are restored
    assert con.execute("select current_setting('checkpoint_threshold')").fetchall() == [("16.0 MiB",)]
    con.close()
    assert_consistent(db)
    con = connect(db)
    summary = build_features(con, None, None, FeatureBuildConfig(batch_size=3))  # goes on
    assert (summary.built, summary.skipped_current, summary.failed) == (5, 3, 0)
    con.close()
    assert_consistent(db)


def test_a_stop_lost_in_a_query_still_stops_the_build(synth_db: Path, tmp_path: Path) -> None:
    """SIGTERM whose exception is lost inside a query of the second batch's extraction (after the first
    commit): the build stops before writing that batch, keeping the first."""
    db = tmp_path / "f.duckdb"
    shutil.copy(synth_db, db)
    con = connect(db)
    commits = []

    def after_first_commit(sql: str) -> bool:
        if sql == "commit":
            commits.append(sql)
        return bool(commits) and sql != "commit"

    lost = StopLostInQuery(con, when=after_first_commit)
    with pytest.raises(FeatureBuildStopped) as stopped:
        build_features(lost, None, None, FeatureBuildConfig(batch_size=3))
    assert lost.lost
    assert stopped.value.exit_code == 143
    assert str(stopped.value).startswith("stopped by SIGTERM: the features of 3 scenarios")
    assert con.execute("select count(*) from scenario_features").fetchall() == [(3,)]
    con.close()
    assert_consistent(db)
