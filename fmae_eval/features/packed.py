"""Cached features packed into flat files, read sample by sample: memory that does not grow with the data.

`read_cached` holds a whole selection in memory (about 64 KiB per real scenario: 13 GB for AV2's
train split, in every training process). A *pack* is the same bytes written once from the
feature cache into two files, read back with `os.pread`:

    index.npy      one record per scenario (INDEX_DTYPE): where its blobs lie, its counts, origin, theta
    tensors.bin    the cache's tensor blobs (fmae_eval.features.sample's layout), one after another
    meta.bin       per scenario a JSON list: scenario id, city, track ids (agent order)

A reader keeps only the index (memory-mapped, 48 bytes a scenario) and a file descriptor per
process, opened on first use, so ranks and forked or spawned DataLoader workers share nothing but
the kernel's page cache, which is not theirs: a process's memory stays the same from a thousand
scenarios to the full dataset. Sample `i` is the same dict `read_cached(...).sample(i)` gives.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from fmae_eval.db import Database
from fmae_eval.errors import FmaeError
from fmae_eval.features.sample import decode_tensors, make_sample
from fmae_eval.lockwait import waiting_connection

INDEX_FILE = "index.npy"
TENSORS_FILE = "tensors.bin"
META_FILE = "meta.bin"
WRITE_BATCH = 512  # scenarios read from the cache per query while packing
INDEX_DTYPE = np.dtype([
    ("tensor_offset", "<i8"), ("tensor_size", "<i8"), ("meta_offset", "<i8"), ("meta_size", "<i8"),
    ("num_agents", "<i4"), ("num_lanes", "<i4"), ("origin_x", "<f8"), ("origin_y", "<f8"), ("theta", "<f8"),
])


def write_pack(db: Database, scenario_ids: Sequence[str], folder: Path,
               on_progress: Callable[[int], None] | None = None) -> Path:
    """Packs the cached features of `scenario_ids` (in that order) into `folder` (created; must not exist).

    Reads through one read-only connection, WRITE_BATCH scenarios at a time, so memory holds one
    batch. Raises FeatureError, as `read_cached` does, when a scenario lacks current features.
    """
    from fmae_eval.features.dataset import _META, _check, _query

    folder = Path(folder)
    folder.mkdir(parents=True)
    index = np.zeros(len(scenario_ids), dtype=INDEX_DTYPE)
    tensor_at = meta_at = 0
    with waiting_connection(db, read_only=True) as con, open(folder / TENSORS_FILE, "wb") as tensors, \
            open(folder / META_FILE, "wb") as meta:
        for start in range(0, len(scenario_ids), WRITE_BATCH):
            ids = list(scenario_ids[start : start + WRITE_BATCH])
            table = _query(con, ids, f"{_META}, f.tensors")
            rows = table.drop_columns(["tensors", "track_ids"]).to_pylist()
            _check(rows, skip_failed=False, db_hint=str(db))
            blobs = table.column("tensors").cast(pa.large_binary()).to_pylist()
            track_ids = table.column("track_ids").to_pylist()
            for j, (row, blob, tracks) in enumerate(zip(rows, blobs, track_ids)):
                record = json.dumps([row["scenario_id"], row["city"], tracks]).encode()
                index[start + j] = (tensor_at, len(blob), meta_at, len(record), row["num_agents"], row["num_lanes"],
                                    row["origin_x"], row["origin_y"], row["theta"])
                tensors.write(blob)
                meta.write(record)
                tensor_at += len(blob)
                meta_at += len(record)
            if on_progress:
                on_progress(len(ids))
    np.save(folder / INDEX_FILE, index)
    return folder


class PackedFeatures:
    """The samples of a pack by index (`len`, `[i]`, `__getitems__`); see the module docstring."""

    def __init__(self, folder: Path) -> None:
        self.folder = Path(folder)
        try:
            self.index = np.load(self.folder / INDEX_FILE, mmap_mode="r")
        except (OSError, ValueError) as exc:
            raise FmaeError(f"{self.folder}: not a feature pack ({exc}); it is rebuilt by the next training") from None
        self._files: tuple[int, int] | None = None
        self._pid: int | None = None

    def __len__(self) -> int:
        return len(self.index)

    def _fds(self) -> tuple[int, int]:
        if self._files is None or self._pid != os.getpid():  # a forked worker opens its own
            self._files = (os.open(self.folder / TENSORS_FILE, os.O_RDONLY), os.open(self.folder / META_FILE, os.O_RDONLY))
            self._pid = os.getpid()
        return self._files

    def __getitem__(self, i: int) -> dict[str, Any]:
        if not 0 <= i < len(self.index):
            raise IndexError(i)
        tensors_fd, meta_fd = self._fds()
        entry = self.index[i]
        blob = os.pread(tensors_fd, int(entry["tensor_size"]), int(entry["tensor_offset"]))
        scenario_id, city, track_ids = json.loads(os.pread(meta_fd, int(entry["meta_size"]), int(entry["meta_offset"])))
        tensors = decode_tensors(blob, int(entry["num_agents"]), int(entry["num_lanes"]), scenario_id)
        return make_sample(tensors, scenario_id=scenario_id, city=city, track_ids=track_ids,
                           origin_xy=(float(entry["origin_x"]), float(entry["origin_y"])), theta=float(entry["theta"]))

    def __getitems__(self, indices: Sequence[int]) -> list[dict[str, Any]]:
        return [self[i] for i in indices]

    def scenario_id(self, i: int) -> str:
        entry = self.index[i]
        return json.loads(os.pread(self._fds()[1], int(entry["meta_size"]), int(entry["meta_offset"])))[0]

    def close(self) -> None:
        if self._files is not None and self._pid == os.getpid():
            for fd in self._files:
                os.close(fd)
        self._files = None

    def __getstate__(self) -> dict[str, Any]:
        return {"folder": self.folder}  # a spawned worker maps the index and opens the files itself

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(state["folder"])
