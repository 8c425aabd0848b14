"""Printing query results: data is never read as rich markup, and a table shows a bounded number of rows."""

from __future__ import annotations

from pathlib import Path

import pyarrow as pa
import pytest
from typer.testing import CliRunner

from fmae_eval.cli import app
from fmae_eval.database.db import Database
from fmae_eval.output import TABLE_MAX_ROWS

runner = CliRunner()


@pytest.fixture(scope="module")
def db(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("output") / "f.duckdb"
    Database(path).connect(read_only=False).close()
    return path


def test_markup_like_values_print_as_they_are(db: Path) -> None:
    query = "select '[/bold]' as a, '[red]x[/red]' as \"[b]name\", 'ok' as c"
    result = runner.invoke(app, ["sql", query, "--db", str(db)])
    assert result.exit_code == 0, result.output
    assert "[/bold]" in result.stdout and "[red]x[/red]" in result.stdout and "[b]name" in result.stdout


def test_a_table_shows_the_first_rows_and_says_how_many_there_are(db: Path, tmp_path: Path) -> None:
    query = "select range as i from range(100000)"
    result = runner.invoke(app, ["sql", query, "--db", str(db)])
    assert result.exit_code == 0
    assert f"{TABLE_MAX_ROWS - 1} " in result.stdout and f" {TABLE_MAX_ROWS} " not in result.stdout
    assert "showing the first 50 of 100,000 rows" in result.stderr
    csv = runner.invoke(app, ["sql", query, "--db", str(db), "--format", "csv"])
    assert csv.exit_code == 0 and len(csv.stdout.splitlines()) == 100001 and csv.stderr == ""
    out = tmp_path / "t.txt"
    saved = runner.invoke(app, ["sql", query, "--db", str(db), "--out", str(out)])
    assert saved.exit_code == 0 and out.read_text().count("\n") < TABLE_MAX_ROWS + 10
    assert "│ 0 │" not in saved.stdout  # the table went to the file, not to the terminal too


def test_rich_table_keeps_every_value_literal() -> None:
    from rich.console import Console

    from fmae_eval.output import rich_table

    console = Console(record=True, width=120, file=open("/dev/null", "w"))
    console.print(rich_table(pa.table({"[x]": ["[bold]b[/bold]", "[/]"]}), title="[red]t"))
    text = console.export_text()
    assert "[bold]b[/bold]" in text and "[/]" in text and "[red]t" in text and "[x]" in text


def test_written_files_get_the_usual_permissions(tmp_path: Path) -> None:
    import os
    import stat

    from fmae_eval.files import atomic_write

    out = tmp_path / "r.txt"
    atomic_write(out, lambda p: Path(p).write_text("x"))
    plain = tmp_path / "plain.txt"
    plain.write_text("x")
    assert stat.S_IMODE(os.stat(out).st_mode) == stat.S_IMODE(os.stat(plain).st_mode)


def test_a_wide_table_prints_whole_to_a_pipe_and_to_a_file(db: Path, tmp_path: Path) -> None:
    """A pipe gets 80 columns from rich: a wider table is printed at its own width, never squeezed into ellipses."""
    from fmae_eval.commands.common import console

    values = [f"value_{i:02d}_" + "x" * 20 for i in range(12)]
    query = "select " + ", ".join(f"'{v}' as column_{i:02d}" for i, v in enumerate(values))
    width = console.width
    result = runner.invoke(app, ["sql", query, "--db", str(db)])
    assert result.exit_code == 0, result.output
    assert console.width == width  # the commands' console is not widened for what is printed after
    assert all(v in result.stdout for v in values) and "…" not in result.stdout
    assert all(f"column_{i:02d}" in result.stdout for i in range(12))
    out = tmp_path / "wide.txt"
    saved = runner.invoke(app, ["sql", query, "--db", str(db), "--out", str(out)])
    assert saved.exit_code == 0 and all(v in out.read_text() for v in values) and "…" not in out.read_text()
