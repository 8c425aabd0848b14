"""The tests that cost the most CPU, which `make test-fast` leaves out (`tests/costly.txt`).

`make test-fast` has a goal: under three minutes on a quiet 2-core machine. Wall-clock durations
follow the machine's load, so the tests are ranked by their CPU time instead (setup, call and
teardown, the `fmae` subprocesses they wait for included), which `tests/conftest.py` appends to a
file when FMAE_TEST_CPU_LOG names one. From such a log this module writes the list: every test
at or over the threshold, except that the cheapest test of a file stays in the fast set when all
of the file's tests are over it, so that every test file keeps a test in the fast loop.
The conftest marks the listed tests `slow` at collection; `make test` runs them all the same.

    FMAE_TEST_CPU_LOG=/tmp/cpu.log python -m pytest -m "not slow" -n 2
    python -m tests.costs /tmp/cpu.log          # rewrites tests/costly.txt
    python -m tests.costs /tmp/cpu.log --add    # adds to it (a log of the fast set as it now is)

A module-scoped fixture's cost falls on the first test that uses it, so leaving a test out moves
that cost to the next one; a second log of the remaining fast set, added with `--add`, sees that.
"""

from __future__ import annotations

import argparse
import ast
from collections import defaultdict
from pathlib import Path

COSTLY = Path(__file__).with_name("costly.txt")
THRESHOLD_S = 1.0
HEADER = (
    "# Tests of {threshold} s of CPU or more (tests/costs.py, from a FMAE_TEST_CPU_LOG run), marked slow\n"
    "# at collection: `make test-fast` leaves them out, `make test` runs them. One node id a line.\n"
)


def read_log(path: Path) -> dict[str, float]:
    """Node id -> CPU seconds (the largest when a test was logged more than once)."""
    costs: dict[str, float] = {}
    for line in path.read_text(encoding="utf-8").splitlines():
        seconds, _, node = line.partition("\t")
        if node:
            costs[node] = max(costs.get(node, 0.0), float(seconds))
    return costs


def costly(costs: dict[str, float], threshold: float = THRESHOLD_S) -> list[str]:
    """The node ids to leave out of the fast set, sorted: those at or over `threshold`, less the
    cheapest test of each file whose tests are all over it."""
    by_file: dict[str, list[tuple[float, str]]] = defaultdict(list)
    for node, seconds in costs.items():
        by_file[node.split("::", 1)[0]].append((seconds, node))
    out: list[str] = []
    for tests in by_file.values():
        over = sorted(t for t in tests if t[0] >= threshold)
        if len(over) == len(tests):
            over = over[1:]
        out.extend(node for _, node in over)
    return sorted(out)


def read_costly(path: Path = COSTLY) -> set[str]:
    """The node ids listed in `path` (comments and blank lines skipped)."""
    if not path.exists():
        return set()
    lines = (line.strip() for line in path.read_text(encoding="utf-8").splitlines())
    return {line for line in lines if line and not line.startswith("#")}


def defined_tests(test_file: Path) -> set[str]:
    """The names of the test functions defined in `test_file` (module level and in classes)."""
    tree = ast.parse(test_file.read_text(encoding="utf-8"))
    return {node.name for node in ast.walk(tree)
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef) and node.name.startswith("test")}


def main(argv: list[str] | None = None) -> None:
    """Writes tests/costly.txt from a CPU log."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("log", type=Path, help="a FMAE_TEST_CPU_LOG file")
    parser.add_argument("--threshold", type=float, default=THRESHOLD_S, help="CPU seconds (default %(default)s)")
    parser.add_argument("--add", action="store_true", help="keep the tests listed now and add the new ones")
    args = parser.parse_args(argv)
    nodes = costly(read_log(args.log), args.threshold)
    if args.add:
        nodes = sorted(read_costly() | set(nodes))
    COSTLY.write_text(HEADER.format(threshold=args.threshold) + "".join(f"{n}\n" for n in nodes), encoding="utf-8")
    print(f"{len(nodes)} tests listed in {COSTLY}")


if __name__ == "__main__":
    main()
