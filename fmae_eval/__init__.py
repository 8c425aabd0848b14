"""fmae: Forecast-MAE batch inference and evaluation over DuckDB.

The Python API (`fmae_eval.api`) is imported on first use, so the command line starts fast:

    import fmae_eval as fmae
    fmae.open("fmae.duckdb").metrics(["cv"], by="city")

(`fmae_eval.ingest` and `fmae_eval.predict` are subpackages, so the pipeline's steps are the
workspace's methods, `ws.ingest(...)`, or `fmae_eval.api.ingest(...)`.)
"""

from __future__ import annotations

from typing import Any

from fmae_eval.version import __version__

_API = ("open", "Workspace")
__all__ = ["__version__", *_API]


def __getattr__(name: str) -> Any:
    if name in _API:
        from fmae_eval import api

        return getattr(api, name)
    raise AttributeError(f"module 'fmae_eval' has no attribute {name!r}")
