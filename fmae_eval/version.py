"""The one definition of the version (pyproject.toml reads it; fmae_eval.__version__ re-exports it)."""

__version__ = "0.1.0"
