"""Writing output files so that a reader sees the old file or the whole new one, never a part."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path


def _umask() -> int:
    current = os.umask(0)
    os.umask(current)
    return current


_CREATE_MODE = 0o666 & ~_umask()  # what open(path, "w") would give


def atomic_write(out: Path, write: Callable[[str], object], *, durable: bool = False) -> None:
    """Calls ``write(tmp_path)`` on a temporary file beside `out`, then renames it over `out`.

    Missing parent folders are created; on any failure the temporary file is removed and
    `out` is left as it was. ``durable=True`` flushes the file to disk before the rename
    (checkpoints and training state, which a crash must not leave empty).
    """
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=out.parent, prefix=f".{out.name}.", suffix=".tmp")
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


def display_path(path: Path | str) -> str:
    """A path as valid text: bytes of a name that are not UTF-8 shown as \\xNN escapes."""
    return os.fsencode(path).decode("utf-8", "backslashreplace")
