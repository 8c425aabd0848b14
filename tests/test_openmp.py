"""fmae's processes wait passively in OpenMP unless the user chose a policy (fmae_eval/openmp.py)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from fmae_eval.openmp import passive_waiting


def test_sets_passive_unless_a_policy_is_chosen() -> None:
    env: dict[str, str] = {}
    assert passive_waiting(env) and env == {"OMP_WAIT_POLICY": "PASSIVE"}
    for chosen in ({"OMP_WAIT_POLICY": "ACTIVE"}, {"GOMP_SPINCOUNT": "10000"}):
        env = dict(chosen)
        assert not passive_waiting(env) and env == chosen


@pytest.mark.parametrize(("given", "expected"), [(None, "PASSIVE"), ("ACTIVE", "ACTIVE")])
def test_the_fmae_process_has_it_before_torch_loads(given: str | None, expected: str) -> None:
    """`python -m fmae_eval`'s main sets it before the CLI (and torch) is imported, and a chosen one stays."""
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")}
    if given is not None:
        env["OMP_WAIT_POLICY"] = given
    code = ("import sys, os\n"
            "import fmae_eval.__main__ as entry\n"
            "assert 'torch' not in sys.modules, 'the entry point loads torch before setting the policy'\n"
            "sys.argv = ['fmae', '--help']\n"
            "try:\n    entry.main()\nexcept SystemExit:\n    pass\n"
            "print(os.environ.get('OMP_WAIT_POLICY'))\n")
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().splitlines()[-1] == expected
