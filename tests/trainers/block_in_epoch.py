"""`fmae train ...` that stops in a chosen epoch until it is killed, for the kill -9 tests.

    python -m tests.trainers.block_in_epoch EPOCH MARKER train scratch --db ... --out ...

Before training epoch EPOCH (0-based) it writes its PID to MARKER and sleeps; everything else is
the real command.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import trainers.training


def main() -> None:
    block_epoch, marker = int(sys.argv[1]), Path(sys.argv[2])
    real = trainers.training._train_epoch

    def blocking(*args, **kwargs):
        epoch = args[6]
        if epoch == block_epoch:
            marker.write_text(str(os.getpid()))
            time.sleep(600)
        return real(*args, **kwargs)

    trainers.training._train_epoch = blocking
    from fmae_eval.cli import app

    app(sys.argv[3:], prog_name="fmae")


if __name__ == "__main__":
    main()
