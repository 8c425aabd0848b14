"""`python -m fmae_eval` and the `fmae` console script."""

from __future__ import annotations

import sys

from fmae_eval.openmp import passive_waiting
from fmae_eval.processes import die_with_parent_if_asked


def main() -> None:
    """`python -m fmae_eval`: runs the CLI; exits 130 if Ctrl-C lands while it imports. A torchrun
    rank, or a child fmae started, dies with its parent (fmae_eval.processes). OpenMP's threads wait
    passively unless the user chose otherwise (fmae_eval.openmp), set before torch loads."""
    passive_waiting()
    die_with_parent_if_asked()
    try:
        from fmae_eval.cli import app  # the imports take a moment: Ctrl-C may land here
    except KeyboardInterrupt:
        sys.stderr.write("error: interrupted (Ctrl-C) while starting; nothing was done\n")
        raise SystemExit(130) from None
    app(prog_name="fmae")


if __name__ == "__main__":
    main()
