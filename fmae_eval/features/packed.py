"""Cached features packed into flat files, read sample by sample: memory that does not grow with the data.

`read_cached` holds a whole selection in memory (about 64 KiB per real scenario: 13 GB for AV2's
train split, in every training process). A *pack* is the same bytes written once from the
feature cache into two files, read back with `os.pread`:

    index.npy      one record per scenario (INDEX_DTYPE): where its blobs lie, its counts, origin, theta
    tensors.bin    the cache's tensor blobs (fmae_eval.features.sample's layout), one after another
    meta.bin       per scenario a JSON list: scenario id, city, track ids (agent order)

`write_pack_in_child` writes a pack from a child process, in one streaming scan of the cache
(DuckDB keeps the pages a scan read until its process ends: that process is not a training's).
A reader keeps only the index (memory-mapped, 48 bytes a scenario) and a file descriptor per
process, opened on first use, so ranks and forked or spawned DataLoader workers share nothing but
the kernel's page cache, which is not theirs: a process's memory stays the same from a thousand
scenarios to the full dataset. Sample `i` is the same dict `read_cached(...).sample(i)` gives.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from fmae_eval.database.db import Database
from fmae_eval.database.lockwait import waiting_connection
from fmae_eval.database.transaction import registered
from fmae_eval.errors import FmaeError
from fmae_eval.features.sample import decode_tensors, make_sample
from fmae_eval.processes import child_environment, die_with_parent_if_asked

INDEX_FILE = "index.npy"
TENSORS_FILE = "tensors.bin"
META_FILE = "meta.bin"
CHECK_BATCH = 8192  # scenarios whose cache state is checked per query before packing
STREAM_ROWS = 256  # rows per record batch of the packing scan (about 16 MiB of real scenarios)
_IDS = "_fmae_pack_ids"
INDEX_DTYPE = np.dtype([
    ("tensor_offset", "<i8"), ("tensor_size", "<i8"), ("meta_offset", "<i8"), ("meta_size", "<i8"),
    ("num_agents", "<i4"), ("num_lanes", "<i4"), ("origin_x", "<f8"), ("origin_y", "<f8"), ("theta", "<f8"),
])


def write_pack(db: Database, scenario_ids: Sequence[str], folder: Path,
               on_progress: Callable[[int], None] | None = None) -> Path:
    """Packs the cached features of `scenario_ids` (in that order) into `folder` (created; must not exist).

    Raises FeatureError, as `read_cached` does, when a scenario lacks current features (checked
    first, CHECK_BATCH scenarios at a time, without reading any tensors). The tensors are then
    read in one streaming scan of the cache (record batches of STREAM_ROWS, written in the order
    the scan meets them; the index puts them back in selection order), through one read-only
    connection: memory holds one record batch, and the cache is read once whatever its size.
    """
    from fmae_eval.features.dataset import (  # lazy: dataset imports torch, which the pack-writing child process never needs
        _check,
        _query,
    )

    folder = Path(folder)
    folder.mkdir(parents=True)
    position = {scenario_id: i for i, scenario_id in enumerate(scenario_ids)}
    if len(position) != len(scenario_ids):
        raise FmaeError("a feature pack needs distinct scenario ids; the selection repeats one")
    index = np.zeros(len(scenario_ids), dtype=INDEX_DTYPE)
    tensor_at = meta_at = 0
    with waiting_connection(db, read_only=True) as con, open(folder / TENSORS_FILE, "wb") as tensors, \
            open(folder / META_FILE, "wb") as meta:
        for start in range(0, len(scenario_ids), CHECK_BATCH):
            rows = _query(con, scenario_ids[start : start + CHECK_BATCH], "f.num_agents").to_pylist()
            _check(rows, skip_failed=False, db_hint=str(db))
        wanted = pa.table({"scenario_id": pa.array(list(scenario_ids), pa.string())})
        with registered(con, **{_IDS: wanted}):
            stream = con.sql(
                f"""select scenario_id, city, num_agents, num_lanes, origin_x, origin_y, theta, track_ids, tensors
                    from scenario_features where scenario_id in (select scenario_id from {_IDS})"""
            ).to_arrow_reader(STREAM_ROWS)
            for batch in stream:
                columns = batch.to_pydict()
                for j, scenario_id in enumerate(columns["scenario_id"]):
                    blob = columns["tensors"][j]
                    record = json.dumps([scenario_id, columns["city"][j], columns["track_ids"][j]]).encode()
                    index[position[scenario_id]] = (
                        tensor_at, len(blob), meta_at, len(record), columns["num_agents"][j], columns["num_lanes"][j],
                        columns["origin_x"][j], columns["origin_y"][j], columns["theta"][j])
                    tensors.write(blob)
                    meta.write(record)
                    tensor_at += len(blob)
                    meta_at += len(record)
                if on_progress:
                    on_progress(batch.num_rows)
    np.save(folder / INDEX_FILE, index)
    return folder


def write_pack_in_child(db: Database, scenario_ids: Sequence[str], folder: Path,
                        on_progress: Callable[[int], None] | None = None) -> Path:
    """`write_pack` in a child process (``python -m fmae_eval.features.packed``): DuckDB keeps the
    pages its scan read (about the size of the features) until its process ends, and this way
    that process is not a training's. The ids go through a file beside `folder`, progress and the
    error (one line) through the child's stdout and stderr."""
    folder = Path(folder)
    ids_file = folder.with_name(folder.name + ".ids")
    ids_file.write_text("\n".join(scenario_ids))
    env = child_environment(dict(os.environ, PYTHONPATH=os.pathsep.join([str(Path(__file__).resolve().parents[2]),
                                                                         os.environ.get("PYTHONPATH", "")])))
    child = subprocess.Popen([sys.executable, "-m", "fmae_eval.features.packed", str(db.path), str(folder),
                              str(ids_file)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        assert child.stdout is not None
        for line in child.stdout:
            if on_progress and line.strip().isdigit():
                on_progress(int(line))
        error = child.stderr.read() if child.stderr else ""
        child.wait()
    except BaseException:
        child.kill()
        child.wait()
        raise
    finally:
        ids_file.unlink(missing_ok=True)
    if child.returncode != 0:
        lines = [line for line in error.splitlines() if line.strip()]
        raise FmaeError(lines[-1] if child.returncode == 2 and lines else
                        f"{folder}: writing the feature pack failed (exit code {child.returncode}: "
                        f"{lines[-1] if lines else 'no message'}); run the command again")
    return folder


def _main(argv: list[str]) -> int:
    """``python -m fmae_eval.features.packed DB FOLDER IDS_FILE``: what write_pack_in_child runs
    (it dies with the training process that started it)."""
    die_with_parent_if_asked()
    db, folder, ids_file = argv
    ids = Path(ids_file).read_text().split("\n") if Path(ids_file).stat().st_size else []
    try:
        write_pack(Database(db), ids, Path(folder), lambda n: print(n, flush=True))
    except FmaeError as exc:
        print(str(exc).replace("\n", " "), file=sys.stderr)
        return 2
    return 0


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
        """The scenario id of sample `i`, read from the metadata file only."""
        entry = self.index[i]
        return json.loads(os.pread(self._fds()[1], int(entry["meta_size"]), int(entry["meta_offset"])))[0]

    def close(self) -> None:
        """Closes this process's file descriptors, if it opened them."""
        if self._files is not None and self._pid == os.getpid():
            for fd in self._files:
                os.close(fd)
        self._files = None

    def __getstate__(self) -> dict[str, Any]:
        return {"folder": self.folder}  # a spawned worker maps the index and opens the files itself

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(state["folder"])


if __name__ == "__main__":
    import sys

    raise SystemExit(_main(sys.argv[1:]))
