"""Printing or saving a query result as a rich table, CSV, JSON or Parquet."""

from __future__ import annotations

import decimal
import enum
import io
import json
import math
from pathlib import Path

import pyarrow as pa
import pyarrow.csv as pa_csv
import pyarrow.parquet as pq
from rich.console import Console, RenderableType
from rich.measure import Measurement
from rich.table import Table
from rich.text import Text

from fmae_eval.errors import FmaeError
from fmae_eval.files import atomic_write

TABLE_MAX_ROWS = 50  # rows a table shows; the other formats carry every row


class OutputFormat(str, enum.Enum):
    """How a command writes its result: a table on the terminal, or CSV, JSON or Parquet."""
    table = "table"
    csv = "csv"
    json = "json"
    parquet = "parquet"


def _cell(value: object, digits: int | None = 4) -> str:
    """A value as table text; floats with `digits` decimals, or as DuckDB gives them (shortest exact) for None."""
    if value is None:
        return "∅"
    if isinstance(value, float):
        if digits is not None and math.isfinite(value) and abs(value) < 1e6:
            return f"{value:.{digits}f}"
        return repr(value)
    text = str(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _jsonable(value: object) -> object:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (int, float, str, bool)) or value is None:
        return value
    if isinstance(value, decimal.Decimal) and value.is_finite():
        # DuckDB's sum() of integers is a HUGEINT, a decimal in Arrow: a whole number stays an integer
        return int(value) if value == value.to_integral_value() else float(value)
    return str(value)


def _flatten_nested(result: pa.Table) -> pa.Table:
    """CSV has no lists or structs: nested columns become JSON text."""
    for i, field in enumerate(result.schema):
        if pa.types.is_nested(field.type):
            text = [None if v is None else json.dumps(_jsonable(v)) for v in result.column(i).to_pylist()]
            result = result.set_column(i, field.name, pa.array(text, pa.string()))
    return result


def _numeric(kind: pa.DataType) -> bool:
    return pa.types.is_integer(kind) or pa.types.is_floating(kind) or pa.types.is_decimal(kind)


def rich_table(result: pa.Table, title: str | None = None, digits: int | None = 4) -> Table:
    """A rich table of `result`, numbers aligned right; every name and value is plain text, never markup.

    Floats are shown with `digits` decimals, or as DuckDB gives them when `digits` is None.
    """
    table = Table(title=None if title is None else Text(title), header_style="bold")
    for field in result.schema:
        table.add_column(Text(field.name), justify="right" if _numeric(field.type) else "left")
    for row in result.to_pylist():
        table.add_row(*(Text(_cell(v, digits)) for v in row.values()))
    return table


def _shown_rows(result: pa.Table, notes: Console) -> pa.Table:
    """At most TABLE_MAX_ROWS rows for a table (rich lays out every cell: 100,000 rows take minutes)."""
    if result.num_rows <= TABLE_MAX_ROWS:
        return result
    notes.print(f"note: showing the first {TABLE_MAX_ROWS} of {result.num_rows:,} rows; --format csv, json or "
                "parquet gives them all", highlight=False, markup=False)
    return result.slice(0, TABLE_MAX_ROWS)


def print_wide(console: Console, renderable: RenderableType) -> None:
    """Prints a table whole: one wider than the console (80 columns when stdout is a pipe or a file) is
    printed at the width it needs instead of squeezing its cells into ellipses or folded words."""
    needed = Measurement.get(console, console.options.update_width(10_000), renderable).maximum
    if needed <= console.width:
        console.print(renderable)
    elif console.record:  # a console of its own (emit's --out): widened, so that its record holds the table
        console.width = needed
        console.print(renderable)
    else:  # a shared console (the commands' stdout) keeps its width for what is printed after
        Console(file=console.file, width=needed, highlight=False, color_system=console.color_system,
                soft_wrap=console.soft_wrap).print(renderable)


def emit(result: pa.Table, fmt: OutputFormat, out: Path | None, console: Console, title: str | None = None,
         notes: Console | None = None, digits: int | None = 4) -> None:
    """Shows `result` on the console or writes it to `out` (written atomically); notes go to `notes` (stderr).

    `digits`: the decimals of floats in a table (None: as DuckDB gives them).
    """
    if fmt is OutputFormat.parquet and out is None:
        raise FmaeError("--format parquet writes a binary file; give --out FILE.parquet")
    if fmt is OutputFormat.table:
        shown = _shown_rows(result, notes or Console(stderr=True))
        if out is None:
            print_wide(console, rich_table(shown, title, digits))
            return
        table = rich_table(shown, title, digits)
        with_console = Console(record=True, width=200, file=io.StringIO())
        print_wide(with_console, table)
        atomic_write(out, lambda p: Path(p).write_text(with_console.export_text()))
    elif fmt is OutputFormat.json:
        text = json.dumps([_jsonable(r) for r in result.to_pylist()], indent=2)
        if out is None:
            console.print_json(text) if console.is_terminal else print(text)
        else:
            atomic_write(out, lambda p: Path(p).write_text(text + "\n"))
    elif fmt is OutputFormat.csv:
        result = _flatten_nested(result)
        if out is None:
            sink = pa.BufferOutputStream()
            pa_csv.write_csv(result, sink)
            print(sink.getvalue().to_pybytes().decode(), end="")
        else:
            atomic_write(out, lambda p: pa_csv.write_csv(result, p))
    else:
        atomic_write(out, lambda p: pq.write_table(result, p))
