"""tests/costly.txt: what `make test-fast` leaves out names real tests, and every file keeps one."""

from __future__ import annotations

from pathlib import Path

from tests.costs import COSTLY, costly, defined_tests, read_costly

ROOT = Path(__file__).resolve().parent.parent


def test_every_listed_test_exists():
    listed = read_costly()
    assert listed, f"{COSTLY} lists no test"
    for node in sorted(listed):
        file, _, name = node.partition("::")
        path = ROOT / file
        assert path.is_file(), f"{node}: no file {file}; regenerate {COSTLY.name} (tests/costs.py)"
        function = name.split("::")[-1].split("[")[0]
        assert function in defined_tests(path), f"{node}: no test {function} in {file}"


def test_the_cheapest_test_of_an_all_costly_file_stays_fast():
    costs = {"tests/a.py::test_x": 5.0, "tests/a.py::test_y": 2.0, "tests/a.py::test_z[1]": 3.0,
             "tests/b.py::test_p": 0.1, "tests/b.py::test_q": 9.0, "tests/c.py::test_r": 0.5}
    assert costly(costs, threshold=1.2) == ["tests/a.py::test_x", "tests/a.py::test_z[1]", "tests/b.py::test_q"]
    assert costly(costs, threshold=100.0) == []
