"""OpenMP's waiting policy for fmae's processes: a thread that waits sleeps instead of spinning.

torch's CPU operations run their parallel regions on GNU OpenMP (libgomp) threads. By default a thread
that finishes its share of a region spins for a while before it sleeps, waiting for the others. On a
machine where other processes also run (a shared workstation, CI, two fmae commands at once), a spinning
thread holds a core that the thread it waits for needs, so every region waits for the scheduler:
measured on a 2-core machine at a load average of 4-6, the forecasting training step at 2 threads took
6.6-9.5 s with the default and 3.2-3.4 s with ``OMP_WAIT_POLICY=PASSIVE`` (half the CPU time), inference
11-12 against 35-57 scenarios/s (docs/performance.md, "OpenMP's waiting policy").

`passive_waiting()` sets ``OMP_WAIT_POLICY=PASSIVE`` in the environment of an fmae process before torch is
loaded (libgomp reads it once, as it loads), so the process and the children it starts (ingest's readers,
a local Ray's workers) wait passively. A policy the user chose (``OMP_WAIT_POLICY`` or ``GOMP_SPINCOUNT``
already set) is kept.
"""

from __future__ import annotations

import os
import sys
from collections.abc import MutableMapping

WAIT_VARIABLES = ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")  # a user's own choice of policy, kept as it is


def passive_waiting(env: MutableMapping[str, str] | None = None) -> bool:
    """Sets ``OMP_WAIT_POLICY=PASSIVE`` in `env` (default: this process's environment) unless a waiting
    policy is set there already or torch is already loaded (too late: its OpenMP has read the policy);
    True if it set it."""
    target = os.environ if env is None else env
    if any(name in target for name in WAIT_VARIABLES) or (env is None and "torch" in sys.modules):
        return False
    target["OMP_WAIT_POLICY"] = "PASSIVE"
    return True
