"""`fmae predict ...` that pauses at a chosen point until the test lets it go on.

    python -m tests.predict.pause_in_predict WHERE MARKER GO predict --db ... --run ...

WHERE is `stage` (after staging its first chunk's forecasts, chunks of 2 scenarios) or `commit`
(just before the final write). There it writes its PID to MARKER and waits (up to 120 s) for
the file GO; everything else is the real command.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

from fmae_eval.predict import pipeline as staged


def _pause(marker: Path, go: Path) -> None:
    marker.write_text(str(os.getpid()))
    deadline = time.monotonic() + 120
    while not go.exists() and time.monotonic() < deadline:
        time.sleep(0.05)


def main() -> None:
    where, marker, go = sys.argv[1], Path(sys.argv[2]), Path(sys.argv[3])
    staged.FEATURE_CHUNK = staged.SQL_CHUNK = 2
    if where == "stage":
        real_add = staged.Staging.add

        def add(self, rows, rank=0):
            real_add(self, rows, rank)
            if not marker.exists():
                _pause(marker, go)

        staged.Staging.add = add
    else:
        real_commit = staged._commit

        def commit(*args, **kwargs):
            _pause(marker, go)
            return real_commit(*args, **kwargs)

        staged._commit = commit
    from fmae_eval.cli import app

    app(sys.argv[4:], prog_name="fmae")


if __name__ == "__main__":
    main()
