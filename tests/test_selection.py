"""Scenario selection: split and cities bound as parameters, --where validated and only narrowing."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from fmae_eval.cli import app
from fmae_eval.database.db import Database
from fmae_eval.database.selection import (
    ScenarioSelection,
    parse_cities,
    select_scenario_ids,
)
from fmae_eval.errors import FmaeError


@pytest.fixture(scope="module")
def db(synth_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("sel") / "f.duckdb"
    assert CliRunner().invoke(app, ["ingest", "av2", str(synth_dataset), "--db", str(path)]).exit_code == 0
    return path


def test_split_cities_and_where(db: Path) -> None:
    assert len(select_scenario_ids(Database(db), ScenarioSelection())) == 8
    assert len(select_scenario_ids(Database(db), ScenarioSelection(split="val"))) == 2
    val = select_scenario_ids(Database(db), ScenarioSelection(split="val"))
    assert select_scenario_ids(Database(db), ScenarioSelection(split="val", where="num_tracks >= 0")) == val
    cities = parse_cities(" miami, austin ,")
    assert cities == ("miami", "austin")


def test_where_cannot_escape_the_other_filters(db: Path) -> None:
    val = select_scenario_ids(Database(db), ScenarioSelection(split="val"))
    assert select_scenario_ids(Database(db), ScenarioSelection(split="val", where="1=0) or (1=1")) == val


@pytest.mark.parametrize("where, message", [
    ("exists (select 1 from object_states)", "subqueries are not allowed"),
    ("num_tracks > 1; drop table scenarios", "not a valid SQL expression"),
    ("1=1) union select scenario_id from object_states where (1=1", "boolean expression over the scenarios"),
    ("speed > 3", "unknown column speed"),
])
def test_bad_where_is_refused(db: Path, where: str, message: str) -> None:
    with pytest.raises(FmaeError, match=message):
        select_scenario_ids(Database(db), ScenarioSelection(where=where))


def test_empty_selection_names_the_filters(db: Path) -> None:
    with pytest.raises(FmaeError, match="no scenarios match split nowhere"):
        select_scenario_ids(Database(db), ScenarioSelection(split="nowhere"))
