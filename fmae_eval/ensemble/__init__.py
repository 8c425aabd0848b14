"""Ensembles of stored runs: `merge` (the vectorised mode merging), `run` (reading, checks, the store)."""

from fmae_eval.ensemble.build import (
    ENSEMBLE_KIND,
    EnsembleConfig,
    EnsembleResult,
    ensemble,
)

__all__ = ["ENSEMBLE_KIND", "EnsembleConfig", "EnsembleResult", "ensemble"]
