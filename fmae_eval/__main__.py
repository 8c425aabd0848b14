"""`python -m fmae_eval` and the `fmae` console script."""

from __future__ import annotations

import sys


def main() -> None:
    """`python -m fmae_eval`: runs the CLI; exits 130 if Ctrl-C lands while it imports."""
    try:
        from fmae_eval.cli import app  # the imports take a moment: Ctrl-C may land here
    except KeyboardInterrupt:
        sys.stderr.write("error: interrupted (Ctrl-C) while starting; nothing was done\n")
        raise SystemExit(130) from None
    app(prog_name="fmae")


if __name__ == "__main__":
    main()
