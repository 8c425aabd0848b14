"""Databases for the MCAP export tests, and reading a written log back with the mcap reader."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from mcap.reader import make_reader
from typer.testing import CliRunner

from fmae_eval.cli import app
from fmae_eval.database.db import connect
from fmae_eval.predict.store import RunInfo, cv_predictions, store_run

runner = CliRunner()
NUM_MODES = 6


def add_six_mode_run(db: Path, run: str = "six", seed: int = 0) -> None:
    """A run with 6 modes per scenario: the constant-velocity forecast bent sideways, random probabilities."""
    con = connect(db)
    try:
        ids = [r[0] for r in con.execute("select scenario_id from scenarios order by 1").fetchall()]
        cv = cv_predictions(con, ids).to_pylist()
        rng = np.random.default_rng(seed)
        rows = []
        for row in cv:
            p = rng.dirichlet(np.ones(NUM_MODES))
            for mode in range(NUM_MODES):
                bend = (mode - 2.5) * 0.2 * np.linspace(0.0, 1.0, 60) ** 2
                rows.append({"scenario_id": row["scenario_id"], "track_id": row["track_id"], "mode": mode,
                             "probability": float(p[mode]), "x": list(np.array(row["x"]) + bend),
                             "y": list(np.array(row["y"]) - bend)})
        store_run(con, RunInfo(run=run, kind="submission"), pa.Table.from_pylist(rows))
    finally:
        con.close()


def ingest(paths: list[Path], db: Path, split: str | None = None) -> Path:
    args = ["ingest", "av2", *map(str, paths), "--db", str(db)] + (["--split", split] if split else [])
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    result = runner.invoke(app, ["predict", "--db", str(db), "--run", "cv", "--model", "cv"])
    assert result.exit_code == 0, result.output
    add_six_mode_run(db)
    return db


@pytest.fixture(scope="module")
def real_db(real_scenario_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return ingest([real_scenario_dir], tmp_path_factory.mktemp("real") / "fmae.duckdb", split="val")


@pytest.fixture(scope="module")
def synth_db(synth_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The synthetic dataset, its cities made one (a log is in one city; synth draws them at random)."""
    db = ingest([synth_dataset], tmp_path_factory.mktemp("synth") / "fmae.duckdb")
    con = connect(db)
    try:
        con.execute("update scenarios set city = 'pittsburgh'")
    finally:
        con.close()
    return db


@dataclass
class Log:
    """A log read back: per topic the (log time, schema name, encoding, data) of each message, in log-time order."""

    messages: dict[str, list[tuple[int, str, str, bytes]]] = field(default_factory=dict)
    metadata: list[tuple[str, dict[str, str]]] = field(default_factory=list)
    channels: dict[str, dict] = field(default_factory=dict)
    profile: str = ""

    def times(self, topic: str) -> list[int]:
        return [m[0] for m in self.messages.get(topic, [])]


def read_log(path: Path) -> Log:
    log = Log()
    with open(path, "rb") as stream:
        reader = make_reader(stream)
        log.profile = reader.get_header().profile
        summary = reader.get_summary()
        assert summary is not None
        for channel in summary.channels.values():
            schema = summary.schemas[channel.schema_id]
            log.channels[channel.topic] = {"schema": schema.name, "schema_encoding": schema.encoding,
                                           "message_encoding": channel.message_encoding,
                                           "metadata": dict(channel.metadata)}
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            log.messages.setdefault(channel.topic, []).append((message.log_time, schema.name, schema.encoding,
                                                               message.data))
        log.metadata = [(record.name, dict(record.metadata)) for record in reader.iter_metadata()]
    return log
