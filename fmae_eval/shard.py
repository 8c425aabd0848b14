"""`--shard I/N`: a deterministic split of a job's inputs over N independent jobs (Slurm arrays,
Kubernetes indexed jobs), numbered from 0 like SLURM_ARRAY_TASK_ID and JOB_COMPLETION_INDEX.

A scenario belongs to shard ``sha1(scenario_id) mod N``: it depends on nothing but the id, so
every job given the same inputs agrees, a scenario lands in exactly one shard, and adding input
files moves no scenario to another shard.
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass

from fmae_eval.errors import FmaeError

_SHARD = re.compile(r"^\s*(\d+)\s*/\s*(\d+)\s*$")


@dataclass(frozen=True)
class Shard:
    """Shard `index` of `count`: holds the scenario ids whose sha1 mod `count` is `index`."""
    index: int  # 0 .. count - 1
    count: int

    def __contains__(self, scenario_id: str) -> bool:
        digest = hashlib.sha1(scenario_id.encode("utf-8", "surrogatepass")).digest()
        return int.from_bytes(digest[:8], "big") % self.count == self.index

    def __str__(self) -> str:
        return f"{self.index}/{self.count}"


def parse_shard(text: str) -> Shard:
    """'I/N' with 0 <= I < N; FmaeError otherwise."""
    match = _SHARD.match(text)
    if match is None:
        raise FmaeError(f"--shard {text}: expected I/N, e.g. 0/8 (shards are numbered from 0 to N-1)")
    index, count = int(match.group(1)), int(match.group(2))
    if count < 1 or index >= count:
        raise FmaeError(f"--shard {text}: need 0 <= I < N (shards are numbered from 0 to N-1), e.g. 0/{max(count, 1)}")
    return Shard(index, count)
