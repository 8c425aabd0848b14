"""Narrowing values to a column's type: a value that does not fit is refused, never wrapped.

`numpy.astype(np.int16)` turns 40000 into -25536 without a word, and DuckDB stores what it is
given. Every writer that builds Arrow columns for a typed table (ingest, predictions, imported
submissions) goes through `narrow`, which checks the range in Arrow's C++ cast (the cost of a
min/max pass) and, only when something does not fit, names the column, the first bad value and
its row.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pyarrow as pa

# DuckDB's names for the Arrow types, as the schemas/ files spell them
_SQL_NAMES = {
    pa.int8(): "tinyint", pa.int16(): "smallint", pa.int32(): "integer", pa.int64(): "bigint",
    pa.uint8(): "utinyint", pa.uint16(): "usmallint", pa.uint32(): "uinteger", pa.uint64(): "ubigint",
    pa.float32(): "float", pa.float64(): "double",
}


class OutOfRange(ValueError):
    """A value does not fit its column's type; `column` names the column."""

    def __init__(self, column: str, message: str) -> None:
        super().__init__(message)
        self.column = column


def sql_type_name(arrow_type: pa.DataType) -> str:
    """The DuckDB type name of `arrow_type` (lists as `<type>[]`)."""
    if pa.types.is_list(arrow_type) or pa.types.is_fixed_size_list(arrow_type):
        return f"{sql_type_name(arrow_type.value_type)}[]"
    return _SQL_NAMES.get(arrow_type, str(arrow_type))


def narrow(
    values: np.ndarray | pa.Array | pa.ChunkedArray | Sequence, to: pa.DataType, column: str
) -> pa.Array | pa.ChunkedArray:
    """`values` as Arrow values of type `to` (a list type narrows its elements).

    Accepts a numpy array, an Arrow array or chunked array (returned chunked), or a sequence of
    Python numbers, lists of them or None. Integers must lie in the range of `to`; floats bound
    for an integer type must be whole; finite floats must stay finite in a float32.

    Raises:
        OutOfRange: naming `column`, the first value that does not fit and its row.
    """
    try:
        if isinstance(values, (pa.Array, pa.ChunkedArray)):
            narrowed = values.cast(to, safe=True)
        else:
            narrowed = pa.array(values, type=to, safe=True)
    except (pa.ArrowInvalid, OverflowError) as exc:
        raise OutOfRange(column, _describe(values, to, column, exc)) from None
    element = to.value_type if pa.types.is_list(to) or pa.types.is_fixed_size_list(to) else to
    if pa.types.is_float32(element):  # Arrow's cast turns a double too large for a float into inf
        _check_float32(values, narrowed, to, column)
    return narrowed


def _check_float32(values, narrowed, to: pa.DataType, column: str) -> None:
    def flat_numpy(array) -> np.ndarray:
        if isinstance(array, pa.ChunkedArray):
            array = array.combine_chunks()
        if not isinstance(array, pa.Array):
            array = pa.array(array, type=pa.float64() if not pa.types.is_list(to) else pa.list_(pa.float64()))
        while pa.types.is_list(array.type) or pa.types.is_fixed_size_list(array.type):
            array = array.flatten()
        return array.to_numpy(zero_copy_only=False).astype(np.float64)

    after = flat_numpy(narrowed)
    if np.isfinite(after).all():
        return
    before = flat_numpy(values)
    overflow = np.isfinite(before) & ~np.isfinite(after)
    if overflow.any():
        raise OutOfRange(column, f"{column}: value {float(before[np.flatnonzero(overflow)[0]])!r} does not fit "
                                 f"{sql_type_name(to)} (its largest value is {np.finfo(np.float32).max:.4g})")


def _describe(values, to: pa.DataType, column: str, exc: BaseException) -> str:
    """A one-line reason naming the first value that does not fit (this path is rare: Python is fine)."""
    if isinstance(values, (pa.Array, pa.ChunkedArray)):
        rows = values.to_pylist()
    elif isinstance(values, np.ndarray):
        rows = values.tolist()
    else:
        rows = list(values)
    element = to.value_type if pa.types.is_list(to) or pa.types.is_fixed_size_list(to) else to
    if pa.types.is_integer(element):
        info = np.iinfo(element.to_pandas_dtype())
        lo, hi = int(info.min), int(info.max)

        def misfit(v) -> bool:
            if v is None:
                return False
            if isinstance(v, float):
                return not (v.is_integer() and lo <= v <= hi)
            return not (lo <= int(v) <= hi)

        for row, value in enumerate(rows):
            items = value if isinstance(value, (list, tuple)) else [value]
            bad = next((v for v in items if misfit(v)), None)
            if bad is not None:
                return f"{column}: value {bad!r} (row {row}) does not fit {sql_type_name(to)} ({lo}..{hi})"
    first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    return f"{column}: a value does not fit {sql_type_name(to)} ({first})"
