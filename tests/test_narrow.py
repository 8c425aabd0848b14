"""narrow: values that fit pass through typed; a value that does not is named, never wrapped."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest

from fmae_eval.narrow import OutOfRange, narrow


def test_values_that_fit_keep_their_value() -> None:
    assert narrow(np.array([0, 109, -32768, 32767]), pa.int16(), "timestep").to_pylist() == [0, 109, -32768, 32767]
    assert narrow([1, None, 2**63 - 1], pa.int64(), "lane_id").to_pylist() == [1, None, 2**63 - 1]
    assert narrow(pa.chunked_array([[1], [2]]), pa.int8(), "c").to_pylist() == [1, 2]
    assert narrow([[1, 2], []], pa.list_(pa.int64()), "successors").to_pylist() == [[1, 2], []]
    assert narrow(np.array([1.0, 2.0]), pa.int32(), "n").type == pa.int32()


@pytest.mark.parametrize(
    "values, to, expected",
    [
        (np.array([3, 40_000, 5]), pa.int16(), "timestep: value 40000 (row 1) does not fit smallint (-32768..32767)"),
        (np.array([200]), pa.int8(), "timestep: value 200 (row 0) does not fit tinyint (-128..127)"),
        ([1, 2**63 + 5], pa.int64(), f"timestep: value {2**63 + 5} (row 1) does not fit bigint"),
        ([[1], [7, -(2**63) - 1]], pa.list_(pa.int64()), f"timestep: value {-(2**63) - 1} (row 1) does not fit bigint[]"),
        (np.array([2**40], dtype=np.uint64), pa.int32(), "timestep: value 1099511627776 (row 0) does not fit integer"),
        (np.array([1.5]), pa.int16(), "timestep: value 1.5 (row 0) does not fit smallint"),
        (pa.array([1, 70_000]), pa.int16(), "timestep: value 70000 (row 1)"),
        (np.array([1.0, 1e300]), pa.float32(), "timestep: value 1e+300 does not fit float"),
    ],
)
def test_a_value_that_does_not_fit_is_named(values, to, expected) -> None:
    with pytest.raises(OutOfRange, match=None) as raised:
        narrow(values, to, "timestep")
    assert expected in str(raised.value) and raised.value.column == "timestep"


def test_numpy_would_have_wrapped() -> None:
    """The case narrow exists for: astype keeps going with another number."""
    assert int(np.array([40_000]).astype(np.int16)[0]) == -25536
    with pytest.raises(OutOfRange):
        narrow(np.array([40_000]), pa.int16(), "timestep")
