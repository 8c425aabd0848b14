"""Work folders beside the database, named after the process that owns them: `<prefix><pid>-<random>`.

Predict's staged forecasts and training's feature packs live in such folders (same filesystem as
the database, so every process of a job sees them). The owner removes its folder when done; a
folder whose owner was killed outright is removed by the next process that makes one there.
"""

from __future__ import annotations

import os
import re
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

from fmae_eval.database.holders import process_alive
from fmae_eval.errors import FmaeError


def remove_orphans(parent: Path, prefix: str, keep: Callable[[Path], bool] = lambda folder: False) -> list[Path]:
    """Removes the folders `parent/<prefix><pid>-*` whose owner is gone (unless `keep(folder)`)."""
    owner = re.compile(rf"^{re.escape(prefix)}(\d+)-")
    removed = []
    for folder in Path(parent).glob(f"{prefix}*"):
        match = owner.match(folder.name)
        if match is None or not folder.is_dir() or keep(folder) or process_alive(int(match.group(1))):
            continue
        shutil.rmtree(folder, ignore_errors=True)
        removed.append(folder)
    return removed


def make_folder(parent: Path, prefix: str, what: str) -> Path:
    """A new folder `parent/<prefix><this pid>-<random>`; FmaeError naming `what` it is for if it cannot be made."""
    try:
        return Path(tempfile.mkdtemp(prefix=f"{prefix}{os.getpid()}-", dir=parent))
    except OSError as exc:
        raise FmaeError(f"{parent}: cannot create the folder {what} ({exc.strerror}); check the folder's "
                        "permissions and free space") from None
