"""The files fmae reads and writes, and the rules every layer follows for them:

- **inputs are read only when they are regular files** (after following links): a FIFO, a
  device such as ``/dev/zero``, a socket or a folder is refused before it is opened for reading
  (`check_regular`, `open_regular`, `read_regular`), and formats with a natural size get a cap
  (`MAP_SIZE_LIMIT_BYTES`, `METADATA_SIZE_LIMIT_BYTES`); a refusal is an `UnreadableFile`, an
  OSError, so every reader's "cannot read FILE" path reports it;
- **outputs are written whole or not at all** (`atomic_write`), and a path holding a DuckDB
  database is recognised by its header (`is_duckdb_file`) so that commands can refuse to
  overwrite one;
- **work files and folders are named after the process that owns them**
  (``<prefix><pid>@<host>...``, `owned_prefix`): whatever a killed writer left is removed by the
  next writer of the same output (`remove_orphans`) once its owner is gone from this host.
"""

from __future__ import annotations

import os
import re
import shutil
import socket
import stat
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

MiB = 2**20
MAP_SIZE_LIMIT_BYTES = 256 * MiB  # an AV2 map JSON or a Lanelet2 OSM map (the largest AV2 map is a few MB)
METADATA_SIZE_LIMIT_BYTES = 1 * MiB  # a rosbag2 metadata.yaml (a few KB, even for bags of many files)

DUCKDB_MAGIC = b"DUCK"  # bytes 8..11 of every DuckDB database file
DUCKDB_MAGIC_OFFSET = 8


def display_path(path: Path | str) -> str:
    """A path as valid text: bytes of a name that are not UTF-8 shown as \\xNN escapes."""
    return os.fsencode(path).decode("utf-8", "backslashreplace")


# -- inputs: regular files only, of a bounded size where the format has one ----------------------


class UnreadableFile(OSError):
    """An input fmae does not read: not a regular file (a FIFO, a device, a socket, a folder), or
    larger than its format's limit. The message names the path and what it is."""


def _kind(mode: int) -> str:
    if stat.S_ISDIR(mode):
        return "a folder"
    if stat.S_ISFIFO(mode):
        return "a FIFO (named pipe)"
    if stat.S_ISCHR(mode):
        return "a character device"
    if stat.S_ISBLK(mode):
        return "a block device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a plain file"


def _size_text(size: int) -> str:
    return f"{size / MiB:g} MiB" if size >= MiB else f"{size} bytes"


def _refuse_kind(path: Path | str, mode: int) -> UnreadableFile:
    return UnreadableFile(f"{display_path(path)} is {_kind(mode)}, not a regular file; fmae reads only regular "
                          "files: replace it with the file itself")


def _refuse_size(path: Path | str, limit: int, what: str) -> UnreadableFile:
    return UnreadableFile(f"{display_path(path)} is larger than {_size_text(limit)}, the limit for {what}; "
                          "it cannot be one")


def check_regular(path: Path | str, limit: int | None = None, what: str = "this file") -> os.stat_result:
    """`path`'s status (links followed); UnreadableFile unless it is a regular file of at most
    `limit` bytes (`what` names the kind of file in that message). Opens nothing."""
    status = os.stat(path)
    if not stat.S_ISREG(status.st_mode):
        raise _refuse_kind(path, status.st_mode)
    if limit is not None and status.st_size > limit:
        raise _refuse_size(path, limit, what)
    return status


def open_regular(path: Path | str, limit: int | None = None, what: str = "this file") -> BinaryIO:
    """`path` opened for reading bytes once `check_regular` passes. The open itself never blocks (a
    path swapped for a FIFO after the check is caught by the opened file's own status)."""
    check_regular(path, limit, what)
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    try:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            raise _refuse_kind(path, mode)
        os.set_blocking(fd, True)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def read_regular(path: Path | str, limit: int, what: str = "this file") -> bytes:
    """The bytes of the regular file `path`, at most `limit` of them (UnreadableFile beyond: a file
    that grows while read, or one whose size the system does not report, is cut off there)."""
    with open_regular(path, limit, what) as stream:
        # read what the file's size says (never a buffer of `limit` bytes), then on to the limit
        want, chunks, total = min(os.fstat(stream.fileno()).st_size, limit) + 1, [], 0
        while total <= limit:
            chunk = stream.read(min(want, limit + 1 - total))
            if not chunk:
                break
            chunks.append(chunk)
            total += len(chunk)
            want = MiB
    if total > limit:
        raise _refuse_size(path, limit, what)
    return b"".join(chunks)


def is_duckdb_file(path: Path | str) -> bool:
    """Whether `path` is a regular file whose header carries DuckDB's magic bytes (a database)."""
    try:
        with open_regular(path) as stream:
            head = stream.read(DUCKDB_MAGIC_OFFSET + len(DUCKDB_MAGIC))
    except OSError:
        return False
    return head[DUCKDB_MAGIC_OFFSET:] == DUCKDB_MAGIC


# -- work files named after their owner ---------------------------------------------------------


def process_alive(pid: int) -> bool:
    """Whether a process with this PID runs on this host (one of another user counts; a zombie,
    which has exited and only waits for its parent to read its status, does not)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
        return text[text.rindex(")") + 2 :].split(" ", 1)[0] != "Z"
    except (OSError, ValueError):
        return True


def _this_host() -> str:
    return re.sub(r"[^A-Za-z0-9.-]", "_", socket.gethostname()) or "_"


def owned_prefix(prefix: str) -> str:
    """`prefix` followed by this process's owner tag, ``<pid>@<host>+``: the start of the name of a
    work file or folder that `remove_orphans` removes once this process is gone."""
    return f"{prefix}{os.getpid()}@{_this_host()}+"


def _owner(name: str, prefix: str, suffix: str) -> tuple[int, str | None] | None:
    """(pid, host or None) of a name `owned_prefix(prefix)` began (or, without a host, the
    ``<prefix><pid>`` and ``<prefix><pid>-...`` names of earlier fmae versions); None otherwise."""
    match = re.fullmatch(rf"{re.escape(prefix)}(\d+)(?:@([A-Za-z0-9._-]+))?(?:[-+].*)?{re.escape(suffix)}",
                         name, flags=re.DOTALL)
    return None if match is None else (int(match.group(1)), match.group(2))


def remove_orphans(parent: Path | str, prefix: str, suffix: str = "",
                   keep: Callable[[Path], bool] = lambda entry: False) -> list[Path]:
    """Removes the files and folders `parent/<prefix><pid>...<suffix>` whose owner is gone from this
    host (unless `keep(entry)`) and returns them; those of live processes, of other hosts, and
    names of another shape stay."""
    host = _this_host()
    removed = []
    try:
        names = sorted(name for name in os.listdir(parent) if name.startswith(prefix) and name.endswith(suffix))
    except OSError:
        return removed
    for name in names:
        entry, owner = Path(parent) / name, _owner(name, prefix, suffix)
        if owner is None or (owner[1] is not None and owner[1] != host) or keep(entry) or process_alive(owner[0]):
            continue
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry, ignore_errors=True)
        else:
            try:
                entry.unlink()
            except OSError:
                continue
        removed.append(entry)
    return removed


# -- outputs written whole -----------------------------------------------------------------------


def _umask() -> int:
    current = os.umask(0)
    os.umask(current)
    return current


_CREATE_MODE = 0o666 & ~_umask()  # what open(path, "w") would give


def atomic_write(out: Path, write: Callable[[str], object], *, durable: bool = False) -> None:
    """Calls ``write(tmp_path)`` on a temporary file beside `out`, then renames it over `out`.

    Missing parent folders are created; on any failure the temporary file is removed and
    `out` is left as it was. The temporary file is named after this process
    (``.<name>.<pid>@<host>+XXXX.tmp``): those a killed writer of the same `out` left are removed
    first. ``durable=True`` flushes the file to disk before the rename (checkpoints and training
    state, which a crash must not leave empty).
    """
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    remove_orphans(out.parent, f".{out.name}.", ".tmp")
    fd, tmp = tempfile.mkstemp(dir=out.parent, prefix=owned_prefix(f".{out.name}."), suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, _CREATE_MODE)  # mkstemp makes it 0600; an output file gets the usual permissions
        if durable:
            handle = os.open(tmp, os.O_RDONLY)
            try:
                os.fsync(handle)
            finally:
                os.close(handle)
        os.replace(tmp, out)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
