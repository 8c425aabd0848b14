"""Work folders beside the database, named after the process that owns them:
`<prefix><pid>@<host>+<random>` (fmae_eval/files.py's `owned_prefix`).

Predict's staged forecasts and training's feature packs live in such folders (same filesystem as
the database, so every process of a job sees them). The owner removes its folder when done; a
folder whose owner was killed outright is removed by the next process that makes one there
(`remove_orphans`, the one mechanism of every writer's leftovers; folders of another host stay).
"""

from __future__ import annotations

import tempfile
from pathlib import Path

from fmae_eval.errors import FmaeError
from fmae_eval.files import owned_prefix, remove_orphans

__all__ = ["make_folder", "remove_orphans"]


def make_folder(parent: Path, prefix: str, what: str) -> Path:
    """A new folder `parent/<prefix><this pid>@<host>+<random>`; FmaeError naming `what` it is for if it cannot be made."""
    try:
        return Path(tempfile.mkdtemp(prefix=owned_prefix(prefix), dir=parent))
    except OSError as exc:
        raise FmaeError(f"{parent}: cannot create the folder {what} ({exc.strerror}); check the folder's "
                        "permissions and free space") from None
